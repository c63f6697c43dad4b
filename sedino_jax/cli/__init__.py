"""The `sedino` command. Each concept registers its own subcommands; heavy imports happen inside them.

A subcommand module exposes `register(subparsers)`, which adds parsers whose `func(args) -> int | None`
does the work. Errors a user can fix (`SedinoError`, `OSError`) print as one line and exit with status 2;
anything else prints one line with a hint to set `SEDINO_DEBUG=1` for the traceback, and exits with 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sedino_jax.errors import SedinoError

# Modules that register subcommands, in the order `sedino --help` lists them.
SUBCOMMAND_MODULES = [
    "weights_conversion.cli",  # convert
    "sedino_jax.cli.env",  # env, collect
    "sedino_jax.cli.encode",  # tags, encode, segment
    "sedino_jax.cli.demo",  # demo
    "sedino_jax.cli.eval",  # eval seg, eval policy
    "sedino_jax.cli.train",  # train aligner, train policy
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


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) if "\n" not in str(error).strip() else str(error).strip()
    return text or type(error).__name__


def _os_error_message(error: OSError) -> str:
    """An OSError as 'what happened: the file' (e.g. 'No space left on device: out/x.json')."""
    reason = error.strerror or _one_line(error)
    names = [n for n in (error.filename, error.filename2) if n is not None]
    return f"{reason}: {' -> '.join(map(str, names))}" if names else reason


def main(argv: list[str] | None = None) -> int:
    """Run a subcommand. Exit status: 0 success; 2 bad input, printed as one line `sedino CMD: error: ...`
    (a SedinoError, or an OSError such as a full disk or a permission denied); 1 an unexpected error (a
    bug), printed as one line with a hint; 130 interrupted. `SEDINO_DEBUG=1` shows the full traceback
    instead. Warnings print as `sedino CMD: warning: ...`."""
    import os
    import warnings

    args = build_parser().parse_args(argv)
    name = " ".join(p for p in (args.command, getattr(args, "family", None)) if isinstance(p, str))
    debug = os.environ.get("SEDINO_DEBUG", "") not in ("", "0")

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"sedino {name}: warning: {message}", file=sys.stderr)

    previous = warnings.showwarning
    if not debug:
        warnings.showwarning = show_warning
    try:
        return int(args.func(args) or 0)
    except SedinoError as error:
        if debug:
            raise
        print(f"sedino {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as error:  # a full disk, a permission denied, a file that vanished: the user can fix it
        if debug:
            raise
        print(f"sedino {args.command}: error: {_os_error_message(error)}", file=sys.stderr)
        return 2
    except Exception as error:  # a bug: one line and how to see more, not a wall of frames
        if debug:
            raise
        print(f"sedino {args.command}: error: unexpected {type(error).__name__}: "
              f"{_one_line(error).splitlines()[0][:300]} (this is a bug; run again with SEDINO_DEBUG=1 "
              "for the traceback)", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":
    sys.exit(main())
