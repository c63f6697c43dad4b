"""The `sedino` command. Each concept registers its own subcommands; heavy imports happen inside them.

A subcommand module exposes `register(subparsers)`, which adds parsers whose `func(args) -> int | None`
does the work. Errors a user can fix (`SedinoError`) print as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sedino_jax.errors import SedinoError

# Modules that register subcommands, in the order `sedino --help` lists them.
SUBCOMMAND_MODULES = [
    "weights_conversion.cli",  # convert
    "sedino_jax.sim.cli",  # env
    "sedino_jax.encoder.cli",  # tags, encode, segment
    "sedino_jax.demo",  # demo
    "eval.cli",  # eval seg
    "sedino_jax.policies.cli",  # collect
    "train.cli",  # train aligner
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sedino",
        description="SeDINO in JAX: convert weights, segment and encode images, train, evaluate, simulate.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in SUBCOMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SedinoError as error:
        print(f"sedino {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
