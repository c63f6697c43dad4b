"""Checkpoints on disk: an Orbax pytree of params beside a `config.json` and a `manifest.json`, written
atomically, replaced only when they are ours, and verified when read.

Layout of a checkpoint directory OUT:
    OUT/config.json     what the params are (model family, sizes, numerics rules of the source)
    OUT/params/         the Orbax (OCDBT) pytree of numpy arrays
    OUT/manifest.json   sha256 and size of every file under params/, shape and dtype of every array, the
                        config as written, and a digest of all of that (`sedino_jax.checkpoint_manifest`)
    OUT/.sedino-owner.json  the owner marker (`sedino_jax.io`): this directory is a checkpoint we wrote

Writing: everything goes to a hidden sibling `.OUT.tmp-<pid>-<random>` first, its owner marker before
anything else; an existing OUT is replaced only with `overwrite=True` and only if it is a checkpoint this
project wrote (the owner marker of a checkpoint, a config.json with a "family", params/, and nothing else
beside them but manifest.json) or an empty folder. The old OUT is renamed aside (`.OUT.old-<pid>-<random>`),
the new one renamed into place, then the old one deleted, so a crash leaves either the old or the new
checkpoint at OUT, never a half-written one. Leftover siblings of killed writers (their process gone) are
removed by the next write to the same OUT, but only when they carry the checkpoint owner marker (or are
empty): a user's `.OUT.old-backup` is never touched. Folders get the permissions the umask gives (not the
0700 of a temporary directory).

Reading (`load_checkpoint(path, verify=True)`): the manifest's hashes and config are checked before the
params are restored, then the array shapes and dtypes against the manifest, and every parameter must be
finite. `verify=False` skips the hashes, the config comparison and the finiteness scan. A checkpoint
without a manifest (written by an older version) is refused with `strict=True`; otherwise its config is
checked against the parameter shapes and it loads with an `UnverifiedCheckpointWarning` saying what could
not be verified.

Model configs (DINOv2, CLIP, the aligner) derive from `ModelConfig` (`sedino_jax.model_config`, importable
from here too): a frozen dataclass that writes itself as `{"family": ..., fields...}` and reads that back,
checking the family and the field values.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from sedino_jax.checkpoint_manifest import (
    CONFIG_FILE,
    MANIFEST_FILE,
    PARAMS_DIR,
    check_arrays,
    leaf_name,
    make_manifest,
    read_manifest,
    verify_files,
)
from sedino_jax.errors import CheckpointError, SedinoError, UnverifiedCheckpointWarning
from sedino_jax.io import OWNER_FILE, check_writable, owned, read_owner, write_owner
from sedino_jax.model_config import ModelConfig, check_param_shapes

CHECKPOINT_KIND = "checkpoint"  # the owner marker's kind of a checkpoint directory
_strict = False  # `sedino --strict`: every load refuses checkpoints without a manifest (set_strict)


def set_strict(on: bool) -> None:
    """Make every `load_checkpoint` of this process strict (the CLI's --strict), whatever its caller says."""
    global _strict
    _strict = bool(on)

C = TypeVar("C", bound=ModelConfig)

# ------------------------------------------------------------------------------------------ recognising
def is_checkpoint(path: str | os.PathLike) -> bool:
    path = Path(path)
    return (path / CONFIG_FILE).is_file() and (path / PARAMS_DIR).is_dir()


def require_family(path: str | os.PathLike, expected: str, where: str, fix: str = "") -> bool:
    """Whether `path` is a checkpoint directory (`is_checkpoint`); a SedinoError if it is one of another
    family than `expected`: "{where} holds a 'clip' checkpoint, expected a 'dinov2' one{fix}"."""
    if not is_checkpoint(path):
        return False
    found = load_config(path).get("family")
    if found != expected:
        raise SedinoError(f"{where} holds a {found!r} checkpoint, expected a {expected!r} one{fix}")
    return True


def checkpoint_family(path: str | os.PathLike) -> str | None:
    """The "family" of a checkpoint directory of this project, or None if `path` is not one (the test
    `--overwrite` applies before deleting anything: config.json naming a family, params/, nothing else
    but the manifest)."""
    path = Path(path)
    if path.is_symlink() or not is_checkpoint(path):
        return None
    try:
        config = json.loads((path / CONFIG_FILE).read_text(encoding="utf-8"))
        entries = {p.name for p in path.iterdir()}
    except (OSError, ValueError):
        return None
    if not isinstance(config, dict) or not isinstance(config.get("family"), str):
        return None
    if entries - {CONFIG_FILE, PARAMS_DIR, MANIFEST_FILE, OWNER_FILE}:
        return None
    return config["family"]


# ------------------------------------------------------------------------------------------ writing
def _umask() -> int:
    try:  # Linux: read it without changing it
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _removable(directory: Path) -> bool:
    """A left-over sibling we may delete: it carries the checkpoint owner marker, or holds nothing."""
    try:
        return owned(directory, CHECKPOINT_KIND) or not any(directory.iterdir())
    except OSError:
        return False


def _stale_siblings(out: Path) -> list[Path]:
    """`.OUT.tmp-<pid>-*` / `.OUT.old-<pid>-*` directories beside `out` whose writer is gone and that we
    wrote (the owner marker) or that are empty: never a folder of the user's that happens to match."""
    stale = []
    try:
        siblings = list(out.parent.iterdir())
    except OSError:
        return stale
    for sibling in siblings:
        for kind in ("tmp", "old"):
            prefix = f".{out.name}.{kind}-"
            if not sibling.name.startswith(prefix) or sibling.is_symlink() or not sibling.is_dir():
                continue
            pid_text = sibling.name[len(prefix):].split("-", 1)[0]
            if pid_text.isdigit() and not _pid_alive(int(pid_text)) and _removable(sibling):
                stale.append(sibling)
    return stale


def remove_stale_siblings(out: str | os.PathLike) -> list[Path]:
    """Delete what killed writers left beside `out` (temp and old folders); returns what was removed."""
    removed = _stale_siblings(Path(os.path.abspath(out)))
    for path in removed:
        shutil.rmtree(path, ignore_errors=True)
    return removed


def check_checkpoint_target(out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Raise (deleting nothing) unless `out` can receive a checkpoint: absent, or with `overwrite` a
    checkpoint of this project; its parent must be a writable directory (or creatable). Returns the
    absolute path. Cheap: call it before a long conversion."""
    out = Path(os.path.abspath(out))
    if out.name in ("", ".", ".."):
        raise CheckpointError(f"{out} cannot be a checkpoint directory: expected a new directory name")
    if out.is_symlink():
        raise CheckpointError(
            f"{out} is a symbolic link: pass the directory it points to ({os.path.realpath(out)}) "
            "or a new path"
        )
    if out.exists():
        if not out.is_dir():
            raise CheckpointError(f"{out} is a file, not a checkpoint directory; nothing was written to it")
        if not overwrite:
            raise CheckpointError(f"{out} already exists; pass --overwrite (overwrite=True) to replace it")
        if any(out.iterdir()):  # an empty folder holds nothing to lose
            if checkpoint_family(out) is None:
                raise CheckpointError(
                    f"{out} is not a sedino-jax checkpoint (expected only {CONFIG_FILE} with a \"family\", "
                    f"{PARAMS_DIR}/, {MANIFEST_FILE} and {OWNER_FILE} inside it): --overwrite replaces "
                    "checkpoints only, so nothing was deleted; pass a new or checkpoint directory"
                )
            if not owned(out, CHECKPOINT_KIND):
                record = read_owner(out)
                why = (f"its {OWNER_FILE} names a {record['kind']!r} output" if record else
                       f"it has no {OWNER_FILE} marker (an older version, or a copy, wrote it)")
                raise CheckpointError(
                    f"{out} is not a checkpoint this project wrote ({why}): --overwrite replaces only "
                    "checkpoints carrying the marker, so nothing was deleted; remove it yourself or pass a "
                    "new directory"
                )
    check_writable(out.parent, f"the parent of checkpoint {out.name}", directory=True)
    return out


def _chmod_tree(root: Path, mode: int) -> None:
    for directory in [root, *(p for p in root.rglob("*") if p.is_dir() and not p.is_symlink())]:
        os.chmod(directory, mode)


def save_checkpoint(out: str | os.PathLike, params: Any, config: dict, *, overwrite: bool = False) -> Path:
    """Write `params` (a pytree of arrays) and `config` (JSON-serialisable, with a "family") to `out`,
    atomically, with a manifest. `overwrite=True` replaces `out` only if it is a checkpoint of this
    project; anything else is refused and left untouched."""
    import jax
    import orbax.checkpoint as ocp

    out = check_checkpoint_target(out, overwrite=overwrite)
    try:
        config_text = json.dumps(config, indent=2, sort_keys=True, allow_nan=False) + "\n"
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"the config of {out} is not JSON-serialisable ({error})") from None
    host_params = jax.tree.map(lambda x: np.asarray(jax.device_get(x)), params)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_siblings(out)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
        write_owner(staging, CHECKPOINT_KIND)  # first: a stale staging folder is then known to be ours
    except OSError as error:
        raise CheckpointError(f"cannot write checkpoint {out}: {error.strerror or error}") from None
    try:
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / PARAMS_DIR, host_params)
        checkpointer.wait_until_finished()
        (staging / CONFIG_FILE).write_text(config_text, encoding="utf-8")
        manifest = make_manifest(staging, host_params, json.loads(config_text))
        (staging / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        _chmod_tree(staging, 0o777 & ~_umask())
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-", dir=out.parent))
            os.rmdir(trash)  # a unique free name: rename needs it absent
            out.rename(trash)
            staging.rename(out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            staging.rename(out)
    except BaseException as error:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(error, SedinoError) or not isinstance(error, Exception):
            raise
        reason = error.strerror if isinstance(error, OSError) and error.strerror else f"{error}"
        raise CheckpointError(
            f"cannot write checkpoint {out}: {reason.splitlines()[0] if reason else type(error).__name__}; "
            f"nothing at {out} was changed"
        ) from None
    return out


# ------------------------------------------------------------------------------------------ reading
def load_config(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not is_checkpoint(path):
        raise CheckpointError(
            f"{path} is not a sedino-jax checkpoint (expected {CONFIG_FILE} and {PARAMS_DIR}/ inside it)"
        )
    try:
        config = json.loads((path / CONFIG_FILE).read_text(encoding="utf-8"))
    except OSError as error:
        raise CheckpointError(f"cannot read {path / CONFIG_FILE}: {error.strerror or error}") from None
    except ValueError as error:  # JSONDecodeError and UnicodeDecodeError
        raise CheckpointError(
            f"{path / CONFIG_FILE} is corrupt: not valid UTF-8 JSON ({error}); expected the config written "
            "with the checkpoint"
        ) from None
    if not isinstance(config, dict):
        raise CheckpointError(
            f"{path / CONFIG_FILE} holds a JSON {type(config).__name__}, expected an object"
        )
    return config


def _restore(path: Path) -> Any:
    import orbax.checkpoint as ocp

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ocp.StandardCheckpointer().restore(path.absolute() / PARAMS_DIR)
    except Exception as error:  # Orbax and TensorStore raise many types for damaged files
        first = (str(error).strip().splitlines() or [type(error).__name__])[0][:200]
        raise CheckpointError(
            f"cannot read the params of {path}: the checkpoint is truncated or corrupt ({first}); "
            "convert or copy it again"
        ) from None


def check_finite(params: Any, *, where: str) -> None:
    """Raise CheckpointError naming the first parameter with NaN or infinite values."""
    import jax

    for leaf_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = np.asarray(leaf)
        if (np.issubdtype(array.dtype, np.floating) or array.dtype.name == "bfloat16") and array.size:
            finite = np.isfinite(array.astype(np.float32, copy=False))
            if not finite.all():
                raise CheckpointError(
                    f"{where}: param {leaf_name(leaf_path)} holds {int((~finite).sum())} non-finite values "
                    "(NaN or inf); expected finite weights (a corrupt checkpoint, or a diverged training run)"
                )


UNVERIFIED = ("the sha256 of its files (flipped bytes in the weights go unnoticed) and that config.json "
              "is the config the weights were made with (edited fields of the same shapes go unnoticed)")


def load_checkpoint(path: str | os.PathLike, *, verify: bool = True, strict: bool = False,
                    shapes_checked: bool = False) -> tuple[Any, dict]:
    """Read a checkpoint written by `save_checkpoint`: (params as numpy pytree, config dict).

    `verify=True` (the default) checks the manifest's hashes and config and that every param is finite;
    `verify=False` skips that. A checkpoint without a manifest is refused with `strict=True`; otherwise
    it loads with an UnverifiedCheckpointWarning naming what could not be verified (`shapes_checked`: the
    caller compares the params with its config's shapes, which the warning then says). Anything damaged is
    a one-line CheckpointError (a SedinoError)."""
    path = Path(path)
    config = load_config(path)
    manifest = read_manifest(path)
    if manifest is None:
        if strict or _strict:
            raise CheckpointError(
                f"{path} has no {MANIFEST_FILE} (an older checkpoint format, or it was deleted), so "
                f"{UNVERIFIED} cannot be verified; refused under --strict (strict=True): convert or save it "
                "again"
            )
        checked = "its config was checked against the parameter shapes" if shapes_checked else (
            "only its parameter names were read")
        warnings.warn(
            f"{path} has no {MANIFEST_FILE} (an older checkpoint format, or it was deleted): {checked}; not "
            f"verified: {UNVERIFIED}; save or convert it again to add one (--strict refuses such "
            "checkpoints)",
            UnverifiedCheckpointWarning,
            stacklevel=2,
        )
    elif verify:
        verify_files(path, manifest, config)
    params = _restore(path)
    if manifest is not None:
        check_arrays(path, params, manifest)
    if verify:
        check_finite(params, where=str(path))
    return params, config


def read_model_checkpoint(
    path: str | os.PathLike,
    config_class: type[C],
    *,
    verify: bool = True,
    strict: bool = False,
    param_shapes: Callable[[C], Any] | None = None,
) -> tuple[Any, C]:
    """(params as numpy pytree, config) of a checkpoint holding a `config_class.family` model.

    The family and field values are checked before the params are read; `param_shapes(config)` (the
    model's param shapes, e.g. from `jax.eval_shape`) is compared with the params read. `strict=True`
    refuses a checkpoint without a manifest."""
    config = config_class.from_dict(load_config(path), where=str(path))  # the family, before the params
    params, _ = load_checkpoint(path, verify=verify, strict=strict, shapes_checked=param_shapes is not None)
    if param_shapes is not None:
        check_param_shapes(params, param_shapes(config), config, where=str(path))
    return params, config
