"""Where converted checkpoints live by default: `$SEDINO_HOME` (default `~/.cache/sedino`).

    $SEDINO_HOME/dinov2-b14-reg/   sedino convert dinov2 ... --install   (DINOv2-B/14 with registers)
    $SEDINO_HOME/clip-b16/         sedino convert clip ... --install     (CLIP ViT-B/16)
    $SEDINO_HOME/aligner/          sedino convert aligner ... --install  (or a trained φ copied there)
    $SEDINO_HOME/random/           small random-weight towers the demo builds once (never real weights)

`default_checkpoint("dinov2")` is that path when a converted checkpoint is there, else None; the CLIs use it
for `--dinov2`, `--clip` and `--aligner` when the flag is not given.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sedino_jax.errors import SedinoError

HOME_ENV = "SEDINO_HOME"
DEFAULT_HOME = "~/.cache/sedino"
# family -> the folder name under $SEDINO_HOME
NAMES = {"dinov2": "dinov2-b14-reg", "clip": "clip-b16", "aligner": "aligner"}


def sedino_home() -> Path:
    """`$SEDINO_HOME`, or `~/.cache/sedino` when it is unset or empty (not created here)."""
    return Path(os.environ.get(HOME_ENV) or DEFAULT_HOME).expanduser()


def checkpoint_path(family: str) -> Path:
    """Where the converted checkpoint of `family` ("dinov2", "clip", "aligner") belongs."""
    if family not in NAMES:
        raise SedinoError(f"unknown checkpoint family {family!r}; expected one of {', '.join(NAMES)}")
    return sedino_home() / NAMES[family]


def default_checkpoint(family: str) -> str | None:
    """The installed checkpoint of `family` under `$SEDINO_HOME` (as a string), or None when there is none.
    A folder there that holds another family's checkpoint is an error (it would load the wrong model)."""
    from sedino_jax.checkpoint import require_family

    path = checkpoint_path(family)
    fix = f"; move it away or install the right one with sedino convert {family} SRC --install"
    return str(path) if require_family(path, family, str(path), fix) else None


def resolve(value: str | None, family: str) -> str | None:
    """A checkpoint flag's value: the flag when given, else the installed default (or None)."""
    return value if value else default_checkpoint(family)


def require(value: str | None, family: str, flag: str) -> str:
    """`resolve`, or a SedinoError saying how to give or install the checkpoint."""
    path = resolve(value, family)
    if path is None:
        raise SedinoError(f"{flag} CKPT is required: no converted {family} checkpoint at "
                          f"{checkpoint_path(family)} (install one with sedino convert {family} SRC "
                          f"--install, or set ${HOME_ENV})")
    return path


def fill_defaults(args: Any, required: tuple[str, ...] = ()) -> None:
    """Give a CLI's `--dinov2/--clip/--aligner` (those of `args` that are unset) the installed checkpoints;
    a family in `required` that is still unset is a SedinoError naming the flag and the default place."""
    for family in NAMES:
        if hasattr(args, family) and not getattr(args, family):
            setattr(args, family, default_checkpoint(family))
    for family in required:
        require(getattr(args, family, None), family, f"--{family}")
