"""`torchbc claims --eval DIR [--train DIR] [--out FILE]`: the claims table.

Sets each claim of the paper (design §10) beside the measured results of a
combined evaluation, with paired tests; see `torchbc.analysis.claims`.
"""

from __future__ import annotations

import os

from torchbc.analysis.claims import SUMMARY, _load, claims, markdown
from torchbc.cli.common import Parser, run_main
from torchbc.fileio import write_atomic


def main(argv: "list[str] | None" = None) -> int:
    p = Parser(prog="torchbc claims", description=__doc__.split("\n\n")[0])
    p.add_argument("--eval", required=True, help="a combined evaluation folder")
    p.add_argument("--train", help="the `torchbc train` folder of the Complex source (for Figures 4 and 5)")
    p.add_argument("--out", help="write the table here (default: print it)")

    def body() -> int:
        args = p.parse_args(argv)
        train = _load(os.path.join(args.train, SUMMARY)) if args.train else None
        text = markdown(claims(args.eval, train))
        if args.out:
            write_atomic(args.out, lambda f: f.write(text))
        else:
            print(text, end="")
        return 0

    return run_main(body)
