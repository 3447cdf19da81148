"""`python evaluate.py ...` is `torchbc evaluate ...`: every method on held-out test tasks (see `--help`)."""

from torchbc.cli.common import script_exit
from torchbc.cli.evaluate import main

if __name__ == "__main__":
    script_exit(main())
