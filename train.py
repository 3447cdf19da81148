"""`python train.py ...` is `torchbc train ...`: learn BCs on a source domain (see `--help`)."""

from torchbc.cli.common import script_exit
from torchbc.cli.train import main

if __name__ == "__main__":
    script_exit(main())
