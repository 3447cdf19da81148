"""Learn BCs on a source domain: `python train.py --source complex` (see `--help`)."""

from torchbc.cli.common import script_exit
from torchbc.cli.train import main

if __name__ == "__main__":
    script_exit(main())
