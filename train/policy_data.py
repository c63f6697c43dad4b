"""The data of `sedino train policy` (steps 1-3 of train/policy.py, and the batches of step 4):

- `split_episodes`: the validation episodes, held out per task;
- `step_arrays`: the per-step inputs: the tokens of the frozen towers (`frame_features`, cached as float16 in
  OUT/features-<encoder>.npy and reused while the towers and demonstrations are the same), the privileged
  state, the action chunks and their mask;
- `policy_config`: the run's `PolicyConfig`, its normalisation computed over the training episodes' steps;
- `make_batch_source`: fetch(step) -> the batch of training step `step`, a function of (seed, step) only
  (frames streamed from memory maps for trainable image encoders).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from sedino_jax.errors import SedinoError
from train.policy_train_config import PolicyTrainConfig


def split_episodes(episodes: list[dict], fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices: floor(fraction * n) of each task's n episodes, drawn with `seed`, are
    held out (a task with fewer than 1 / fraction episodes keeps all of them for training)."""
    if not 0.0 <= fraction < 1.0:
        raise SedinoError(f"--val-fraction must be in [0, 1), got {fraction}")
    rng = np.random.default_rng([int(seed), 7])
    by_task: dict[tuple, list[int]] = {}
    for e in episodes:
        by_task.setdefault((e.get("suite", ""), e["task_id"]), []).append(int(e["episode"]))
    val: list[int] = []
    for key in sorted(by_task):
        ids = np.asarray(by_task[key])
        k = int(np.floor(fraction * len(ids) + 1e-9))
        val += rng.choice(ids, size=k, replace=False).tolist() if k else []
    val_set = set(val)
    train = np.asarray([int(e["episode"]) for e in episodes if int(e["episode"]) not in val_set], np.int64)
    return train, np.asarray(sorted(val_set), np.int64)


def _fingerprint(config: PolicyTrainConfig, towers, num_steps: int) -> str:
    blob = json.dumps(
        {
            "towers": towers.describe(),
            "dinov2": config.dinov2,
            "clip": config.clip,
            "aligner": config.aligner,
            "camera": config.camera,
            "steps": num_steps,
            "demos": str(Path(config.demos).absolute()),
            "bf16": config.bf16,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def frame_features(
    towers, frames: np.ndarray, rows: np.ndarray, batch: int = 64, progress: bool = True
) -> np.ndarray:
    """frames (S, H, W, 3) uint8, packed instruction rows (S, F) -> pooled tokens (S, N, D) float16, in
    fixed-size batches (the last padded) so one program is compiled."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    fn = jax.jit(towers.features)
    params = towers.params
    s = len(frames)
    out = np.zeros((s, towers.num_tokens, towers.dim), np.float16)
    for start in tqdm(
        range(0, s, batch), desc=f"features ({towers.encoder})", unit="batch", disable=not progress
    ):
        idx = np.minimum(np.arange(start, start + batch), s - 1)
        feats = fn(params, jnp.asarray(frames[idx]), jnp.asarray(rows[idx]))
        n = min(batch, s - start)
        out[start : start + n] = np.asarray(feats[:n], np.float16)
    return out


def step_arrays(config: PolicyTrainConfig, ds, towers, encoder, out: Path, progress: bool) -> dict:
    """Per-step training inputs: proprio (S, 12), chunks (S, H, A) and mask (S, H), instruction ids (S,)
    and packed rows (I, F); tokens (S, N, D) for frozen towers, state (S, 10, 6) for privileged
    encoders, images {camera: (S, H, W, 3)} for trainable image encoders."""
    from sedino_jax.policies.data import action_chunks

    base = ds.arrays("proprio", "action", "episode")
    rows = towers.instruction_table(ds.instructions)  # (I, F)
    arrays = {
        "proprio": base["proprio"].astype(np.float32),
        "action": base["action"].astype(np.float32),
        "episode": base["episode"],
        "instruction_id": ds.instruction_ids(),
        "rows": rows,
    }
    arrays["chunks"], arrays["mask"] = action_chunks(base["action"], base["episode"], config.horizon)
    if encoder.frozen:
        cache = out / f"features-{config.encoder}.npy"
        meta = out / f"features-{config.encoder}.json"
        fp = _fingerprint(config, towers, len(ds))
        if cache.is_file() and meta.is_file() and json.loads(meta.read_text()).get("fingerprint") == fp:
            arrays["tokens"] = np.load(cache)
        else:
            frames = ds.arrays(f"image_{config.camera}")[f"image_{config.camera}"]
            step_rows = rows[arrays["instruction_id"]]
            arrays["tokens"] = frame_features(towers, frames, step_rows, config.feature_batch, progress)
            np.save(cache, arrays["tokens"])
            meta.write_text(json.dumps({"fingerprint": fp, "shape": list(arrays["tokens"].shape)}) + "\n")
    if encoder.privileged:
        if "state" not in ds.keys():
            raise SedinoError(
                f"{ds.path} holds no privileged state (collected before it was recorded): collect again"
            )
        arrays["state"] = ds.arrays("state")["state"].astype(np.float32)
    return arrays


def _stats(x: np.ndarray, floor: float) -> tuple[tuple, tuple]:
    return tuple(float(v) for v in x.mean(0)), tuple(float(v) for v in np.maximum(x.std(0), floor))


def policy_config(config: PolicyTrainConfig, ds, towers, arrays: dict, train_rows: np.ndarray):
    """The PolicyConfig of the run, its normalisation computed over the training episodes' steps."""
    from sedino_jax.policies import encoders
    from sedino_jax.policies.policy_config import PolicyConfig

    p_mean, p_std = _stats(arrays["proprio"][train_rows], 1e-2)
    a_mean, a_std = _stats(arrays["action"][train_rows], 1e-2)
    used = np.unique(arrays["instruction_id"][train_rows])
    text = arrays["rows"][used, : towers.text_dim]
    t_mean, t_std = ((), ()) if len(used) < 2 else _stats(text, 1e-3)
    s_mean, s_std = (), ()
    if "state" in arrays:
        s = arrays["state"][train_rows].reshape(len(train_rows), -1)
        s_mean, s_std = _stats(s, 1e-3)
    frozen = encoders.get(config.encoder).frozen
    tasks = {(e.get("suite", ""), e["task_id"]) for e in ds.episodes}
    trained_episodes = len(np.unique(arrays["episode"][train_rows]))
    return PolicyConfig(
        encoder=config.encoder,
        horizon=config.horizon,
        width=config.width,
        mlp_dim=config.mlp_dim,
        execution=config.execution,
        pool=config.pool or "attention",  # flatten measured far worse closed-loop (bench/RESULTS.md)
        camera=config.camera,
        cameras=tuple(config.cameras),
        image_size=config.image_size or ds.image_size,
        tower_size=towers.tower_size,
        grid=towers.grid,
        max_tags=towers.max_tags,
        dim=towers.dim if frozen else 0,
        text_dim=towers.text_dim,
        proprio_mean=p_mean,
        proprio_std=p_std,
        text_mean=t_mean,
        text_std=t_std,
        action_mean=a_mean,
        action_std=a_std,
        state_mean=s_mean,
        state_std=s_std,
        encoder_options=dict(config.encoder_options),
        encoder_lr=config.encoder_lr,
        demos_per_task=int(round(trained_episodes / max(1, len(tasks)))),
        dinov2=str(Path(config.dinov2).absolute()) if config.dinov2 else None,
        clip=str(Path(config.clip).absolute()) if config.clip else None,
        aligner=str(Path(config.aligner).absolute()) if config.aligner else None,
    )


def make_batch_source(config: PolicyTrainConfig, ds, arrays: dict, rows: np.ndarray, encoder):
    """fetch(step) -> the batch of training step `step` (a function of (seed, step) only): rows drawn from
    `rows` (the training steps) by `ds.batch_indices`. In-memory arrays; a streaming loader for image
    encoders must return the same rows for a step."""
    text = arrays["rows"]

    def gather(idx: np.ndarray) -> dict:
        obs = {"proprio": arrays["proprio"][idx]}
        if "state" in arrays:
            obs["state"] = arrays["state"][idx]
        if "images" in arrays:
            obs["images"] = {c: v[idx] for c, v in arrays["images"].items()}
        batch = {
            "obs": obs,
            "rows": text[arrays["instruction_id"][idx]],
            "actions": arrays["chunks"][idx],
            "mask": arrays["mask"][idx].astype(np.float32),
        }
        if "tokens" in arrays:
            batch["tokens"] = arrays["tokens"][idx].astype(np.float32)
        return batch

    def fetch(step: int) -> dict:
        return gather(ds.batch_indices(step, config.batch_size, config.seed, rows=rows))

    fetch.gather = gather
    cameras = encoder.cameras(config) if encoder.trainable else ()
    if cameras:  # a trainable image encoder: frames streamed from per-shard memory maps (policies/stream.py)
        from sedino_jax.policies.stream import FrameCache, StreamingSource

        cache = FrameCache(ds, cameras, Path(config.out) / "frames")

        def rows_of_step(step: int) -> np.ndarray:  # the in-memory source's rows of the step
            return ds.batch_indices(step, config.batch_size, config.seed, rows=rows)

        return StreamingSource(cache, rows_of_step, config.batch_size, gather, end=config.steps)
    return fetch
