"""`python -m torchbc.stream ...`: the task stream's command line (torchbc.cli.stream)."""

import sys

from torchbc.cli.stream import main

sys.exit(main())
