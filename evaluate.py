"""Evaluate every method on held-out test tasks: `python evaluate.py --target simple_open` (see `--help`)."""

import sys

from torchbc.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
