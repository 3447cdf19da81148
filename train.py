"""Learn BCs on a source domain: `python train.py --source complex` (see `--help`)."""

import sys

from torchbc.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
