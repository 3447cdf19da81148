"""`python -m torchbc.maze`: export, trace and render maze tasks (see `torchbc.maze.cli`)."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
