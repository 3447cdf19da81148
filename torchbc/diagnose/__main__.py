"""`python -m torchbc.diagnose ...`: the BC diagnostics' command line (torchbc.cli.diagnose)."""

import sys

from torchbc.cli.diagnose import main

sys.exit(main())
