"""The `sedino` command: one module per command group, each with a `register(subparsers)` that adds its
parsers, whose `func(args) -> int | None` does the work; heavy imports happen inside the `func`s, so
`sedino --help` stays fast.

Errors a user can fix (`SedinoError`, `OSError`) print as one line and exit with status 2; anything else
prints one line with a hint to set `SEDINO_DEBUG=1` for the traceback, and exits with 1. Every command takes
`-q/--quiet` (warnings and errors only, no progress bars) and `-v/--verbose` (debug lines too), before or
after the command's name.
"""

from __future__ import annotations

import argparse
import logging
import sys

from sedino_jax.cli import convert, demo, encode, env, eval, export, serve, train
from sedino_jax.errors import SedinoError

# The command groups, in the order `sedino --help` lists them.
COMMAND_MODULES = [
    convert,  # convert dinov2 / clip / aligner
    env,  # env rollout / tasks / picture, collect
    encode,  # tags, encode, segment
    demo,  # demo
    eval,  # eval seg, eval policy
    train,  # train aligner, train policy
    export,  # export lerobot
    serve,  # serve policy
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sedino",
        description="SeDINO in JAX: convert weights, segment and encode images, train, evaluate, simulate.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        module.register(subparsers)
    _add_verbosity(parser, top=True)
    _add_strict(parser, top=True)
    return parser


def _add_strict(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """--strict on `parser` and every parser below it (SUPPRESS below the top, as -q/-v)."""
    parser.add_argument("--strict", action="store_true", default=False if top else argparse.SUPPRESS,
                        help="refuse checkpoints without a manifest.json (their contents cannot be verified)")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                _add_strict(sub)


def _add_verbosity(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """-q/-v on `parser` and on every parser below it. Below the top they default to SUPPRESS, so that
    `sedino -q eval seg ...` is not undone by the subcommand's own default."""
    default = False if top else argparse.SUPPRESS
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-q", "--quiet", action="store_true", default=default,
                       help="show warnings and errors only (no info lines, no progress bars)")
    group.add_argument("-v", "--verbose", action="store_true", default=default, help="show debug lines too")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # each parser once (aliases share one)
                _add_verbosity(sub)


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

    from sedino_jax.io import set_command
    from sedino_jax.log import StreamsHandler, configured

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quiet and args.verbose:
        parser.error("give -q/--quiet or -v/--verbose, not both")
    name = " ".join(p for p in (args.command, getattr(args, "family", None)) if isinstance(p, str))
    set_command(f"sedino {name}")  # owner markers name the command that made the folder
    from sedino_jax.checkpoint import set_strict

    set_strict(args.strict)
    debug = os.environ.get("SEDINO_DEBUG", "") not in ("", "0")
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"sedino {name}: warning: {message}", file=sys.stderr)

    previous = warnings.showwarning
    if not debug:
        warnings.showwarning = show_warning
    try:
        with configured(level, StreamsHandler(prefix=f"sedino {name}: ")):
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
