"""Behaviour cloning of a policy from `sedino collect` demonstrations (`sedino train policy`).

One multitask policy per demonstration folder (a suite), conditioned on the instruction's CLIP text
embedding. The steps (1-3 in train/policy_data.py, 4-5 in train/policy_loop.py):

1. `split_episodes`: whole episodes are held out for validation (`val_fraction` of each task's episodes);
2. `step_arrays`: the per-step inputs. Frozen towers ("clip", "dino", "sedino"): every demonstration frame
   goes through them once (`frame_features`), cached as float16 in OUT/features-<encoder>.npy (reused by
   --resume and later runs with the same towers and demonstrations). "state": the privileged object state
   recorded with the demonstrations. Trainable image encoders read the frames themselves;
3. `policy_config`: normalisation from the training episodes: proprioception, the state, the actions (the
   head predicts standardised actions) and the instruction embeddings (standardised over the training
   instructions, so that instructions whose CLIP embeddings lie close together stay apart);
4. `train_loop`: (tokens, proprio, instruction) -> the next H actions, a masked mean squared error (chunks
   past an episode's end are masked), AdamW with warm-up + cosine decay and global-norm clipping, and an EMA
   of the weights (decay min(ema, (1 + t) / (10 + t)), as Diffusion Policy warms it up) that is what gets
   evaluated and saved. Batches are data-parallel over all devices (a 1-D Mesh over "data"). The rows of
   step s depend only on (seed, s), so a resumed run sees the same batches.
5. Orbax `CheckpointManager` keeps the train state (params, EMA, optimizer state) in OUT/state every
   `save_every` steps and at the end; `--resume` restores the latest and continues, reproducing the losses
   of an uninterrupted run. OUT/losses.jsonl holds one {"step", "loss"} per step, OUT/metrics.jsonl one
   {"step", "loss", "lr", "steps_per_s"[, "val_loss"]} per logged step (TensorBoard event files of the same
   scalars in OUT/tensorboard). The EMA policy is written to OUT/policy (`sedino eval policy --checkpoint
   OUT`) and, with validation episodes, the EMA weights of the lowest validation loss to OUT/policy_best.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.io import check_replaceable, check_writable, claim_output_dir
from sedino_jax.policies.encoders import NAMES as ENCODER_CHOICES
from train.policy_data import make_batch_source, policy_config, split_episodes, step_arrays
from train.policy_loop import BEST_DIR, train_loop
from train.policy_train_config import PolicyTrainConfig
from train.train_state import check_unmarked_run

POLICY_RUN_KIND = "train-policy"  # the owner marker of a `sedino train policy` --out


def _towers(config: PolicyTrainConfig, encoder):
    import jax.numpy as jnp

    from sedino_jax.policies.features import load_towers

    if config.clip is None:
        raise SedinoError("--clip CKPT is needed (the instruction's CLIP text embedding)")
    return load_towers(
        config.encoder if encoder.frozen else "none",  # trainable encoders: text only
        clip=config.clip,
        dinov2=config.dinov2,
        aligner=config.aligner,
        dtype=jnp.bfloat16 if config.bf16 else jnp.float32,
        tower_size=config.tower_size,
        grid=config.grid,
    )


def _check(config: PolicyTrainConfig, resume: bool) -> Path:
    if config.encoder not in ENCODER_CHOICES:
        raise SedinoError(f"unknown encoder {config.encoder!r}; expected one of {', '.join(ENCODER_CHOICES)}")
    if config.steps < 1 or config.batch_size < 1 or config.save_every < 1 or config.log_every < 1:
        raise SedinoError(
            f"steps, batch size, save_every and log_every must be >= 1 (got {config.steps}, "
            f"{config.batch_size}, {config.save_every}, {config.log_every})"
        )
    if not 0.0 <= config.ema < 1.0:
        raise SedinoError(f"--ema must be in [0, 1), got {config.ema}")
    if not (math.isfinite(config.lr) and config.lr > 0):
        raise SedinoError(f"--lr must be a finite number > 0, got {config.lr}")
    if not (math.isfinite(config.encoder_lr) and config.encoder_lr >= 0):
        raise SedinoError(f"--encoder-lr must be a finite number >= 0 (0: --lr), got {config.encoder_lr}")
    if config.warmup < 0 or config.horizon < 1:
        raise SedinoError(f"warm-up must be >= 0 and --horizon >= 1 (got {config.warmup}, {config.horizon})")
    out = check_writable(config.out, "--out", directory=True)
    check_unmarked_run(out, POLICY_RUN_KIND, "state")  # an older run: how to adopt it, nothing touched
    check_replaceable(out, POLICY_RUN_KIND, what="--out")  # a user's folder: refused, nothing touched
    state_dir = out / "state"
    if not resume and state_dir.exists() and any(state_dir.iterdir()):
        raise SedinoError(
            f"{out} already holds a training run; pass --resume to continue it or choose another --out"
        )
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
    `towers`: ready `policies.features.Towers` (else loaded from config.dinov2/clip/aligner; text-only
    towers for trainable encoders). `stop_after` ends the run after that many steps in all (checkpointed;
    the schedule is still that of config.steps), as an interrupted run would, for a later `resume`."""
    import jax

    from sedino_jax.policies import encoders
    from sedino_jax.policies.data import DemoDataset
    from sedino_jax.policies.head import init_params
    from sedino_jax.policies.model import PolicyModel

    out = _check(config, resume)
    ds = DemoDataset(config.demos)
    encoder = encoders.get(config.encoder, config)  # the config: cnn cameras, finetuned blocks
    missing = [
        c for c in (config.cameras or ((config.camera,) if encoder.frozen else ())) if c not in ds.cameras
    ]
    if missing:
        raise SedinoError(f"the demonstrations have cameras {ds.cameras}, not {missing[0]!r}")
    claim_output_dir(out, POLICY_RUN_KIND, resume=True)  # marked before anything is written inside
    towers = towers if towers is not None else _towers(config, encoder)
    devices = jax.devices()
    if config.batch_size % len(devices):
        raise SedinoError(f"batch size {config.batch_size} is not a multiple of the {len(devices)} devices")
    train_eps, val_eps = split_episodes(ds.episodes, config.val_fraction, config.seed)
    arrays = step_arrays(config, ds, towers, encoder, out, progress)
    train_rows = np.flatnonzero(np.isin(arrays["episode"], train_eps))
    val_rows = np.flatnonzero(np.isin(arrays["episode"], val_eps))
    pconfig = policy_config(config, ds, towers, arrays, train_rows)
    model = PolicyModel(pconfig, init_params(pconfig, config.seed), towers)
    fetch = make_batch_source(config, ds, arrays, train_rows, encoder)
    run = train_loop(config, model, fetch, val_rows, out, resume, progress, stop_after)
    trained = PolicyModel(pconfig, run["params"], towers)
    trained.save(out / "policy", overwrite=True)
    all_losses = [r["loss"] for r in map(json.loads, (out / "losses.jsonl").read_text().splitlines())]
    seconds = run["seconds"]
    return {
        "encoder": config.encoder,
        "privileged": bool(encoder.privileged),
        "steps": run["end"],
        "start_step": run["start"],
        "losses": run["losses"],
        "final_loss": all_losses[-1] if all_losses else None,
        "first_loss": all_losses[0] if all_losses else None,
        "best_val_loss": run["best_val_loss"],
        "best_step": run["best_step"],
        "seconds": seconds,
        "steps_per_second": (run["end"] - run["start"]) / seconds if seconds else 0.0,
        "demo_steps": len(ds),
        "episodes": len(ds.episodes),
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "demos_per_task": pconfig.demos_per_task,
        "instructions": len(ds.instructions),
        "devices": len(devices),
        "device": devices[0].platform,
        "checkpoint": str(out / "policy"),
        "best_checkpoint": str(out / BEST_DIR) if run["best_step"] is not None else None,
        "config": pconfig.to_dict(),
    }
