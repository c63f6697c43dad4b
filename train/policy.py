"""Behaviour cloning of a visuomotor policy from `sedino collect` demonstrations (`sedino train policy`).

1. Features are extracted once: every demonstration frame of the policy's camera goes through the frozen
   towers (`policies.features.Towers.features`: on-device preprocessing, the encoder, area pooling to a
   grid), cached as float16 in OUT/features-<encoder>.npy (reused by --resume and later runs with the same
   towers and demonstrations).
2. The head is trained on (pooled tokens, proprio, instruction text embedding) -> the next H actions with a
   masked mean squared error (chunks past an episode's end are masked), AdamW with warm-up + cosine decay
   and global-norm clipping. Batches are data-parallel over all devices (a 1-D Mesh over the "data" axis,
   params replicated). The rows of step s depend only on (seed, s), so a resumed run sees the same batches.
3. Orbax `CheckpointManager` keeps the train state (params, optimizer state) in OUT/state every
   `save_every` steps and at the end; `--resume` restores the latest and continues, reproducing the losses
   of an uninterrupted run (OUT/losses.jsonl holds one {"step", "loss"} per step). The trained policy is
   written to OUT/policy (a project checkpoint: `sedino eval policy --checkpoint OUT`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError

ENCODER_CHOICES = ("clip", "dino", "sedino", "none")


@dataclasses.dataclass
class PolicyTrainConfig:
    demos: str
    out: str
    encoder: str = "sedino"
    dinov2: str | None = None
    clip: str | None = None
    aligner: str | None = None
    steps: int = 2000
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    horizon: int = 8
    execution: str = "first"
    width: int = 256
    mlp_dim: int = 512
    grid: int = 4
    tower_size: int = 224
    camera: str = "agentview"
    seed: int = 0
    save_every: int = 500
    feature_batch: int = 64
    bf16: bool = False


def _loss_fn(model, head_params, batch):
    pred = model.head(head_params, batch["tokens"], batch["proprio"], batch["text"])  # (B, H, A)
    mask = batch["mask"].astype(pred.dtype)[..., None]  # (B, H, 1)
    err = ((pred - batch["actions"]) ** 2) * mask
    return err.sum() / (mask.sum() * pred.shape[-1])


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


def train_policy(
    config: PolicyTrainConfig,
    *,
    resume: bool = False,
    towers: Any = None,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict:
    """Train (or resume) and write OUT/policy; returns the run's report (see `sedino train policy --json`).
    `towers`: ready `policies.features.Towers` (else loaded from config.dinov2/clip/aligner). `stop_after`
    ends the run after that many steps in all (checkpointed; the schedule is still that of config.steps), as
    an interrupted run would, for a later `resume`."""
    import jax
    import jax.numpy as jnp
    import optax
    import orbax.checkpoint as ocp
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P
    from tqdm import tqdm

    from sedino_jax.policies.data import DemoDataset, action_chunks
    from sedino_jax.policies.features import load_towers
    from sedino_jax.policies.model import PolicyConfig, PolicyModel, init_head_params

    if config.encoder not in ENCODER_CHOICES:
        raise SedinoError(f"unknown encoder {config.encoder!r}; expected one of {', '.join(ENCODER_CHOICES)}")
    if config.steps < 1 or config.batch_size < 1 or config.save_every < 1:
        raise SedinoError(
            f"steps, batch size and save_every must be >= 1 (got {config.steps}, "
            f"{config.batch_size}, {config.save_every})"
        )
    out = Path(config.out).absolute()
    state_dir = out / "state"
    if not resume and state_dir.exists() and any(state_dir.iterdir()):
        raise SedinoError(
            f"{out} already holds a training run; pass --resume to continue it or choose another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    ds = DemoDataset(config.demos)
    if config.encoder != "none" and config.camera not in ds.cameras:
        raise SedinoError(f"the demonstrations have cameras {ds.cameras}, not {config.camera!r}")
    if towers is None:
        if config.clip is None:
            raise SedinoError("--clip CKPT is needed (the instruction's CLIP text embedding)")
        towers = load_towers(
            config.encoder,
            clip=config.clip,
            dinov2=config.dinov2,
            aligner=config.aligner,
            dtype=jnp.bfloat16 if config.bf16 else jnp.float32,
            tower_size=config.tower_size,
            grid=config.grid,
        )
    devices = jax.devices()
    if config.batch_size % len(devices):
        raise SedinoError(f"batch size {config.batch_size} is not a multiple of the {len(devices)} devices")

    # ---- the per-step arrays, features cached once
    base = ds.arrays("proprio", "action", "episode")
    instr_rows = towers.instruction_table(ds.instructions)  # (I, F)
    step_instr = ds.instruction_ids()  # (S,)
    text = instr_rows[:, : towers.text_dim]  # (I, P)
    chunks, chunk_mask = action_chunks(base["action"], base["episode"], config.horizon)  # (S, H, A), (S, H)
    if config.encoder == "none":
        tokens = np.zeros((len(ds), 0, 0), np.float16)
    else:
        cache = out / f"features-{config.encoder}.npy"
        meta = out / f"features-{config.encoder}.json"
        fp = _fingerprint(config, towers, len(ds))
        if cache.is_file() and meta.is_file() and json.loads(meta.read_text()).get("fingerprint") == fp:
            tokens = np.load(cache)
        else:
            frames = ds.arrays(f"image_{config.camera}")[f"image_{config.camera}"]
            tokens = frame_features(towers, frames, instr_rows[step_instr], config.feature_batch, progress)
            np.save(cache, tokens)
            meta.write_text(json.dumps({"fingerprint": fp, "shape": list(tokens.shape)}) + "\n")
    proprio = base["proprio"].astype(np.float32)
    mean, std = proprio.mean(0), np.maximum(proprio.std(0), 1e-2)

    policy_config = PolicyConfig(
        encoder=config.encoder,
        horizon=config.horizon,
        width=config.width,
        mlp_dim=config.mlp_dim,
        execution=config.execution,
        camera=config.camera,
        image_size=ds.image_size,
        tower_size=towers.tower_size,
        grid=towers.grid,
        max_tags=towers.max_tags,
        dim=towers.dim,
        text_dim=towers.text_dim,
        proprio_mean=tuple(float(x) for x in mean),
        proprio_std=tuple(float(x) for x in std),
        dinov2=str(Path(config.dinov2).absolute()) if config.dinov2 else None,
        clip=str(Path(config.clip).absolute()) if config.clip else None,
        aligner=str(Path(config.aligner).absolute()) if config.aligner else None,
    )
    params = init_head_params(policy_config, config.seed)
    model = PolicyModel(policy_config, params, towers)

    schedule = optax.warmup_cosine_decay_schedule(
        0.0,
        config.lr,
        min(config.warmup, max(1, config.steps // 10)),
        max(config.steps, 2),
        end_value=config.lr * 0.05,
    )
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=config.weight_decay))
    opt_state = tx.init(params)

    mesh = Mesh(np.asarray(devices), ("data",))
    replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))

    def train_step(head_params, opt_state, batch):
        loss, grads = jax.value_and_grad(lambda p: _loss_fn(model, p, batch))(head_params)
        updates, opt_state = tx.update(grads, opt_state, head_params)
        return optax.apply_updates(head_params, updates), opt_state, loss

    step_fn = jax.jit(
        train_step,
        in_shardings=(replicated, replicated, sharded),
        out_shardings=(replicated, replicated, replicated),
        donate_argnums=(0, 1),
    )

    manager = ocp.CheckpointManager(
        state_dir, options=ocp.CheckpointManagerOptions(max_to_keep=2, save_interval_steps=config.save_every)
    )
    start = 0
    log_path = out / "losses.jsonl"
    history: list[dict] = []
    if resume and manager.latest_step() is not None:
        start = int(manager.latest_step())
        target = {"params": params, "opt_state": opt_state}
        restored = manager.restore(start, args=ocp.args.StandardRestore(target))
        params, opt_state = restored["params"], restored["opt_state"]
        if log_path.is_file():
            history = [r for r in map(json.loads, log_path.read_text().splitlines()) if r["step"] < start]
    params = jax.device_put(params, replicated)
    opt_state = jax.device_put(opt_state, replicated)
    with log_path.open("w") as f:
        f.writelines(json.dumps(r) + "\n" for r in history)

    losses: list[float] = []
    t0 = time.perf_counter()
    bar = tqdm(
        range(start, config.steps),
        desc=f"train policy ({config.encoder})",
        unit="step",
        disable=not progress,
        initial=start,
        total=config.steps,
    )
    end = config.steps if stop_after is None else min(config.steps, max(start, int(stop_after)))
    with log_path.open("a") as log:
        for s in bar:
            if s >= end:
                break
            rows = ds.batch_indices(s, config.batch_size, config.seed)
            batch = {
                "tokens": tokens[rows].astype(np.float32),
                "proprio": proprio[rows],
                "text": text[step_instr[rows]],
                "actions": chunks[rows],
                "mask": chunk_mask[rows],
            }
            params, opt_state, loss = step_fn(params, opt_state, jax.device_put(batch, sharded))
            loss = float(loss)
            losses.append(loss)
            log.write(json.dumps({"step": s, "loss": loss}) + "\n")
            if (s + 1) % config.save_every == 0 or s + 1 == end:
                manager.save(
                    s + 1,
                    args=ocp.args.StandardSave({"params": params, "opt_state": opt_state}),
                    force=s + 1 == end,
                )
            if s % 10 == 0:
                bar.set_postfix(loss=f"{loss:.4f}")
    manager.wait_until_finished()
    manager.close()
    seconds = time.perf_counter() - t0
    model = PolicyModel(policy_config, jax.device_get(params), towers)
    model.save(out / "policy", overwrite=True)
    all_losses = [r["loss"] for r in map(json.loads, log_path.read_text().splitlines())]
    return {
        "encoder": config.encoder,
        "steps": end,
        "start_step": start,
        "losses": losses,
        "final_loss": all_losses[-1] if all_losses else None,
        "first_loss": all_losses[0] if all_losses else None,
        "seconds": seconds,
        "steps_per_second": (end - start) / seconds if seconds else 0.0,
        "demo_steps": len(ds),
        "episodes": len(ds.episodes),
        "instructions": len(ds.instructions),
        "devices": len(devices),
        "device": devices[0].platform,
        "checkpoint": str(out / "policy"),
        "config": policy_config.to_dict(),
    }
