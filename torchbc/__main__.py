"""`python -m torchbc COMMAND ...`: the `torchbc` command (torchbc.cli.main)."""

from torchbc.cli.common import script_exit
from torchbc.cli.main import main

if __name__ == "__main__":
    script_exit(main())
