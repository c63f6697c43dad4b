"""Checkpoints on disk: an Orbax pytree of params beside a `config.json`, written atomically.

Layout of a checkpoint directory OUT:
    OUT/config.json   what the params are (model family, sizes, numerics rules of the source)
    OUT/params/       the Orbax (OCDBT) pytree of numpy arrays

Everything is first written to a hidden sibling directory and renamed into place, so a crash or a failed
conversion never leaves a half-written OUT; an existing OUT is replaced only with `overwrite=True`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"


def is_checkpoint(path: str | os.PathLike) -> bool:
    path = Path(path)
    return (path / CONFIG_FILE).is_file() and (path / PARAMS_DIR).is_dir()


def save_checkpoint(out: str | os.PathLike, params: Any, config: dict, *, overwrite: bool = False) -> Path:
    """Write `params` (a pytree of arrays) and `config` (JSON-serialisable) to `out`, atomically."""
    import jax
    import orbax.checkpoint as ocp

    out = Path(out).absolute()
    if out.exists() and not overwrite:
        raise SedinoError(f"{out} already exists; pass --overwrite (overwrite=True) to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        host_params = jax.tree.map(lambda x: np.asarray(jax.device_get(x)), params)
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / PARAMS_DIR, host_params)
        checkpointer.wait_until_finished()
        (staging / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        if out.exists():
            trash = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            out.rename(trash)
            staging.rename(out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def load_config(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not is_checkpoint(path):
        raise SedinoError(
            f"{path} is not a sedino-jax checkpoint (expected {CONFIG_FILE} and {PARAMS_DIR}/ inside it)"
        )
    return json.loads((path / CONFIG_FILE).read_text())


def load_checkpoint(path: str | os.PathLike) -> tuple[Any, dict]:
    """Read a checkpoint written by `save_checkpoint`: (params as numpy pytree, config dict)."""
    import orbax.checkpoint as ocp

    config = load_config(path)
    params = ocp.StandardCheckpointer().restore(Path(path).absolute() / PARAMS_DIR)
    return params, config
