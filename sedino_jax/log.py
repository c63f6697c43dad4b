"""The project's logging: every module logs to a child of the `sedino_jax` logger (`get_logger(__name__)`;
train.run logs as sedino_jax.train.run), never with print.

Used from Python, the `sedino_jax` logger shows info lines and above: info as bare messages on stdout
(where the project printed them before), warnings on stderr (DEFAULT_HANDLER; the streams are looked up at
each record, so a redirected sys.stdout is followed). The `sedino` command sets that handler aside while it
runs (`configured`) for one at the level of its `-q` / `-v` flags, whose warnings read
`sedino CMD: warning: ...`. An application with its own logging set-up removes the default one:
`logging.getLogger("sedino_jax").removeHandler(sedino_jax.log.DEFAULT_HANDLER)`.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator

ROOT = "sedino_jax"


def get_logger(name: str) -> logging.Logger:
    """The logger of module `name` under `sedino_jax` (`train.run` -> `sedino_jax.train.run`)."""
    return logging.getLogger(name if name == ROOT or name.startswith(ROOT + ".") else f"{ROOT}.{name}")


class StreamsHandler(logging.Handler):
    """Info and debug lines on the current sys.stdout, as bare messages (where print put them before the
    project logged); warnings and errors on the current sys.stderr as `PREFIXwarning: ...`."""

    def __init__(self, prefix: str = "") -> None:
        super().__init__()
        self.prefix = prefix

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = self.format(record)
            if record.levelno >= logging.WARNING:
                print(f"{self.prefix}{record.levelname.lower()}: {message}", file=sys.stderr)
            else:
                print(message, file=sys.stdout)
        except Exception:  # a closed stream must not break the work that logged
            self.handleError(record)


DEFAULT_HANDLER = StreamsHandler()
_root = logging.getLogger(ROOT)
if not any(type(h).__name__ == "StreamsHandler" for h in _root.handlers):  # once, even on a reload
    _root.addHandler(DEFAULT_HANDLER)
    _root.setLevel(logging.INFO)


@contextlib.contextmanager
def configured(level: int, handler: logging.Handler) -> Iterator[None]:
    """Within: the `sedino_jax` records of `level` and above go to `handler` (and to handlers an
    application added), not to DEFAULT_HANDLER; after, the logger is as it was."""
    previous_level, had_default = _root.level, DEFAULT_HANDLER in _root.handlers
    _root.removeHandler(DEFAULT_HANDLER)
    _root.addHandler(handler)
    _root.setLevel(level)
    try:
        yield
    finally:
        _root.removeHandler(handler)
        if had_default:
            _root.addHandler(DEFAULT_HANDLER)
        _root.setLevel(previous_level)
