"""Demonstrations on disk, RLDS-like: one record per step, grouped by episode, in sharded numpy files.

    DIR/index.json          format, cameras, image size, control period, the instructions, and one entry per
                            episode: shard, start row, length, suite, task id, instruction (and its id), seed,
                            success; plus the collection's counts (collected, kept, failed per task)
    DIR/episodes-00000.npz  the steps of whole episodes, in order, one row per step:
                            image_<camera> (S, H, W, 3) uint8, proprio (S, 12) float32, action (S, 5) float32,
                            state (S, 10, 6) float32 (the privileged object state, policies.encoders),
                            episode (S,) int32 (index into index.json's episodes), step (S,) int32

Plain compressed .npz: no dependency beyond numpy, no pickles, an episode never spans two shards, and the
rendered frames (flat-shaded) compress several-fold. A reader loads a shard once and indexes rows; training
reads the cached per-step features, not the images (see train/policy.py).

`DemoDataset(DIR).iterate(batch_size, seed=, epoch=, horizon=)` yields shuffled batches that depend only on
(seed, epoch): images per camera, proprio, instruction id, the next `horizon` actions and their mask.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.io import claim_output_dir

FORMAT = "sedino-episodes/1"
INDEX = "index.json"
COLLECT_KIND = "collect"  # the owner marker of a folder of demonstrations


def claim_demos_dir(out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """`out` as a folder of demonstrations (owner kind "collect"): created and marked, or, when it carries
    the marker and `overwrite` is given, emptied of its index and shards; a folder without the marker (a
    user's, even holding episodes-*.npz) is refused and nothing in it deleted."""
    path = Path(out)
    shards = tuple(sorted(p.name for p in path.glob("episodes-*.npz"))) if path.is_dir() else ()
    return claim_output_dir(path, COLLECT_KIND, overwrite=overwrite, outputs=(INDEX, *shards))


def shard_name(i: int) -> str:
    return f"episodes-{i:05d}.npz"


class EpisodeWriter:
    """Appends whole episodes and writes a shard each time `shard_steps` steps are buffered."""

    def __init__(
        self,
        out: str | os.PathLike,
        cameras: Sequence[str],
        image_size: int,
        control_dt: float,
        shard_steps: int = 1000,
        overwrite: bool = False,
    ):
        self.out = claim_demos_dir(out, overwrite=overwrite)
        self.cameras, self.image_size, self.control_dt = tuple(cameras), int(image_size), float(control_dt)
        self.shard_steps = max(1, int(shard_steps))
        self.episodes: list[dict] = []
        self.instructions: list[str] = []
        self._buffer: list[dict] = []
        self._buffered = 0
        self._shard = 0

    def add(
        self,
        steps: dict[str, np.ndarray],
        *,
        suite: str,
        task_id: int,
        instruction: str,
        seed: int,
        success: bool,
    ) -> None:
        """steps: proprio (L, 12), action (L, 5), image_<camera> (L, H, W, 3) for one episode of L steps."""
        length = int(len(steps["action"]))
        if length < 1:
            return
        if instruction not in self.instructions:
            self.instructions.append(instruction)
        index = len(self.episodes)
        self.episodes.append(
            {
                "episode": index,
                "shard": self._shard,
                "start": self._buffered,
                "length": length,
                "suite": suite,
                "task_id": int(task_id),
                "instruction": instruction,
                "instruction_id": self.instructions.index(instruction),
                "seed": int(seed),
                "success": bool(success),
            }
        )
        record = {k: np.asarray(v) for k, v in steps.items()}
        record["episode"] = np.full(length, index, np.int32)
        record["step"] = np.arange(length, dtype=np.int32)
        self._buffer.append(record)
        self._buffered += length
        if self._buffered >= self.shard_steps:
            self.flush()

    def flush(self) -> None:
        if not self._buffer:
            return
        arrays = {k: np.concatenate([r[k] for r in self._buffer]) for k in self._buffer[0]}
        np.savez_compressed(self.out / shard_name(self._shard), **arrays)
        self._buffer, self._buffered = [], 0
        self._shard += 1

    def close(self, **summary) -> Path:
        """Write the last shard and index.json (with `summary` fields, e.g. counts); returns its path."""
        self.flush()
        index = {
            "format": FORMAT,
            "cameras": list(self.cameras),
            "image_size": self.image_size,
            "control_dt": self.control_dt,
            "num_shards": self._shard,
            "num_steps": int(sum(e["length"] for e in self.episodes)),
            "instructions": self.instructions,
            **summary,
            "episodes": self.episodes,
        }
        path = self.out / INDEX
        path.write_text(json.dumps(index, indent=1) + "\n")
        return path


def action_chunks(action: np.ndarray, episode: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per step the next `horizon` actions of its episode (S, H, A) and their mask (S, H): a chunk running
    past the episode's end is padded with its last action and masked out."""
    s = len(action)
    idx = np.arange(s)[:, None] + np.arange(horizon)[None]  # (S, H)
    clipped = np.minimum(idx, s - 1)
    mask = (idx < s) & (episode[clipped] == episode[:, None])
    # the last valid row of each chunk, so padding repeats the episode's final action
    last = np.where(mask, idx, -1).max(1, keepdims=True)
    idx = np.where(mask, idx, last)
    return action[idx], mask


class DemoDataset:
    """A directory written by `sedino collect` (EpisodeWriter). Arrays are loaded on first use."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not (self.path / INDEX).is_file():
            raise SedinoError(
                f"{self.path} holds no demonstrations (no {INDEX}; make them with `sedino collect`)"
            )
        try:
            self.index = json.loads((self.path / INDEX).read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as error:
            raise SedinoError(f"{self.path / INDEX} is corrupt ({error}); collect the demonstrations "
                              "again") from None
        if not isinstance(self.index, dict) or not isinstance(self.index.get("episodes"), list):
            raise SedinoError(f"{self.path / INDEX} is corrupt (not an index of episodes); collect the "
                              "demonstrations again")
        if self.index.get("format") != FORMAT:
            raise SedinoError(
                f"{self.path / INDEX}: format {self.index.get('format')!r}, expected {FORMAT!r}"
            )
        self.episodes: list[dict] = self.index["episodes"]
        if not self.episodes:
            raise SedinoError(f"{self.path} holds no episodes (every collected episode failed?)")
        self.instructions: list[str] = self.index["instructions"]
        self.cameras: list[str] = self.index["cameras"]
        self.image_size: int = int(self.index["image_size"])
        self._arrays: dict[str, np.ndarray] | None = None

    def __len__(self) -> int:
        """Number of steps (records)."""
        return int(self.index["num_steps"])

    def _load(self, keys: Sequence[str]) -> None:
        if self._arrays is None:
            self._arrays = {}
        parts: dict[str, list] = {k: [] for k in keys}
        for i in range(self.index["num_shards"]):
            path = self.path / shard_name(i)
            try:
                with np.load(path) as shard:
                    for k in keys:
                        if k in shard.files:
                            parts[k].append(shard[k])
            except FileNotFoundError:
                raise SedinoError(f"{path} is missing (listed in {INDEX}); collect the demonstrations "
                                  "again") from None
            except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
                raise SedinoError(f"{path} is corrupt or truncated ({type(error).__name__}: {error}); "
                                  "collect the demonstrations again") from None
        for k, p in parts.items():
            if p:
                self._arrays[k] = np.concatenate(p)

    def arrays(self, *keys: str) -> dict[str, np.ndarray]:
        """Per-step arrays by name (proprio, action, episode, step, image_<camera>), loaded once."""
        need = [k for k in keys if k not in (self._arrays or {})]
        if need:
            self._load(need)
        out = {k: self._arrays[k] for k in keys if k in self._arrays}
        absent = [k for k in keys if k not in out]
        if absent:
            raise SedinoError(f"{self.path}: no per-step array {absent[0]!r} (cameras: {self.cameras})")
        return out

    def instruction_ids(self) -> np.ndarray:
        """(S,) int32 per step: index into `instructions`."""
        episode = self.arrays("episode")["episode"]
        per_episode = np.asarray([e["instruction_id"] for e in self.episodes], np.int32)
        return per_episode[episode]

    def permutation(self, seed: int, epoch: int) -> np.ndarray:
        """The step order of an epoch: a function of (seed, epoch) only."""
        return np.random.default_rng([int(seed), int(epoch)]).permutation(len(self))

    def batch_indices(
        self, step: int, batch_size: int, seed: int, rows: np.ndarray | None = None
    ) -> np.ndarray:
        """Rows of training step `step`: epoch = step // (S // B), its permutation sliced (drop last).
        `rows`: draw from these steps only (the training episodes' steps), S = len(rows)."""
        n = len(self) if rows is None else len(rows)
        per_epoch = n // batch_size
        if per_epoch < 1:
            raise SedinoError(f"batch size {batch_size} exceeds the {n} demonstration steps")
        epoch, i = divmod(int(step), per_epoch)
        order = np.random.default_rng([int(seed), int(epoch)]).permutation(n)[
            i * batch_size : (i + 1) * batch_size
        ]
        return order if rows is None else np.asarray(rows)[order]

    def keys(self) -> list[str]:
        """The per-step arrays the shards hold (those of the first shard)."""
        with np.load(self.path / shard_name(0)) as shard:
            return list(shard.files)

    def iterate(
        self,
        batch_size: int,
        *,
        seed: int = 0,
        epoch: int = 0,
        horizon: int = 1,
        cameras: Sequence[str] | None = None,
    ) -> Iterator[dict[str, np.ndarray]]:
        """One shuffled epoch of batches: {"images": {camera: (B, H, W, 3)}, "proprio" (B, 12),
        "instruction_id" (B,), "actions" (B, horizon, 5), "action_mask" (B, horizon)}."""
        cameras = self.cameras if cameras is None else list(cameras)
        base = self.arrays("proprio", "action", "episode")
        images = self.arrays(*[f"image_{c}" for c in cameras])
        chunks, mask = action_chunks(base["action"], base["episode"], horizon)
        ids = self.instruction_ids()
        order = self.permutation(seed, epoch)
        for start in range(0, len(order) - batch_size + 1, batch_size):
            rows = order[start : start + batch_size]
            yield {
                "images": {c: images[f"image_{c}"][rows] for c in cameras},
                "proprio": base["proprio"][rows],
                "instruction_id": ids[rows],
                "actions": chunks[rows],
                "action_mask": mask[rows],
            }
