"""Behaviour cloning of a policy from `sedino collect` demonstrations (`sedino train policy`).

One multitask policy per demonstration folder (a suite), conditioned on the instruction's CLIP text
embedding. The steps, each a function below:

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

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.checkpoint import check_finite
from sedino_jax.errors import SedinoError
from sedino_jax.io import check_replaceable, check_writable, claim_output_dir
from sedino_jax.policies.encoders import NAMES as ENCODER_CHOICES
from train.train_state import check_unmarked_run, restore_verified, seal

BEST_DIR = "policy_best"
POLICY_RUN_KIND = "train-policy"  # the owner marker of a `sedino train policy` --out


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
    execution: str = "ensemble"  # ACT's temporal ensemble (see PolicyConfig); "first" re-plans every step
    pool: str = ""  # "attention" (the default, "") or "flatten" (see PolicyHead)
    width: int = 256
    mlp_dim: int = 512
    grid: int = 4
    tower_size: int = 224
    camera: str = "agentview"
    seed: int = 0
    save_every: int = 500
    feature_batch: int = 64
    bf16: bool = False
    ema: float = 0.999  # 0: no EMA (the raw weights are saved)
    val_fraction: float = 0.0  # of each task's episodes, held out for the validation loss
    val_every: int = 0  # steps between validation losses (0: 20 times per run)
    log_every: int = 10  # steps per metrics.jsonl line
    noise: float = 0.0  # Gaussian input noise (in standard deviations of proprio and state) while training
    cameras: tuple = ()  # cameras of a trainable image encoder (() = its default)
    image_size: int = 0  # frame side of a trainable image encoder (0: the demonstrations')
    encoder_options: dict = dataclasses.field(default_factory=dict)  # options of a trainable encoder
    encoder_lr: float = 0.0  # learning rate of a trainable encoder's params (0: lr)


# ------------------------------------------------------------------------------------------ steps 1-3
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


# ------------------------------------------------------------------------------------------ step 4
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


def loss_fn(model, params: dict, norm: dict, batch: dict, rng, noise: float = 0.0):
    """Masked mean squared error of the standardised action chunks (B, H, A)."""
    import jax

    obs = batch["obs"]
    if noise:  # input noise in units of each input's spread (what the normalisation divides by)
        k_p, k_s = jax.random.split(jax.random.fold_in(rng, 1))
        obs = dict(
            obs, proprio=obs["proprio"] + noise * norm["std"] * jax.random.normal(k_p, obs["proprio"].shape)
        )
        if "state" in obs:
            obs["state"] = obs["state"] + noise * norm["state_std"] * jax.random.normal(
                k_s, obs["state"].shape
            )
    rows = batch["rows"]
    tokens = (
        batch["tokens"]
        if "tokens" in batch
        else model.tokens(
            {"encoder": params["encoder"], "norm": norm, "towers": {}}, obs, rows, train=True, rng=rng
        )
    )
    text, _, _ = model.towers.unpack(rows)
    pred = model.head(params["head"], tokens, obs["proprio"], text, norm)  # (B, H, A) standardised
    target = (batch["actions"] - norm["action_mean"]) / norm["action_std"]
    mask = batch["mask"].astype(pred.dtype)[..., None]  # (B, H, 1)
    err = ((pred - target) ** 2) * mask
    return err.sum() / (mask.sum() * pred.shape[-1])


def ema_decay(step, ema: float):
    """The EMA decay at optimizer step `step` (0-based): min(ema, (1 + t) / (10 + t))."""
    import jax.numpy as jnp

    t = jnp.asarray(step, jnp.float32)
    return jnp.minimum(ema, (1.0 + t) / (10.0 + t))


def _optimizer(config: PolicyTrainConfig, params: dict):
    """AdamW (warm-up + cosine) on the head and on a trainable encoder's params, each with its own rate."""
    import jax
    import optax

    def adamw(lr):
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, lr, min(config.warmup, max(1, config.steps // 10)), max(config.steps, 2), end_value=lr * 0.05
        )
        return optax.adamw(schedule, weight_decay=config.weight_decay), schedule

    head_tx, schedule = adamw(config.lr)
    enc_tx, _ = adamw(config.encoder_lr or config.lr)  # the encoder's own learning rate

    def labels(p):
        return {k: jax.tree.map(lambda _, k=k: k, v) for k, v in p.items()}

    tx = optax.chain(
        optax.clip_by_global_norm(1.0), optax.multi_transform({"head": head_tx, "encoder": enc_tx}, labels)
    )
    return tx, schedule


def _step_functions(config: PolicyTrainConfig, model, tx, mesh):
    """The jitted train step (params, ema, opt_state, batch, step) and the validation loss (ema, batch)."""
    import jax
    import optax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    norm = model.norm

    def train_step(params, ema, opt_state, batch, step):
        rng = jax.random.fold_in(jax.random.PRNGKey(config.seed), step)
        loss, grads = jax.value_and_grad(lambda p: loss_fn(model, p, norm, batch, rng, config.noise))(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        d = ema_decay(step, config.ema) if config.ema > 0 else 0.0
        ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
        return params, ema, opt_state, loss

    step_fn = jax.jit(
        train_step,
        in_shardings=(replicated, replicated, replicated, sharded, replicated),
        out_shardings=(replicated, replicated, replicated, replicated),
        donate_argnums=(0, 1, 2),
    )
    val_fn = jax.jit(lambda p, b: loss_fn(model, p, norm, b, jax.random.PRNGKey(0)))
    return step_fn, val_fn, replicated, sharded


def _validation(fetch, val_rows: np.ndarray, batch_size: int):
    """val(params) -> mean loss over every validation step (fixed batches, the last one padded)."""
    if not len(val_rows):
        return None
    batches = []
    for start in range(0, len(val_rows), batch_size):
        idx = val_rows[start : start + batch_size]
        n = len(idx)
        idx = np.concatenate([idx, np.repeat(idx[-1:], batch_size - n)])
        batches.append((fetch.gather(idx), n))
    return batches


def _validation_loss(val_fn, params, batches: list, count: int, step: int) -> float:
    """The mean loss of `params` over the `count` validation steps; NaN or inf stops the run before it is
    logged, and before the step is saved."""
    val_loss = float(sum(float(val_fn(params, b)) * n for b, n in batches) / count)
    if not np.isfinite(val_loss):
        raise SedinoError(f"the validation loss is not finite (NaN or inf) at step {step}; stopped, nothing "
                          "of that step was saved (lower --lr, or check the demonstrations)")
    return val_loss


def _restore(manager, target: dict, resume: bool, out: Path) -> tuple[int, dict, list, list]:
    """(start step, state, losses so far, metrics lines so far) of a resumed run (step 0 otherwise)."""
    import orbax.checkpoint as ocp

    if not (resume and manager.latest_step() is not None):
        return 0, target, [], []
    restored = restore_verified(  # a damaged step is never loaded (verified train states)
        manager, lambda step: manager.restore(step, args=ocp.args.StandardRestore(target)),
        params_of=lambda state: state["params"])
    if restored is None:  # no save ever finished: a fresh run
        return 0, target, [], []
    start, state = restored

    def before(name: str) -> list:
        path = out / name
        lines = path.read_text().splitlines() if path.is_file() else []
        return [r for r in map(json.loads, lines) if r["step"] < start]

    return start, state, before("losses.jsonl"), before("metrics.jsonl")


def train_loop(config, model, fetch, val_rows, out: Path, resume: bool, progress: bool, stop_after) -> dict:
    """Steps `start`..`end` of the run (see the module docstring); returns the loop's figures."""
    import jax
    import orbax.checkpoint as ocp
    from jax.sharding import Mesh
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    devices = jax.devices()
    params = {"head": model.params["head"], "encoder": model.params["encoder"]}
    tx, schedule = _optimizer(config, params)
    mesh = Mesh(np.asarray(devices), ("data",))
    step_fn, val_fn, replicated, sharded = _step_functions(config, model, tx, mesh)
    manager = ocp.CheckpointManager(
        out / "state",
        options=ocp.CheckpointManagerOptions(max_to_keep=2, save_interval_steps=config.save_every),
    )
    ema0 = jax.tree.map(lambda x: np.array(x, copy=True), params)  # own buffers: params and ema are donated
    target = {"params": params, "ema": ema0, "opt_state": tx.init(params)}
    start, state, history, lines = _restore(manager, target, resume, out)
    state = jax.device_put(state, replicated)
    params, ema, opt_state = state["params"], state["ema"], state["opt_state"]
    val_batches = _validation(fetch, val_rows, config.batch_size)
    val_every = config.val_every or max(1, config.steps // 20)
    best = min((r["val_loss"] for r in lines if "val_loss" in r), default=float("inf"))
    best_step = next((r["step"] for r in lines if r.get("val_loss") == best), None)
    best_params = None  # the best of a resumed run's first part is already in OUT/policy_best
    (out / "losses.jsonl").write_text("".join(json.dumps(r) + "\n" for r in history))
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    writer = SummaryWriter(str(out / "tensorboard"))
    end = config.steps if stop_after is None else min(config.steps, max(start, int(stop_after)))
    losses: list[float] = []
    window: list[float] = []
    t0 = t_line = time.perf_counter()
    bar = tqdm(
        total=config.steps,
        initial=start,
        desc=f"train policy ({config.encoder})",
        unit="step",
        disable=not progress,
    )
    with (out / "losses.jsonl").open("a") as log, (out / "metrics.jsonl").open("a") as metrics_file:
        for s in range(start, end):
            batch = jax.device_put(fetch(s), sharded)
            params, ema, opt_state, loss = step_fn(params, ema, opt_state, batch, np.int32(s))
            loss = float(loss)
            if not np.isfinite(loss):  # stop before a NaN reaches a checkpoint, the log or the report
                raise SedinoError(f"the loss is not finite (NaN or inf) at step {s + 1}; stopped, nothing of "
                                  "that step was saved (lower --lr, or check the demonstrations)")
            losses.append(loss)
            window.append(loss)
            log.write(json.dumps({"step": s, "loss": loss}) + "\n")
            done = s + 1
            line = None
            if done % config.log_every == 0 or done == end:
                now = time.perf_counter()
                line = {
                    "step": done,
                    "loss": float(np.mean(window)),
                    "lr": float(schedule(s)),
                    "steps_per_s": len(window) / max(now - t_line, 1e-9),
                }
                window, t_line = [], now
            if val_batches and (done % val_every == 0 or done == config.steps):
                line = line or {"step": done}
                evaluated = ema if config.ema > 0 else params
                line["val_loss"] = _validation_loss(val_fn, evaluated, val_batches, len(val_rows), done)
                if line["val_loss"] < best:  # kept on the host, written at the end
                    best, best_step, best_params = line["val_loss"], done, jax.device_get(evaluated)
            if line is not None:
                _write_line(metrics_file, writer, line)
                bar.set_postfix({k: f"{v:.4f}" for k, v in line.items() if "loss" in k})
            if done % config.save_every == 0 or done == end:
                check_finite(params, where=f"train policy at step {done}")  # no NaN checkpoint
                if manager.save(
                    done,
                    args=ocp.args.StandardSave({"params": params, "ema": ema, "opt_state": opt_state}),
                    force=done == end,
                ):
                    seal(manager, done)  # the step's manifest, once its files are all written
            bar.update(1)
    bar.close()
    writer.close()
    manager.wait_until_finished()
    manager.close()
    final = jax.device_get(ema if config.ema > 0 else params)
    if best_params is not None:
        _save_policy(model, best_params, out / BEST_DIR)
    return {
        "start": start,
        "end": end,
        "losses": losses,
        "seconds": time.perf_counter() - t0,
        "params": final,
        "best_val_loss": best if best_step is not None else None,
        "best_step": best_step,
    }


def _write_line(metrics_file, writer, line: dict) -> None:
    metrics_file.write(json.dumps(line) + "\n")
    metrics_file.flush()
    for key, value in line.items():
        if key != "step":
            writer.add_scalar(f"{'val' if key.startswith('val') else 'train'}/{key}", value, line["step"])


def _save_policy(model, params, path: Path) -> None:
    import jax

    from sedino_jax.policies.model import PolicyModel

    PolicyModel(model.config, jax.device_get(params), model.towers).save(path, overwrite=True)


# ------------------------------------------------------------------------------------------ the run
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
