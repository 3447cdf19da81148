"""Evaluate every method on held-out test tasks of a target domain (SPEC §7).

Not implemented yet: the Figure 6 experiment is the subject of a later issue.
Today this script says so and exits with status 2.
"""

import sys

if __name__ == "__main__":
    print("error: evaluate.py is not implemented yet (the Figure 6 experiment); "
          "see README 'Status'", file=sys.stderr)
    sys.exit(2)
