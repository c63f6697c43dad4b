"""The train loop of `sedino train policy` (steps 4-5 of train/policy.py): the masked mean squared error of
the standardised action chunks, AdamW with warm-up + cosine decay (a trainable encoder at its own rate) and
global-norm clipping, the EMA of the weights, the jitted data-parallel step, the validation loss, Orbax train
states with --resume, OUT/losses.jsonl, OUT/metrics.jsonl and TensorBoard, and the EMA weights of the
lowest validation loss in OUT/policy_best. A NaN or inf loss stops the run before anything of its step is
written.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from sedino_jax.checkpoint import check_finite
from sedino_jax.errors import SedinoError
from train.policy_train_config import PolicyTrainConfig
from train.train_state import restore_verified, seal

BEST_DIR = "policy_best"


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
