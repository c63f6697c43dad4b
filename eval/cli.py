"""`sedino eval ...`: evaluations from the command line.

Each evaluation is a sub-subcommand, registered from `EVAL_SUBCOMMANDS`: a list of (name, module) where
the module has `add_parser(subparsers)`, which adds the parser `sedino eval NAME` and sets its `func`.
To add one (e.g. `sedino eval policy`), write its module and append one entry here. Heavy imports (jax)
happen inside the `func`s, so `sedino --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib

EVAL_SUBCOMMANDS: list[tuple[str, str]] = [
    ("seg", "eval.seg_cli"),  # open-vocabulary segmentation mIoU
    ("policy", "eval.policy"),  # closed-loop policy success and smoothness
]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate: segmentation mIoU (seg), ...",
                                   description="Evaluations: " + ", ".join(n for n, _ in EVAL_SUBCOMMANDS))
    sub = parser.add_subparsers(dest="eval_command", metavar="WHAT", required=True)
    for _, module in EVAL_SUBCOMMANDS:
        importlib.import_module(module).add_parser(sub)
