"""Checkpoints on disk: an Orbax pytree of params beside a `config.json` and a `manifest.json`, written
atomically, replaced only when they are ours, and verified when read.

Layout of a checkpoint directory OUT:
    OUT/config.json     what the params are (model family, sizes, numerics rules of the source)
    OUT/params/         the Orbax (OCDBT) pytree of numpy arrays
    OUT/manifest.json   sha256 and size of every file under params/, shape and dtype of every array, the
                        config as written (so an edited config.json is caught, naming the edited field), and
                        a digest of all of that (so an edit of the manifest itself is caught too)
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

Model configs (DINOv2, CLIP, the aligner) derive from `ModelConfig`: a frozen dataclass that writes itself
as `{"family": ..., fields...}` and reads that back, checking the family and the field values here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from sedino_jax.errors import CheckpointError, SedinoError, UnverifiedCheckpointWarning
from sedino_jax.io import OWNER_FILE, check_writable, owned, read_owner, write_owner

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 2  # 2 adds "digest"; format 1 manifests are still read
CHECKPOINT_KIND = "checkpoint"  # the owner marker's kind of a checkpoint directory
# config.json keys that describe a checkpoint's provenance, not the model: kept on disk, ignored on read
METADATA_KEYS = ("source",)
# integer config fields that must be > 0 (the others must be >= 0)
_POSITIVE_FIELDS = {
    "hidden_size", "num_layers", "num_heads", "mlp_dim", "patch_size", "num_channels", "pos_grid", "width",
    "depth", "vocab_size", "context_length", "image_size", "projection_dim", "text_dim", "vision_dim",
}
_HASH_CHUNK = 1 << 22
_strict = False  # `sedino --strict`: every load refuses checkpoints without a manifest (set_strict)


def set_strict(on: bool) -> None:
    """Make every `load_checkpoint` of this process strict (the CLI's --strict), whatever its caller says."""
    global _strict
    _strict = bool(on)

C = TypeVar("C", bound="ModelConfig")


# ------------------------------------------------------------------------------------------ model configs
def _check_field_values(cls: type, fields: dict, where: str) -> None:
    """Types and ranges of a config dict's values against the dataclass defaults, naming the bad field."""
    if not isinstance(fields, dict):
        raise CheckpointError(f"{where}: a {cls.__name__} must be a JSON object, got {type(fields).__name__}")
    for field in dataclasses.fields(cls):
        if field.name not in fields or field.default is dataclasses.MISSING:
            continue
        value, default = fields[field.name], field.default
        if dataclasses.is_dataclass(default):
            _check_field_values(type(default), value, f"{where} field {field.name!r}")
            continue
        expected = type(default)
        ok = isinstance(value, expected) and not (expected is not bool and isinstance(value, bool))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise CheckpointError(
                f"{where}: field {field.name!r} is {value!r}, expected a {expected.__name__}"
            )
        if expected is int and (value <= 0 if field.name in _POSITIVE_FIELDS else value < 0):
            bound = "a positive integer" if field.name in _POSITIVE_FIELDS else "an integer >= 0"
            raise CheckpointError(f"{where}: field {field.name!r} is {value}, expected {bound}")
        if expected is float and not math.isfinite(value):
            raise CheckpointError(f"{where}: field {field.name!r} is {value}, expected a finite number")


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
        """Read `to_dict`'s output (or an older layout); a different family or a bad field value is a
        SedinoError naming the field."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{where}: the config must be a JSON object, got {type(data).__name__}")
        data = dict(data)
        family = data.pop("family", cls.family)
        if family != cls.family:
            raise SedinoError(f"{where} holds a {family!r} model, expected {cls.family!r}")
        for key in METADATA_KEYS:
            data.pop(key, None)
        _check_field_values(cls, data, where)
        try:
            return cls._from_fields(data)
        except SedinoError as error:
            if where in str(error):
                raise
            raise type(error)(f"{where}: {error}") from None
        except (TypeError, ValueError, KeyError, ZeroDivisionError, AttributeError) as error:
            title = cls.title or cls.__name__
            raise CheckpointError(f"{where}: not a valid {title} config ({error})") from None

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
        try:
            data = json.loads(text)
        except ValueError as error:
            raise CheckpointError(f"not a valid {cls.title} config: the JSON does not parse ({error})"
                                  ) from None
        return cls.from_dict(data)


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


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _sha256_all(paths: list[Path]) -> list[str]:
    """sha256 of many files on threads (hashlib releases the GIL on large buffers)."""
    from concurrent.futures import ThreadPoolExecutor

    if len(paths) < 2:
        return [_sha256(p) for p in paths]
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1, len(paths))) as pool:
        return list(pool.map(_sha256, paths))


def _param_files(root: Path) -> dict[str, Path]:
    """Files under root/params by their path relative to root ("params/...")."""
    return {p.relative_to(root).as_posix(): p for p in sorted((root / PARAMS_DIR).rglob("*")) if p.is_file()}


def _leaf_name(path: tuple) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _array_table(params: Any) -> dict[str, dict]:
    import jax

    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    return {_leaf_name(p): {"shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)} for p, x in leaves}


def _make_manifest(root: Path, params: Any, config: dict) -> dict:
    paths = _param_files(root)
    digests = _sha256_all(list(paths.values()))
    files = {name: {"sha256": digest, "size": p.stat().st_size}
             for (name, p), digest in zip(paths.items(), digests, strict=True)}
    manifest = {"format": MANIFEST_FORMAT, "config": config, "files": files, "arrays": _array_table(params)}
    return {**manifest, "digest": _manifest_digest(manifest)}


def _manifest_digest(manifest: dict) -> str:
    """sha256 of the manifest's content (config, files, arrays) in canonical JSON."""
    body = {k: manifest[k] for k in ("format", "config", "files", "arrays")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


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
        manifest = _make_manifest(staging, host_params, json.loads(config_text))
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


def read_manifest(path: str | os.PathLike) -> dict | None:
    """The manifest of a checkpoint, or None for a checkpoint of the older format (without one)."""
    file = Path(path) / MANIFEST_FILE
    if not file.exists():
        return None
    try:
        manifest = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{file} is corrupt ({error}); the checkpoint cannot be verified") from None
    ok = (isinstance(manifest, dict) and isinstance(manifest.get("files"), dict)
          and isinstance(manifest.get("arrays"), dict) and isinstance(manifest.get("config"), dict))
    if not ok:
        raise CheckpointError(f"{file} is corrupt: expected an object with 'files', 'arrays' and 'config'")
    if manifest.get("format") not in (1, MANIFEST_FORMAT):
        raise CheckpointError(f"{file} has format {manifest.get('format')!r}; this version reads 1 to "
                              f"{MANIFEST_FORMAT} (a newer sedino-jax wrote it?)")
    if manifest["format"] >= 2 and manifest.get("digest") != _manifest_digest(manifest):
        raise CheckpointError(f"{file} was edited after the checkpoint was written (its digest does not "
                              "match its content); convert or copy the checkpoint again")
    return manifest


def _config_differences(written: dict, now: dict, prefix: str = "") -> list[str]:
    diffs = []
    for key in sorted(set(written) | set(now), key=str):
        a, b = written.get(key, "<absent>"), now.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key} is {b!r}, written as {a!r}")
    return diffs


def _verify_files(path: Path, manifest: dict, config: dict) -> None:
    diffs = _config_differences(manifest["config"], config)
    if diffs:
        raise CheckpointError(
            f"{path / CONFIG_FILE} was edited after the checkpoint was written: {'; '.join(diffs)} (the "
            "params were made for the written values; restore them, or pass verify=False)"
        )
    files = _param_files(path)
    missing = sorted(set(manifest["files"]) - set(files))
    extra = sorted(set(files) - set(manifest["files"]))
    if missing or extra:
        what = f"missing {missing[:3]}" if missing else f"unexpected {extra[:3]}"
        raise CheckpointError(f"{path} is incomplete or altered: {what} under {PARAMS_DIR}/ compared with "
                              f"its {MANIFEST_FILE}; convert or copy it again")
    for name, entry in manifest["files"].items():
        file = files[name]
        if not isinstance(entry, dict):
            raise CheckpointError(f"{path / MANIFEST_FILE} is corrupt: bad entry for {name}")
        if file.stat().st_size != entry.get("size"):
            raise CheckpointError(
                f"{path} is truncated or corrupt: {name} has {file.stat().st_size} bytes, its manifest says "
                f"{entry.get('size')}; convert or copy it again"
            )
    names = list(manifest["files"])
    for name, digest in zip(names, _sha256_all([files[n] for n in names]), strict=True):
        entry = manifest["files"][name]
        if digest != entry.get("sha256"):
            raise CheckpointError(
                f"{path} is corrupt: the sha256 of {name} differs from its manifest (the file changed after "
                "it was written); convert or copy it again"
            )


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


def _check_arrays(path: Path, params: Any, manifest: dict) -> None:
    table = _array_table(params)
    if set(table) != set(manifest["arrays"]):
        missing = sorted(set(manifest["arrays"]) - set(table))[:3]
        extra = sorted(set(table) - set(manifest["arrays"]))[:3]
        raise CheckpointError(f"{path}: the params do not match its manifest (missing {missing}, "
                              f"unexpected {extra})")
    for name, entry in table.items():
        if entry != manifest["arrays"][name]:
            written = manifest["arrays"][name]
            raise CheckpointError(f"{path}: param {name} is {entry['dtype']}{tuple(entry['shape'])}, its "
                                  f"manifest says {written.get('dtype')}{tuple(written.get('shape', ()))}")


def check_finite(params: Any, *, where: str) -> None:
    """Raise CheckpointError naming the first parameter with NaN or infinite values."""
    import jax

    for leaf_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = np.asarray(leaf)
        if (np.issubdtype(array.dtype, np.floating) or array.dtype.name == "bfloat16") and array.size:
            finite = np.isfinite(array.astype(np.float32, copy=False))
            if not finite.all():
                raise CheckpointError(
                    f"{where}: param {_leaf_name(leaf_path)} holds {int((~finite).sum())} non-finite values "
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
        _verify_files(path, manifest, config)
    params = _restore(path)
    if manifest is not None:
        _check_arrays(path, params, manifest)
    if verify:
        check_finite(params, where=str(path))
    return params, config


def check_param_shapes(params: Any, expected: Any, config: ModelConfig, *, where: str) -> None:
    """Raise CheckpointError unless `params` has exactly the leaves and shapes of `expected` (a pytree of
    anything with `.shape`, e.g. `jax.eval_shape` of the model's init), naming the config fields whose
    values the differing dimensions point to."""
    import jax

    got = {_leaf_name(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}
    want = {_leaf_name(p): tuple(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(expected)[0]}
    if got == want:
        return
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    problems = [f"missing {name} {want[name]}" for name in missing[:2]]
    problems += [f"unexpected {name} {got[name]}" for name in extra[:2]]
    suspects: set[str] = set()
    fields = _int_fields(config.to_dict())
    for name in sorted(set(got) & set(want)):
        if got[name] != want[name]:
            if len(problems) < 3:
                problems.append(f"{name} is {got[name]}, the config expects {want[name]}")
            if len(got[name]) == len(want[name]):
                for a, b in zip(got[name], want[name], strict=True):
                    suspects.update(f for f, v in fields.items() if a != b and v in (b, b // 3, b // 4))
    hint = f"; check the config fields {sorted(suspects)}" if suspects else ""
    raise CheckpointError(f"{where}: {CONFIG_FILE} does not fit the params: {'; '.join(problems)}{hint}")


def _int_fields(data: dict, prefix: str = "") -> dict[str, int]:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_int_fields(value, f"{prefix}{key}."))
        elif isinstance(value, int) and not isinstance(value, bool) and value > 1:
            out[f"{prefix}{key}"] = value
    return out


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
