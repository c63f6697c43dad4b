"""`train_aligner(config)`: the whole run — sources, feature cache, training, validation, checkpoints, report.

Outputs under OUT:
    metrics.jsonl     one {"step", "loss", "lr", "temperature", "steps_per_s"[, "val_loss", "recall@1_i2t",
                      "recall@1_t2i", "recall@5_i2t", "recall@5_t2i"]} line per logged step; "loss" is the
                      mean training loss of the steps since the previous line
    tensorboard/      TensorBoard event files of the same scalars
    checkpoints/      Orbax CheckpointManager: the train state every `save_every` steps (async, keep-N)
    best/             Orbax CheckpointManager: φ with the lowest validation loss
    aligner/          the final φ in the aligner checkpoint format (`--aligner` of encode / segment)
    aligner_best/     the best-validation φ in the same format (when validation ran)
    curves.png        training and validation loss against steps
    skipped.txt       the images that could not be read (when any)
    report.json       what `--json` writes

Determinism: the pairs of epoch e are np.random.default_rng([seed, e]).permutation, so the batch of any step
is a function of (seed, step) alone, and φ's initialisation of the seed; nothing else is random. A resumed
run restores the state of the latest complete checkpoint and continues with the same batches, so its losses
equal an uninterrupted run's step for step. Jitted chunks of steps never cross a multiple of `log_every`,
`eval_every` or `save_every`, so both runs compile the same programs.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.checkpoint import check_finite
from sedino_jax.errors import SedinoError
from sedino_jax.io import check_writable, claim_output_dir
from sedino_jax.log import get_logger
from train.config import AlignerTrainConfig, validate
from train.metrics_log import plot_curves, truncate_metrics, write_line
from train.train_state import check_unmarked_run, restore_verified, seal, stop_if_diverged

log = get_logger(__name__)
ALIGNER_RUN_KIND = "train-aligner"  # the owner marker of a `sedino train aligner` --out


@dataclasses.dataclass
class Split:
    """Device-ready pairs of one split: image rows into `heads`, text rows into `text`."""

    heads: np.ndarray  # (N, H, D)
    text: np.ndarray  # (U, P)
    pair_image: np.ndarray  # (M,)
    pair_text: np.ndarray  # (M,)
    captions: list[str]  # (M,)

    @property
    def num_pairs(self) -> int:
        return len(self.pair_image)


def _split_from(features, images: np.ndarray) -> Split:
    """The pairs of `images` (indices into features), images re-indexed densely."""
    images = np.asarray(sorted(images), np.int64)
    remap = np.full(len(features.ok), -1, np.int64)
    remap[images] = np.arange(len(images))
    keep = remap[features.pair_image] >= 0
    return Split(features.heads[images], features.text, remap[features.pair_image[keep]],
                 features.pair_text[keep], [c for c, k in zip(features.captions, keep, strict=True) if k])


def batch_indices(split: Split, seed: int, step: int, count: int, batch_size: int) -> tuple[np.ndarray,
                                                                                           np.ndarray]:
    """(image_idx, text_idx), each (count, B), of steps step .. step + count - 1 (0-based)."""
    per_epoch = split.num_pairs // batch_size
    rows, cache = [], {}
    for s in range(step, step + count):
        epoch, k = divmod(s, per_epoch)
        if epoch not in cache:
            cache[epoch] = np.random.default_rng([seed, epoch]).permutation(split.num_pairs)
        rows.append(cache[epoch][k * batch_size : (k + 1) * batch_size])
    pairs = np.stack(rows)  # (count, B)
    return split.pair_image[pairs].astype(np.int32), split.pair_text[pairs].astype(np.int32)


def _next_boundary(step: int, total: int, config: AlignerTrainConfig) -> int:
    nxt = [total, step + config.steps_per_call]
    for every in (config.log_every, config.eval_every, config.save_every):
        nxt.append((step // every + 1) * every)
    return min(nxt)


def _validate_paths(config: AlignerTrainConfig) -> None:
    from train.features import checkpoint_family

    for name, value in (("--data", config.data), ("--dinov2", config.dinov2), ("--clip", config.clip),
                        ("--out", config.out)):
        if not value:
            raise SedinoError(f"{name} is required")
    checkpoint_family(config.dinov2, "dinov2", "--dinov2")
    checkpoint_family(config.clip, "clip", "--clip")


def _features(data, config: AlignerTrainConfig, mesh, progress: bool, towers=None):
    from train.features import extract_features

    return extract_features(
        data, dinov2=config.dinov2, clip=config.clip, image_size=config.image_size, preset=config.preset,
        bf16=config.bf16, cache_dir=config.cache_dir, cache_dtype=config.cache_dtype,
        extract_batch=config.extract_batch, text_batch=config.text_batch, shard_size=config.shard_size,
        workers=config.workers, mesh=mesh, progress=progress, towers=towers)


def _validation_metrics(params, val: Split, config, loss_fn, scores_fn, batch: int) -> dict:
    """Validation loss over consecutive batches of the val pairs, and recall@1/@5 over all of them."""
    from train.aligner import recall_at_k

    heads = jnp.asarray(val.heads)
    text_table = jnp.asarray(val.text)
    losses = []
    for start in range(0, val.num_pairs - batch + 1, batch):
        sl = slice(start, start + batch)
        losses.append(float(loss_fn(params, heads[val.pair_image[sl]], text_table[val.pair_text[sl]])))
    text = text_table[val.pair_text]  # (M, P)
    scores = np.concatenate([np.asarray(scores_fn(params, heads[i : i + 256], text))
                             for i in range(0, heads.shape[0], 256)])  # (N, M)
    recall = recall_at_k(scores, val.pair_image, val.captions)
    out = {"val_loss": float(np.mean(losses))}
    for k in (1, 5):
        out[f"recall@{k}_i2t"] = recall[k]["image_to_text"]
        out[f"recall@{k}_t2i"] = recall[k]["text_to_image"]
    return out


@dataclasses.dataclass
class _Model:
    """φ's train state on the mesh and the jitted functions that step and score it."""

    aligner_config: Any
    state: Any  # TrainState, replicated
    chunk_fn: Any  # (state, heads, text, image_idx, text_idx) -> (state, losses)
    loss_fn: Any
    scores_fn: Any
    schedule: Any  # step -> learning rate
    heads_table: jax.Array  # (N, H, D), replicated
    text_table: jax.Array  # (U, P), replicated
    replicated: jax.sharding.NamedSharding


@dataclasses.dataclass
class _Progress:
    """Where the run stands: the step, the losses since the last log line, the latest line and validation."""

    step: int = 0
    window: list[float] = dataclasses.field(default_factory=list)
    last_line: dict[str, Any] = dataclasses.field(default_factory=dict)
    last_val: dict[str, Any] = dataclasses.field(default_factory=dict)


def train_aligner(config: AlignerTrainConfig, *, resume: bool = False, progress: bool = True,
                  towers: tuple | None = None, after_save: Callable[[int], None] | None = None) -> dict:
    """Run one training (see the module docstring); returns the report `--json` writes. `after_save(step)`
    is called right after the (asynchronous) save of each checkpoint has been started."""
    started = time.perf_counter()
    out, mesh = _prepare_run(config, resume)
    train, val, skipped, dims = _load_splits(config, out, mesh, progress, towers)
    total = config.steps or config.epochs * (train.num_pairs // config.batch_size)
    model = _build_model(config, dims, train, mesh, total)
    manager, best_manager = _checkpoint_managers(out, config)
    metrics_path = out / "metrics.jsonl"
    if resume and manager.latest_step() is not None:
        model.state = _restore(manager, model, metrics_path, out / "checkpoints", total)
    else:  # a fresh run (or --resume with nothing saved yet)
        metrics_path.unlink(missing_ok=True)
    run = _resumed_progress(int(model.state.step), metrics_path)
    _train_steps(config, model, train, val, total, run, manager, best_manager, out, progress, after_save)
    _save_aligners(model, manager, best_manager, out)
    if metrics_path.stat().st_size:
        plot_curves(metrics_path, out / "curves.png")
    last_val = run.last_val
    report = {
        "steps": run.step,
        "final_loss": run.last_line.get("loss"),
        "val_loss": last_val.get("val_loss"),
        **{f"recall@{k}": {"image_to_text": last_val.get(f"recall@{k}_i2t"),
                           "text_to_image": last_val.get(f"recall@{k}_t2i")} for k in (1, 5)},
        "images_skipped": len(skipped),
        "checkpoint": str(out / "aligner"),
        "seconds": time.perf_counter() - started,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    return report


def _prepare_run(config: AlignerTrainConfig, resume: bool) -> tuple[Path, jax.sharding.Mesh]:
    """The config checked, the output folder (absolute) and the device mesh."""
    from train.features import make_mesh

    validate(config)
    _validate_paths(config)
    out = check_writable(config.out, "--out", directory=True)
    check_unmarked_run(out, ALIGNER_RUN_KIND, "checkpoints")  # an older run: how to adopt it, nothing touched
    ckpt_dir = out / "checkpoints"
    if not resume and ckpt_dir.is_dir() and any(p.name.isdigit() for p in ckpt_dir.iterdir()):
        raise SedinoError(f"{out} already holds a run's checkpoints; pass --resume to continue it or choose "
                          "another --out")
    mesh = make_mesh()
    devices = mesh.devices.size
    if config.batch_size % devices:
        raise SedinoError(f"batch size {config.batch_size} is not a multiple of the {devices} devices")
    # a user's folder is refused, nothing touched; ours is marked before anything is written inside
    return claim_output_dir(out, ALIGNER_RUN_KIND, resume=True, what="--out"), mesh


def _load_splits(config: AlignerTrainConfig, out: Path, mesh, progress: bool, towers
                 ) -> tuple[Split, Split | None, list[str], tuple[int, int]]:
    """The training and validation pairs (features extracted or read from the cache), the skipped images
    and (text_dim, vision_dim). Validation: --val-data, else a seeded share of the training images."""
    from train.data import parse_source

    train_data = parse_source(config.data, config)
    val_data = parse_source(config.val_data, config) if config.val_data else None
    out.mkdir(parents=True, exist_ok=True)
    features = _features(train_data, config, mesh, progress, towers)
    skipped = list(features.skipped)
    good = np.flatnonzero(features.ok)
    if val_data is not None:
        val_features = _features(val_data, config, mesh, progress, towers)
        skipped += val_features.skipped
        val = _split_from(val_features, np.flatnonzero(val_features.ok))
        train = _split_from(features, good)
    else:
        order = np.random.default_rng([config.seed, 2**31 - 1]).permutation(good)
        n_val = min(config.val_max_images, int(round(config.val_fraction * len(good))))
        n_val = max(n_val, 1) if config.val_fraction > 0 and len(good) > 1 else 0
        val = _split_from(features, order[:n_val]) if n_val else None
        train = _split_from(features, order[n_val:])
    if skipped:
        (out / "skipped.txt").write_text("".join(name + "\n" for name in skipped))
        shown = ", ".join(skipped[: config.max_skipped_names])
        extra = len(skipped) - config.max_skipped_names
        more = f" and {extra} more" if extra > 0 else ""
        log.info(f"skipped {len(skipped)} unreadable image(s): {shown}{more} (all in {out / 'skipped.txt'})")
    if train.num_pairs < config.batch_size:
        raise SedinoError(f"{train.num_pairs} training pairs are fewer than the batch size "
                          f"{config.batch_size}")
    return train, val, skipped, (features.text.shape[-1], features.heads.shape[-1])


def _build_model(config: AlignerTrainConfig, dims: tuple[int, int], train: Split, mesh, total: int) -> _Model:
    """φ initialised from the seed, its optimiser state and the feature tables, replicated on the mesh."""
    from sedino_jax.encoder.aligner import Aligner
    from train.aligner import TrainState, init_params, make_eval_fns, make_optimizer, make_train_chunk

    text_dim, vision_dim = dims
    phi = Aligner.random(text_dim, vision_dim, act=config.act, hidden_layers=config.hidden_layers,
                         seed=config.seed)
    aligner_config = phi.config
    optimizer, schedule = make_optimizer(config, total)
    params = init_params(phi.params, config)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    state = jax.device_put(TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params)), replicated)
    chunk_fn = make_train_chunk(config, aligner_config, optimizer, mesh)
    loss_fn, scores_fn = make_eval_fns(config, aligner_config)
    heads_table = jax.device_put(jnp.asarray(train.heads), replicated)
    text_table = jax.device_put(jnp.asarray(train.text), replicated)
    return _Model(aligner_config, state, chunk_fn, loss_fn, scores_fn, schedule, heads_table, text_table,
                  replicated)


def _checkpoint_managers(out: Path, config: AlignerTrainConfig):
    """The train-state manager (async, keep-N) and the best-validation φ manager."""
    import orbax.checkpoint as ocp

    manager = ocp.CheckpointManager(out / "checkpoints", options=ocp.CheckpointManagerOptions(
        max_to_keep=config.keep, enable_async_checkpointing=True, create=True, cleanup_tmp_directories=True))
    best_manager = ocp.CheckpointManager(out / "best", options=ocp.CheckpointManagerOptions(
        max_to_keep=1, best_fn=lambda m: m["val_loss"], best_mode="min", create=True))
    return manager, best_manager


def _restore(manager, model: _Model, metrics_path: Path, ckpt_dir: Path, total: int):
    """The train state of the latest checkpoint; metric lines past it are dropped."""
    import orbax.checkpoint as ocp

    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=model.replicated),
                            model.state)
    restored = restore_verified(  # a damaged step is never loaded
        manager, lambda step: manager.restore(step, args=ocp.args.StandardRestore(abstract)),
        params_of=lambda state: state.params)
    if restored is None:  # no save ever finished: a fresh run
        metrics_path.unlink(missing_ok=True)
        return model.state
    restored_step, state = restored
    truncate_metrics(metrics_path, restored_step)
    log.info(f"resumed from {ckpt_dir / str(restored_step)} (step {restored_step} of {total})")
    return state


def _resumed_progress(step: int, metrics_path: Path) -> _Progress:
    """The run's progress at `step`; resumed, the report covers the lines already written."""
    run = _Progress(step=step)
    if step and metrics_path.is_file():
        for row in map(json.loads, metrics_path.read_text().splitlines()):
            run.last_line = {**run.last_line, **row}
            if "val_loss" in row:
                run.last_val = {k: v for k, v in row.items() if k.startswith(("val", "recall"))}
    return run


def _train_steps(config: AlignerTrainConfig, model: _Model, train: Split, val: Split | None, total: int,
                 run: _Progress, manager, best_manager, out: Path, progress: bool,
                 after_save: Callable[[int], None] | None = None) -> None:
    """Jitted chunks of steps up to `total`, each ending on a log, validation or save boundary."""
    import orbax.checkpoint as ocp
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(out / "tensorboard"))
    val_batch = min(config.batch_size, val.num_pairs) if val is not None else 0
    bar = tqdm(total=total, initial=run.step, unit="step", desc="train φ", disable=not progress,
               dynamic_ncols=True)
    tick = time.perf_counter()
    ticks_from = run.step
    with open(out / "metrics.jsonl", "a") as metrics_file:
        while run.step < total:
            count = _next_boundary(run.step, total, config) - run.step
            image_idx, text_idx = batch_indices(train, config.seed, run.step, count, config.batch_size)
            model.state, losses = model.chunk_fn(model.state, model.heads_table, model.text_table, image_idx,
                                                 text_idx)
            losses = np.asarray(losses)
            if not np.isfinite(losses).all():  # stop before a NaN reaches a checkpoint or the report
                bad = run.step + int(np.flatnonzero(~np.isfinite(losses))[0]) + 1
                raise SedinoError(f"the loss is not finite (NaN or inf) at step {bad}; stopped, nothing of "
                                  "those steps was saved (lower --lr, or check the data)")
            # the last update of the chunk may diverge with a finite loss: stop before validating or saving it
            stop_if_diverged(model.state.params, step=run.step + count, hint="lower --lr, or check the data")
            run.window.extend(losses.tolist())
            run.step += count
            step = run.step
            bar.update(count)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            line: dict[str, Any] = {}
            if step % config.log_every == 0 or step == total:
                now = time.perf_counter()
                line = _train_line(config, model, run, step, (step - ticks_from) / max(now - tick, 1e-9))
                tick, ticks_from, run.window = now, step, []
            if val is not None and (step % config.eval_every == 0 or step == total):
                run.last_val = _validation_metrics(model.state.params, val, config, model.loss_fn,
                                                   model.scores_fn, val_batch)
                if not np.isfinite(run.last_val["val_loss"]):  # finite but huge weights: no NaN best φ
                    raise SedinoError(f"the validation loss is not finite (NaN or inf) at step {step}; "
                                      "stopped, nothing of those steps was saved (lower --lr, or check the "
                                      "data)")
                best_manager.save(step, args=ocp.args.StandardSave({"phi": model.state.params["phi"]}),
                                  metrics={"val_loss": run.last_val["val_loss"]})
                line = {**(line or {"step": step, "loss": float(losses[-1])}), **run.last_val}
            if line:
                write_line(metrics_file, writer, line, step)
                run.last_line = {**run.last_line, **line}
            if step % config.save_every == 0 or step == total:
                check_finite(model.state.params, where=f"train aligner at step {step}")  # no NaN saved
                manager.save(step, args=ocp.args.StandardSave(model.state), force=True)
                if after_save is not None:
                    after_save(step)
                seal(manager, step)  # the step's manifest, once its files are all written
    bar.close()
    manager.wait_until_finished()
    best_manager.wait_until_finished()
    writer.close()


def _train_line(config: AlignerTrainConfig, model: _Model, run: _Progress, step: int, rate: float) -> dict:
    """The metrics line of a logged step: mean loss since the last line, lr, temperature, steps/s."""
    params = model.state.params
    return {"step": step, "loss": float(np.mean(run.window)), "lr": float(model.schedule(step - 1)),
            "temperature": float(1.0 / np.exp(params["log_scale"]))
            if "log_scale" in params else config.temperature,
            "steps_per_s": rate}


def _save_aligners(model: _Model, manager, best_manager, out: Path) -> None:
    """The final φ to OUT/aligner and the best-validation φ (if any) to OUT/aligner_best."""
    import orbax.checkpoint as ocp

    from sedino_jax.encoder.aligner import Aligner

    final_phi = Aligner(config=model.aligner_config, params=jax.device_get(model.state.params["phi"]))
    final_phi.save(out / "aligner", overwrite=True)
    if best_manager.best_step() is not None:
        best = best_manager.restore(best_manager.best_step(), args=ocp.args.StandardRestore())
        Aligner(config=model.aligner_config, params=jax.device_get(best["phi"])).save(out / "aligner_best",
                                                                                       overwrite=True)
    manager.close()
    best_manager.close()
