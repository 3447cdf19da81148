"""`python -m torchbc.maze`: export, trace and render maze tasks (see `torchbc.cli.maze`)."""

from torchbc.cli.maze import main

if __name__ == "__main__":
    raise SystemExit(main())
