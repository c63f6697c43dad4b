"""Checkpoints on disk: an Orbax pytree of params beside a `config.json`, written atomically.

Layout of a checkpoint directory OUT:
    OUT/config.json   what the params are (model family, sizes, numerics rules of the source)
    OUT/params/       the Orbax (OCDBT) pytree of numpy arrays

Everything is first written to a hidden sibling directory and renamed into place, so a crash or a failed
conversion never leaves a half-written OUT; an existing OUT is replaced only with `overwrite=True`.

Model configs (DINOv2, CLIP, the aligner) derive from `ModelConfig`: a frozen dataclass that writes itself
as `{"family": ..., fields...}` and reads that back, checking the family here and nowhere else.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from sedino_jax.errors import SedinoError

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"
# config.json keys that describe a checkpoint's provenance, not the model: kept on disk, ignored on read
METADATA_KEYS = ("source",)

C = TypeVar("C", bound="ModelConfig")


class ModelConfig:
    """Base of the model config dataclasses: the `config.json` round trip with its `family` key.

    Subclasses are frozen dataclasses that set `family` and, where their JSON is not flat fields (nested
    dataclasses, older layouts), override `_from_fields`.
    """

    family: ClassVar[str] = ""  # the config.json "family"
    title: ClassVar[str] = ""  # the family as messages spell it ("DINOv2")

    def to_dict(self) -> dict:
        return {"family": self.family, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls: type[C], data: dict, *, where: str = "this checkpoint") -> C:
        """Read `to_dict`'s output (or an older layout); a different family is a SedinoError."""
        data = dict(data)
        family = data.pop("family", cls.family)
        if family != cls.family:
            raise SedinoError(f"{where} holds a {family!r} model, expected {cls.family!r}")
        for key in METADATA_KEYS:
            data.pop(key, None)
        return cls._from_fields(data)

    @classmethod
    def _from_fields(cls: type[C], fields: dict) -> C:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise SedinoError(f"unknown {cls.title} config fields {unknown}; known: {sorted(known)}")
        return cls(**fields)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        return cls.from_dict(json.loads(text))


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


def read_model_checkpoint(path: str | os.PathLike, config_class: type[C]) -> tuple[Any, C]:
    """(params as numpy pytree, config) of a checkpoint holding a `config_class.family` model."""
    config = config_class.from_dict(load_config(path), where=str(path))  # the family, before the params
    params, _ = load_checkpoint(path)
    return params, config
