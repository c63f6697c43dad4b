"""The manifest of a checkpoint (`manifest.json`): what `save_checkpoint` records of the files and arrays it
wrote, and the checks `load_checkpoint` makes against it.

The manifest holds the sha256 and size of every file under params/, the shape and dtype of every array, the
config as written (so an edited config.json is caught, naming the edited field), and a digest of all of that
(so an edit of the manifest itself is caught too). The layout's file names live here, the lowest module of
the checkpoint format.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.errors import CheckpointError

CONFIG_FILE = "config.json"  # what the params are (model family, sizes, numerics rules of the source)
PARAMS_DIR = "params"  # the Orbax (OCDBT) pytree of numpy arrays
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 2  # 2 adds "digest"; format 1 manifests are still read
_HASH_CHUNK = 1 << 22


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def sha256_all(paths: list[Path]) -> list[str]:
    """sha256 of many files on threads (hashlib releases the GIL on large buffers)."""
    from concurrent.futures import ThreadPoolExecutor

    if len(paths) < 2:
        return [_sha256(p) for p in paths]
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1, len(paths))) as pool:
        return list(pool.map(_sha256, paths))


def _param_files(root: Path) -> dict[str, Path]:
    """Files under root/params by their path relative to root ("params/...")."""
    return {p.relative_to(root).as_posix(): p for p in sorted((root / PARAMS_DIR).rglob("*")) if p.is_file()}


def leaf_name(path: tuple) -> str:
    """A pytree leaf's key path as the manifest and messages spell it: its keys and indices joined by "/"."""
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _array_table(params: Any) -> dict[str, dict]:
    import jax

    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    return {leaf_name(p): {"shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)} for p, x in leaves}


def make_manifest(root: Path, params: Any, config: dict) -> dict:
    """The manifest of the checkpoint written under `root` (its params/ on disk, `params` as saved)."""
    paths = _param_files(root)
    digests = sha256_all(list(paths.values()))
    files = {name: {"sha256": digest, "size": p.stat().st_size}
             for (name, p), digest in zip(paths.items(), digests, strict=True)}
    manifest = {"format": MANIFEST_FORMAT, "config": config, "files": files, "arrays": _array_table(params)}
    return {**manifest, "digest": _manifest_digest(manifest)}


def _manifest_digest(manifest: dict) -> str:
    """sha256 of the manifest's content (config, files, arrays) in canonical JSON."""
    body = {k: manifest[k] for k in ("format", "config", "files", "arrays")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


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


def verify_files(path: Path, manifest: dict, config: dict) -> None:
    """Raise CheckpointError unless `config` and the files under path/params are those the manifest holds."""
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
    for name, digest in zip(names, sha256_all([files[n] for n in names]), strict=True):
        entry = manifest["files"][name]
        if digest != entry.get("sha256"):
            raise CheckpointError(
                f"{path} is corrupt: the sha256 of {name} differs from its manifest (the file changed after "
                "it was written); convert or copy it again"
            )


def check_arrays(path: Path, params: Any, manifest: dict) -> None:
    """Raise CheckpointError unless the restored `params` have the manifest's names, shapes and dtypes."""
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

