"""The feature cache: what φ does not change, computed once per image and caption.

Per image (DINOv2, last block; a_i = softmax over patches of head i's CLS-row logits, CLS/registers excluded):

    heads  e_i = Σ_p a_i,p v_p      (H, D)   the per-head embeddings the InfoNCE loss selects from
    cls                             (D,)     the final-norm CLS token
    mean   mean_p v_p               (D,)     the mean final-norm patch token

and per unique caption its CLIP text feature (the projected, un-normalised `encode_text`, (P,)).

Both are extracted in jitted batches sharded over every device (`shard_map` on a "data" mesh axis; params
replicated), while grain threads decode (and on a CPU resize) the next images; with an accelerator the
Talk2DINO resize runs in the same jitted function (`train.data`, `towers.image.device_resize_crop`).
Results are written as numpy shards (`images-00000.npz`, ... of `shard_size` images, then `text.npz`) under
CACHE/<key>/ with an `index.json`; the key hashes the checkpoint identities (paths, file sizes and times),
the image size, the data source's identity, the preset and the storage dtype, so a second run with the same
inputs reuses them, and an interrupted extraction resumes at the first missing shard (each shard is written
to a temporary name and renamed, so a shard on disk is complete).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.io import atomic_write_bytes, atomic_write_text
from sedino_jax.towers.image import IMAGENET_MEAN, IMAGENET_STD, device_resize_crop, normalize
from train.data import CaptionSet, canvas_side, image_batches, resize_taps

CACHE_VERSION = 2  # 2: center-crop offsets round half to even, as torchvision's (caches of 1 are not reused)


def make_mesh() -> jax.sharding.Mesh:
    """A one-axis ("data") mesh over every visible device; one GPU is a mesh of one."""
    return jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))


# ----------------------------------------------------------------------------------------- checkpoints
def checkpoint_family(path: str | os.PathLike, expected: str, flag: str) -> None:
    """SedinoError unless `path` is a converted checkpoint of family `expected` (or a file/dir to convert)."""
    from sedino_jax.checkpoint import require_family

    path = Path(path)
    converted = require_family(path, expected, f"{flag} {path}", f" (sedino convert {expected})")
    if not converted and not path.exists():
        raise SedinoError(f"{flag} {path}: no such checkpoint; expected a {expected} checkpoint directory "
                          f"(sedino convert {expected})")


def checkpoint_identity(path: str | os.PathLike) -> str:
    """A cheap fingerprint of a checkpoint: its absolute path, file names, sizes and modification times."""
    path = Path(path).absolute()
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    entries = [(str(f.relative_to(path)) if path.is_dir() else f.name, f.stat().st_size, f.stat().st_mtime_ns)
               for f in files if f.is_file()]
    return hashlib.sha256(json.dumps([str(path), entries]).encode()).hexdigest()


def _extraction_towers(dinov2: str, clip: str, preset: str, bf16: bool) -> tuple[Any, Any]:
    """(DINOv2 model, CLIP model) for extraction; preset "throughput": bf16, split q/k/v, bf16 residual."""
    import sedino_jax

    dtype = jnp.bfloat16 if bf16 or preset == "throughput" else jnp.float32
    return sedino_jax.load_dinov2(dinov2, preset=preset, dtype=dtype), sedino_jax.load_clip(clip, dtype=dtype)


# -------------------------------------------------------------------------------------- extraction fns
def image_feature_fn(dinov2: Any, mesh: jax.sharding.Mesh, out_dtype: Any, resize: bool = False):
    """jitted (params, images uint8 (B, S, S, 3)) -> heads (B, H, D), cls (B, D), mean (B, D), sharded.
    resize=True: (params, canvases, rows_start, rows_coef, cols_start, cols_coef) as `image_batches` gives
    them, resized and cropped on the device first (`towers.image.device_resize_crop`)."""
    from jax.sharding import PartitionSpec as P

    from sedino_jax.encoder.heads import cls_patch_logits

    module, registers = dinov2.module, dinov2.config.num_register_tokens

    def per_shard(params, images, *tables):
        if resize:
            images = device_resize_crop(images, *tables)  # (b, S, S, 3) uint8
        out = module.apply({"params": params}, normalize(images, IMAGENET_MEAN, IMAGENET_STD))
        logits = cls_patch_logits(out.attn_logits, registers).astype(jnp.float32)  # (b, H, P)
        attention = jax.nn.softmax(logits, axis=-1)
        b, h, w, d = out.patch_tokens.shape
        patches = out.patch_tokens.reshape(b, h * w, d).astype(jnp.float32)  # (b, P, D)
        heads = jnp.einsum("bhp,bpd->bhd", attention, patches)  # (b, H, D) e_i = Σ_p a_i,p v_p
        return (heads.astype(out_dtype), out.cls_token.astype(out_dtype),
                patches.mean(axis=1).astype(out_dtype))

    batch_specs = (P("data"),) * (5 if resize else 1)
    sharded = jax.shard_map(per_shard, mesh=mesh, in_specs=(P(), *batch_specs), out_specs=P("data"),
                            check_vma=False)
    return jax.jit(sharded)


def text_feature_fn(clip: Any, mesh: jax.sharding.Mesh, out_dtype: Any):
    """jitted (params, ids (B, 77)) -> projected un-normalised CLIP text features (B, P), sharded."""
    from jax.sharding import PartitionSpec as P

    module = clip.module

    def per_shard(params, ids):
        features, _ = module.apply({"params": params}, ids, method="encode_text")
        return features.astype(jnp.float32).astype(out_dtype)

    sharded = jax.shard_map(per_shard, mesh=mesh, in_specs=(P(), P("data")), out_specs=P("data"),
                            check_vma=False)
    return jax.jit(sharded)


# ---------------------------------------------------------------------------------------------- cache
@dataclasses.dataclass
class Features:
    """A source's cached features (numpy, storage dtype) and its pairs."""

    heads: np.ndarray  # (N, H, D)
    cls: np.ndarray  # (N, D)
    mean: np.ndarray  # (N, D)
    ok: np.ndarray  # (N,) bool: decoded; False images are skipped
    text: np.ndarray  # (U, P) one row per unique caption
    pair_image: np.ndarray  # (M,) image index per pair
    pair_text: np.ndarray  # (M,) row of `text` per pair
    captions: list[str]  # (M,) the caption string per pair
    image_names: list[str]  # (N,)
    directory: Path
    reused: bool  # every shard was already on disk

    @property
    def skipped(self) -> list[str]:
        return [name for name, ok in zip(self.image_names, self.ok, strict=True) if not ok]


def default_cache_dir() -> Path:
    return Path(os.environ.get("SEDINO_CACHE_DIR") or Path.home() / ".cache" / "sedino-jax" / "features")


def cache_key(data: CaptionSet, *, dinov2: str, clip: str, image_size: int, preset: str, bf16: bool,
              cache_dtype: str) -> tuple[str, dict]:
    fields = {
        "version": CACHE_VERSION,
        "dinov2": checkpoint_identity(dinov2),
        "clip": checkpoint_identity(clip),
        "image_size": int(image_size),
        "data": data.identity,
        "preset": preset,
        "bf16": bool(bf16),
        "cache_dtype": cache_dtype,
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:24], fields


def _save_atomic(path: Path, **arrays: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue(), what="feature shard")


def _write_json_atomic(path: Path, value: Any) -> None:
    atomic_write_text(path, json.dumps(value, indent=2) + "\n", what="feature index")


def extract_features(
    data: CaptionSet, *, dinov2: str, clip: str, image_size: int = 448, preset: str = "default",
    bf16: bool = False, cache_dir: str | os.PathLike | None = None, cache_dtype: str = "float16",
    extract_batch: int = 64, text_batch: int = 256, shard_size: int = 4096, workers: int = 8,
    mesh: jax.sharding.Mesh | None = None, progress: bool = True, towers: tuple | None = None,
    timings: dict | None = None, device_resize: bool | None = None,
) -> Features:
    """Features of every image and caption of `data`, from the cache where present (see module doc).

    `device_resize`: the Talk2DINO resize on the device (True) or by the decode threads (False); None picks
    the device unless it is a CPU. Both give the same pixels (`train.data`).
    `towers` = (dinov2_model, clip_model) skips loading them (benchmarks, tests). `timings`, a dict, gets
    perf_counter stamps: "images_start", "compiled", "first_batch" (its results on the host),
    "images_end", "text_start", "text_end", "first_batch_images", and "batches": (stamp, images
    received) as each batch leaves the decode threads, then (images_end, all images) once every result is
    on the host."""
    timings = {} if timings is None else timings
    key, fields = cache_key(data, dinov2=dinov2, clip=clip, image_size=image_size, preset=preset, bf16=bf16,
                            cache_dtype=cache_dtype)
    directory = Path(cache_dir or default_cache_dir()) / key
    index_path = directory / "index.json"
    index = _open_cache(directory, index_path, fields, data, shard_size)
    missing = [s for s in range(index["num_shards"]) if not _shard_path(directory, s).is_file()]
    text_path = directory / "text.npz"
    reused = not missing and text_path.is_file()
    mesh = mesh or make_mesh()
    out_dtype = jnp.dtype(cache_dtype)
    if not reused:
        dino_model, clip_model = towers or _extraction_towers(dinov2, clip, preset, bf16)
    if missing:
        if device_resize is None:  # XLA's CPU gathers are slower than PIL; elsewhere it unburdens the host
            device_resize = jax.default_backend() != "cpu"
        _extract_images(data, dino_model, missing, directory, image_size=image_size, batch=extract_batch,
                        shard_size=shard_size, workers=workers, mesh=mesh, out_dtype=out_dtype,
                        device_resize=device_resize, progress=progress, timings=timings)
    if not text_path.is_file():
        timings["text_start"] = time.perf_counter()
        _extract_text(clip_model, list(dict.fromkeys(data.captions)), text_path, batch=text_batch, mesh=mesh,
                      out_dtype=out_dtype, progress=progress)
        timings["text_end"] = time.perf_counter()
    _write_json_atomic(index_path, {**index, "complete": True})
    return load_features(directory, data, reused=reused)


def _shard_path(directory: Path, shard: int) -> Path:
    return directory / f"images-{shard:05d}.npz"


def _open_cache(directory: Path, index_path: Path, fields: dict, data: CaptionSet, shard_size: int) -> dict:
    """The cache directory made, its index (written, not yet complete, when new); a cache of another shard
    size is refused."""
    directory.mkdir(parents=True, exist_ok=True)
    num_shards = -(-data.num_images // shard_size)
    index = {**fields, "source": data.source, "num_images": data.num_images, "shard_size": shard_size,
             "num_shards": num_shards}
    if index_path.is_file():
        old = json.loads(index_path.read_text())
        if old.get("shard_size") != shard_size or old.get("num_images") != data.num_images:
            raise SedinoError(f"feature cache {directory} was written with shard_size "
                              f"{old.get('shard_size')} for {old.get('num_images')} images; delete it or use "
                              "the same shard_size")
    else:
        _write_json_atomic(index_path, {**index, "complete": False})
    return index


def _compiled_image_fn(dino_model, mesh, out_dtype, image_size: int, batch: int, device_resize: bool,
                       timings: dict):
    """The image feature function compiled for batches of `batch`, its parameters on the mesh, the inputs
    it takes by name (canvases and resize tables, or the resized images) with their shapes, and the batch
    sharding. `timings` gets "images_start" and "compiled" around the compilation."""
    fn = image_feature_fn(dino_model, mesh, out_dtype, resize=device_resize)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    params = jax.device_put(dino_model.params, replicated)
    if device_resize:
        side, taps = canvas_side(image_size), resize_taps(image_size)
        shapes = {"image": ((batch, side, side, 3), jnp.uint8),
                  "rows_start": ((batch, image_size), jnp.int32),
                  "rows_coef": ((batch, image_size, taps), jnp.int32),
                  "cols_start": ((batch, image_size), jnp.int32),
                  "cols_coef": ((batch, image_size, taps), jnp.int32)}
    else:
        shapes = {"image": ((batch, image_size, image_size, 3), jnp.uint8)}
    # compiled before the decode threads start, so that no images pile up in their buffer meanwhile
    # (the steady rate is then what the pipeline sustains from its first batch)
    timings["images_start"] = time.perf_counter()
    fn = fn.lower(params, *(jax.ShapeDtypeStruct(shape, dtype, sharding=batch_sharding)
                            for shape, dtype in shapes.values())).compile()
    timings["compiled"] = time.perf_counter()
    return fn, params, shapes, batch_sharding


def _extract_images(data: CaptionSet, dino_model, missing: list[int], directory: Path, *, image_size: int,
                    batch: int, shard_size: int, workers: int, mesh, out_dtype, device_resize: bool,
                    progress: bool, timings: dict) -> None:
    """The image features of the `missing` shards, written shard by shard as they fill."""
    from tqdm import tqdm

    patch = dino_model.config.patch_size
    if image_size % patch:
        raise SedinoError(f"image_size {image_size} is not a multiple of the patch size {patch}")
    batch = -(-batch // mesh.devices.size) * mesh.devices.size  # a multiple of the device count
    fn, params, shapes, batch_sharding = _compiled_image_fn(dino_model, mesh, out_dtype, image_size, batch,
                                                            device_resize, timings)
    indices = [i for s in missing
               for i in range(s * shard_size, min((s + 1) * shard_size, data.num_images))]
    buffers: dict[int, list] = {s: [] for s in missing}
    bar = tqdm(total=data.num_images, initial=data.num_images - len(indices), unit="img",
               desc="image features", disable=not progress, dynamic_ncols=True)
    pending = None  # (position, count, ok, device results): fetched one batch later (async dispatch)

    def finish(item):
        position, count, ok, results = item
        heads, cls, mean = (np.asarray(r)[:count] for r in results)
        for k in range(count):
            image = indices[position + k]
            buffers[image // shard_size].append((heads[k], cls[k], mean[k], ok[k]))
        for s in list(buffers):
            size = min(shard_size, data.num_images - s * shard_size)
            if len(buffers[s]) == size:
                rows = buffers.pop(s)
                _save_atomic(_shard_path(directory, s), heads=np.stack([r[0] for r in rows]),
                             cls=np.stack([r[1] for r in rows]), mean=np.stack([r[2] for r in rows]),
                             ok=np.asarray([r[3] for r in rows], bool))
        bar.update(count)
        if "first_batch" not in timings:
            timings["first_batch"], timings["first_batch_images"] = time.perf_counter(), count

    position = 0
    for item in image_batches(data.load, indices, size=image_size, batch_size=batch, workers=workers,
                              device_resize=device_resize):
        ok = np.asarray(item["ok"], bool)
        count = len(ok)
        timings.setdefault("batches", []).append((time.perf_counter(), position + count))
        arrays = [np.asarray(item[name]) for name in shapes]
        if count < batch:  # pad the last batch to the compiled size (zero coefficients: black images)
            arrays = [np.concatenate([a, np.zeros((batch - count, *a.shape[1:]), a.dtype)])
                      for a in arrays]
        results = fn(params, *jax.device_put(arrays, batch_sharding))
        if pending is not None:
            finish(pending)
        pending = (position, count, ok, results)
        position += count
    if pending is not None:
        finish(pending)
    bar.close()
    timings["images_end"] = time.perf_counter()
    timings["batches"].append((timings["images_end"], position))


def _extract_text(clip_model, unique: list[str], text_path: Path, *, batch: int, mesh, out_dtype,
                  progress: bool) -> None:
    """The text features of every distinct caption, in order, to text.npz."""
    from tqdm import tqdm

    batch = -(-batch // mesh.devices.size) * mesh.devices.size
    fn = text_feature_fn(clip_model, mesh, out_dtype)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    params = jax.device_put(clip_model.params, replicated)
    rows = []
    for start in tqdm(range(0, len(unique), batch), desc="text features", unit="batch",
                      disable=not progress, dynamic_ncols=True):
        ids = np.asarray(clip_model.tokenize(unique[start : start + batch]))
        count = len(ids)
        if count < batch:
            ids = np.concatenate([ids, np.repeat(ids[:1], batch - count, axis=0)])
        rows.append(np.asarray(fn(params, jax.device_put(ids, batch_sharding)))[:count])
    _save_atomic(text_path, features=np.concatenate(rows))


def load_features(directory: Path, data: CaptionSet, reused: bool = False) -> Features:
    """Read a complete cache directory (as `extract_features` wrote it) for `data`."""
    index = json.loads((directory / "index.json").read_text())
    parts = [np.load(directory / f"images-{s:05d}.npz") for s in range(index["num_shards"])]
    text = np.load(directory / "text.npz")["features"]
    unique = {c: k for k, c in enumerate(dict.fromkeys(data.captions))}
    if text.shape[0] != len(unique):
        raise SedinoError(f"feature cache {directory}: {text.shape[0]} text rows for {len(unique)} captions")
    return Features(
        heads=np.concatenate([p["heads"] for p in parts]),
        cls=np.concatenate([p["cls"] for p in parts]),
        mean=np.concatenate([p["mean"] for p in parts]),
        ok=np.concatenate([p["ok"] for p in parts]),
        text=text,
        pair_image=np.asarray(data.pair_image, np.int64),
        pair_text=np.asarray([unique[c] for c in data.captions], np.int64),
        captions=list(data.captions),
        image_names=list(data.image_names),
        directory=directory,
        reused=reused,
    )
