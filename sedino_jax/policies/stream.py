"""Image demonstrations streamed from disk for end-to-end training (`cnn`, `--finetune-blocks`).

LIBERO scale (50 demonstrations x 10 tasks x ~150 steps x 2 cameras at 128 px) is ~7 GB of frames, so they
are never all held in memory:

- `FrameCache` decompresses each `episodes-NNNNN.npz` shard once, one camera at a time, into an uncompressed
  `.npy` file per (camera, shard) under a cache directory, and reads rows through read-only memory maps
  (what the page cache holds is the operating system's business). A shard is rewritten only when its file
  changed (size and modification time are recorded beside it).
- `stream_batches` is a grain pipeline over the training steps [start, end): element i is row i % B of
  step i // B, whose rows come from `rows_of_step(step)` (by default `DemoDataset.batch_indices`, a function
  of (seed, step) only, so a resumed run reads exactly the batches an uninterrupted one would); worker
  threads read the frames ahead of the consumer and grain batches them in order.

Batches: {"images": {camera: (B, H, W, 3) uint8}, "proprio": (B, 12) float32, "instruction_id": (B,) int32,
"actions": (B, horizon, 5) float32, "action_mask": (B, horizon) bool, "rows": (B,) int64} — the small
per-step arrays (proprio, actions) are held in memory (75k steps x 17 floats is ~5 MB).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.policies.data import DemoDataset, action_chunks, shard_name


def shard_bounds(ds: DemoDataset) -> np.ndarray:
    """(num_shards + 1,) global row where each shard starts (the rows of `DemoDataset.arrays` order)."""
    sizes = np.zeros(ds.index["num_shards"], np.int64)
    for e in ds.episodes:
        sizes[e["shard"]] = max(sizes[e["shard"]], e["start"] + e["length"])
    return np.concatenate([[0], np.cumsum(sizes)])


class FrameCache:
    """Row access to the demonstrations' `image_<camera>` arrays through per-shard memory maps.

    `FrameCache(ds, cameras, cache_dir)`; `frames(camera, rows)` -> (len(rows), H, W, 3) uint8 in the order
    of `rows` (global step rows)."""

    def __init__(self, ds: DemoDataset, cameras: Sequence[str], cache_dir: str | os.PathLike):
        missing = [c for c in cameras if c not in ds.cameras]
        if missing:
            raise SedinoError(f"the demonstrations have cameras {ds.cameras}, not {missing[0]!r}")
        self.ds, self.cameras = ds, tuple(cameras)
        self.dir = Path(cache_dir)
        self.bounds = shard_bounds(ds)
        self._maps: dict[tuple[str, int], np.ndarray] = {}
        self.prepare()

    def _stamp(self, shard: int) -> dict:
        st = (self.ds.path / shard_name(shard)).stat()
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}

    def prepare(self) -> None:
        """Write the missing or stale (camera, shard) .npy files: one shard's camera in memory at a time."""
        self.dir.mkdir(parents=True, exist_ok=True)
        for shard in range(len(self.bounds) - 1):
            stamp = self._stamp(shard)
            todo = []
            for cam in self.cameras:
                meta = self.dir / f"image_{cam}-{shard:05d}.json"
                if not (meta.is_file() and json.loads(meta.read_text()) == stamp):
                    todo.append(cam)
            if not todo:
                continue
            with np.load(self.ds.path / shard_name(shard)) as npz:
                for cam in todo:
                    array = npz[f"image_{cam}"]  # (S_shard, H, W, 3) uint8, decompressed once
                    np.save(self.dir / f"image_{cam}-{shard:05d}.npy", array)
                    del array
                    (self.dir / f"image_{cam}-{shard:05d}.json").write_text(json.dumps(stamp))

    def _map(self, cam: str, shard: int) -> np.ndarray:
        key = (cam, shard)
        if key not in self._maps:
            self._maps[key] = np.load(self.dir / f"image_{cam}-{shard:05d}.npy", mmap_mode="r")
        return self._maps[key]

    def frames(self, cam: str, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        shards = np.searchsorted(self.bounds, rows, side="right") - 1
        s = self.ds.image_size
        out = np.empty((len(rows), s, s, 3), np.uint8)
        for shard in np.unique(shards):
            pick = shards == shard
            out[pick] = self._map(cam, int(shard))[rows[pick] - self.bounds[shard]]
        return out


class _Row:
    """The grain map: flat element i -> the arrays of row i % B of training step i // B."""

    def __init__(self, cache: FrameCache, small: dict, rows_of_step: Callable[[int], np.ndarray], batch: int):
        self.cache, self.small, self.rows_of_step, self.batch = cache, small, rows_of_step, batch

    @functools.lru_cache(maxsize=64)  # noqa: B019 (one per pipeline; steps are read in order)
    def _rows(self, step: int) -> np.ndarray:
        return np.asarray(self.rows_of_step(step), np.int64)

    def __call__(self, i: int) -> dict:
        step, j = divmod(int(i), self.batch)
        row = self._rows(step)[j]
        return {
            "images": {c: self.cache.frames(c, row[None])[0] for c in self.cache.cameras},
            **{k: v[row] for k, v in self.small.items()},
            "rows": np.int64(row),
        }


def step_arrays(ds: DemoDataset, horizon: int) -> dict[str, np.ndarray]:
    """The in-memory per-step arrays: proprio (S, 12), instruction_id (S,), actions (S, H, 5), mask (S, H)."""
    base = ds.arrays("proprio", "action", "episode")
    chunks, mask = action_chunks(base["action"], base["episode"], horizon)
    return {
        "proprio": base["proprio"].astype(np.float32),
        "instruction_id": ds.instruction_ids(),
        "actions": chunks.astype(np.float32),
        "action_mask": mask,
    }


def stream_batches(
    cache: FrameCache,
    *,
    start: int,
    end: int,
    batch_size: int,
    seed: int = 0,
    horizon: int = 1,
    rows_of_step: Callable[[int], np.ndarray] | None = None,
    workers: int = 2,
    small: dict[str, np.ndarray] | None = None,
) -> Iterator[dict]:
    """Batches of training steps start..end-1 in order (see the module docstring), read ahead by `workers`
    grain threads. `rows_of_step(step) -> (B,) rows`; default `ds.batch_indices(step, batch_size, seed)`."""
    import grain

    ds = cache.ds
    if rows_of_step is None:
        rows_of_step = functools.partial(ds.batch_indices, batch_size=batch_size, seed=seed)
    if end <= start:
        return iter(())
    small = step_arrays(ds, horizon) if small is None else small  # {} when the caller gathers them
    dataset = grain.MapDataset.range(start * batch_size, end * batch_size).map(
        _Row(cache, small, rows_of_step, batch_size)
    )
    options = grain.ReadOptions(num_threads=max(1, workers), prefetch_buffer_size=2 * batch_size)
    return iter(dataset.to_iter_dataset(options).batch(batch_size, drop_remainder=True))


class StreamingSource:
    """The trainer's batch source (`train.policy_data.make_batch_source`) for image encoders: `source(step)`
    is `gather(rows)` of the in-memory arrays plus obs["images"] {camera: (B, H, W, 3) uint8} streamed from
    `cache`, where rows = `rows_of_step(step)`. Consecutive steps come from one grain pipeline that reads
    ahead; a step out of sequence (a resume, a restart) starts a new pipeline at that step, so a batch is a
    function of the step alone. `source.gather(rows)` reads the frames of given rows directly (validation)."""

    def __init__(
        self,
        cache: FrameCache,
        rows_of_step: Callable[[int], np.ndarray],
        batch_size: int,
        gather: Callable[[np.ndarray], dict],
        *,
        end: int,
        workers: int = 2,
    ):
        self.cache, self.rows_of_step, self.batch_size = cache, rows_of_step, int(batch_size)
        self._gather, self.end, self.workers = gather, int(end), workers
        self._it: Iterator[dict] | None = None
        self._next = -1

    def _with_images(self, batch: dict, images: dict) -> dict:
        batch["obs"] = dict(batch["obs"], images=images)
        return batch

    def __call__(self, step: int) -> dict:
        step = int(step)
        if self._it is None or step != self._next:
            self._it = stream_batches(
                self.cache,
                start=step,
                end=max(self.end, step + 1),
                batch_size=self.batch_size,
                rows_of_step=self.rows_of_step,
                workers=self.workers,
                small={},
            )
        item = next(self._it)
        self._next = step + 1
        rows = np.asarray(item["rows"], np.int64)
        return self._with_images(self._gather(rows), item["images"])

    def gather(self, rows: np.ndarray) -> dict:
        rows = np.asarray(rows, np.int64)
        images = {c: self.cache.frames(c, rows) for c in self.cache.cameras}
        return self._with_images(self._gather(rows), images)
