"""Open-vocabulary segmentation evaluation: whole datasets through the segmentation engine, mmseg's metrics.

Protocol (mmseg's `slide_inference`, as the SCLIP / Talk2DINO harnesses run it): the engine of
`sedino_jax.encoder.segmentation` (the one `Segmenter` runs) with mmseg's resize: the short side `size`,
the long side at most `max_long` (mmseg `Resize((2048, 448), keep_ratio=True)`: scale = min(2048 / long,
448 / short), sides rounded), bilinear; windows crop×crop at `stride` (Talk2DINO: 448 / 224); a constant
background channel first for datasets whose class 0 is background. Without `slide`, the whole image is
resized to size×size and is one window.

The loop. Images are decoded on the host into a canvas (Hc, Wc) (the dataset's largest size, rounded up to
32; outliers get a second canvas) and enter the engine with their window matrices (`encoder.windows`). A
step takes `batch` images and up to `windows` windows per device; windows are packed greedily and padded
with zero matrices, so a dataset compiles once per canvas. Several devices: the batch is split over a 1-D
`jax.sharding.Mesh` with `shard_map` (images and their windows stay on one device; the per-class areas are
summed with `psum`). Decoding runs in a background thread, a step ahead.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from eval.datasets import IGNORE_INDEX, Sample, SegDataset
from eval.metrics import Areas, SegMetrics, compute_metrics, intersect_and_union
from sedino_jax.encoder.scoring import METHODS, Method, build_method  # noqa: F401 (the evaluation's API)
from sedino_jax.encoder.segmentation import SegmentationConfig, engine
from sedino_jax.encoder.windows import Canvas, Plan, WindowMatrices, batch_arrays, plan
from sedino_jax.errors import SedinoError
from sedino_jax.io import check_writable


@dataclasses.dataclass(frozen=True)
class EvalConfig(SegmentationConfig):
    """The engine's protocol with mmseg's defaults, and the loop's batch sizes."""

    rescale: str = "mmseg"
    resize_method: str = "bilinear"  # mmseg's Resize (cv2 bilinear); "bicubic" as the training transform
    antialias: bool = False  # False: cv2 / PyTorch sampling; True: PIL's filter
    round_uint8: bool = False  # True (with antialias): PIL's 8-bit resampling, as `Segmenter`
    batch: int = 8  # images per device per step
    windows: int | None = None  # windows per device per step (default from the dataset's mean count)
    memory_bytes: int = 4 << 30  # cap on a step's full-resolution score maps per device (shrinks `batch`)

    def __post_init__(self):
        super().__post_init__()
        if self.batch < 1:
            raise SedinoError(f"bad batch {self.batch}: expected at least 1 image per device")


def scored_classes(dataset: SegDataset, cfg: EvalConfig) -> list[list[str]]:
    """The classes a method scores with text: all of them, or all but class 0 when a dataset's background
    is the constant channel."""
    if dataset.has_background and cfg.background is not None:
        return dataset.class_names[1:]
    return dataset.class_names


# ------------------------------------------------------------------------------------- device program
def _areas(pred: jax.Array, label: jax.Array, num_classes: int) -> jax.Array:
    """(4, C) int32 intersect, union, pred, label areas of a batch (mmseg's histograms, 255 ignored)."""
    label = label.astype(jnp.int32)
    keep = label != IGNORE_INDEX

    def hist(x, m):
        return jnp.zeros(num_classes, jnp.int32).at[jnp.where(m, x, num_classes)].add(1, mode="drop")

    inter = hist(pred, keep & (pred == label))
    area_pred, area_label = hist(pred, keep), hist(label, keep & (label < num_classes))
    return jnp.stack([inter, area_pred + area_label - inter, area_pred, area_label])


def make_step(method: Method, cfg: EvalConfig, num_classes: int, background: float | None,
              mesh: jax.sharding.Mesh) -> Callable:
    """The jitted step: (params, text, batch dict) -> (pred (G·B, Hc, Wc) uint8, areas (4, C) int32)."""
    from jax.sharding import PartitionSpec as P

    scores_of = engine(method, cfg, background)

    def body(params, text, batch):
        pred = jnp.argmax(scores_of(params, text, batch), axis=1).astype(jnp.int32)  # (B, Hc, Wc)
        areas = jax.lax.psum(_areas(pred, batch["labels"], num_classes), "d")
        return pred.astype(jnp.uint8 if num_classes <= 256 else jnp.int32), areas

    sharded = jax.shard_map(body, mesh=mesh, in_specs=(P(), P(), P("d")), out_specs=(P("d"), P()))
    return jax.jit(sharded)


# ------------------------------------------------------------------------------------------- batching
@dataclasses.dataclass
class Bucket:
    canvas: Canvas
    plans: list[Plan]


def make_buckets(plans: list[Plan], cfg: EvalConfig) -> list[Bucket]:
    """One canvas for the images up to the 95th percentile size per side, one for the rest (if any)."""
    heights = np.array([p.h0 for p in plans])
    widths = np.array([p.w0 for p in plans])
    hq, wq = int(np.percentile(heights, 95, method="higher")), int(np.percentile(widths, 95, method="higher"))
    small = [p for p in plans if p.h0 <= hq and p.w0 <= wq]
    large = [p for p in plans if not (p.h0 <= hq and p.w0 <= wq)]
    return [Bucket(Canvas.of(group, cfg), group) for group in (small, large) if group]


def pack(plans: list[Plan], batch: int, windows: int) -> Iterator[list[Plan]]:
    """Greedy groups of at most `batch` images and `windows` windows, in order."""
    group, count = [], 0
    for p in plans:
        n = len(p.windows)
        if group and (len(group) == batch or count + n > windows):
            yield group
            group, count = [], 0
        group.append(p)
        count += n
    if group:
        yield group


def host_batch(groups: list[list[tuple[Plan, Sample]]], batch: int, windows: int,
               matrices: WindowMatrices) -> dict[str, np.ndarray]:
    """Numpy arrays of one step: `groups` (one per device) of (plan, decoded sample): the engine's arrays
    and the ground truth, padded with IGNORE_INDEX."""
    out = batch_arrays([[(p, s.image) for p, s in group] for group in groups], matrices, batch, windows)
    hc, wc = matrices.canvas.images
    labels = np.full((len(groups), batch, hc, wc), IGNORE_INDEX, np.uint8)
    for d, group in enumerate(groups):
        for b, (p, sample) in enumerate(group):
            labels[d, b, : p.h0, : p.w0] = sample.label
    out["labels"] = labels.reshape(-1, hc, wc)
    return out


# ------------------------------------------------------------------------------------------ evaluation
@dataclasses.dataclass
class EvalResult:
    metrics: SegMetrics
    areas: Areas
    seconds: float  # wall time of the loop, compile included
    images_per_second: float  # over the steps after the first (compile excluded)
    devices: int
    first_seconds: float = 0.0  # from the start until the first step's results (compilation included)
    first_images: int = 0  # images in that first step




def evaluate(dataset: SegDataset, method: Method, cfg: EvalConfig, *, limit: int | None = None,
             save_predictions: str | None = None, panels: str | None = None, num_panels: int = 8,
             devices: Sequence[Any] | None = None, progress: bool = True) -> EvalResult:
    """Evaluates `method` on `dataset` (the first `limit` images) and returns mmseg's metrics."""
    from tqdm.auto import tqdm

    from sedino_jax.encoder.segmentation import label_image

    for folder, what in ((save_predictions, "save_predictions"), (panels, "panels")):
        if folder is not None:  # checked and made before any work
            check_writable(folder, what, directory=True).mkdir(parents=True, exist_ok=True)
    crop = cfg.window
    if crop % method.patch_size:
        raise SedinoError(f"window {crop} is not a multiple of {method.name}'s patch {method.patch_size}")
    n = len(dataset) if limit is None else min(limit, len(dataset))
    if n == 0:
        raise SedinoError(f"{dataset.name}: no images to evaluate")
    names = dataset.display_names()
    background = cfg.background if dataset.has_background else None
    devices = list(devices or jax.devices())
    mesh = jax.sharding.Mesh(np.array(devices), ("d",))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
    params = jax.device_put(method.params, replicated)
    text = jax.device_put(jax.tree.map(jnp.asarray, method.text), replicated)
    step = make_step(method, cfg, dataset.num_classes, background, mesh)
    plans = [plan(i, *dataset.size(i), cfg) for i in range(n)]
    patches = crop // method.patch_size
    total = Areas.zeros(dataset.num_classes)
    bar = tqdm(total=n, unit="img", desc=f"{dataset.name} {method.name}", disable=not progress)
    start = time.perf_counter()
    state = {"panels": 0, "first_done": None, "after_first": 0, "first_images": 0}
    pool = ThreadPoolExecutor(max(2, min(8, (os.cpu_count() or 2))))

    def finish(pending):
        finished = _finish(pending, total, bar, save_predictions, panels, num_panels, state["panels"], names,
                           label_image)
        state["panels"] = finished[0]
        if state["first_done"] is None:
            state["first_done"] = time.perf_counter()  # the first results: compilation is behind us
            state["first_images"] = finished[1]
        else:
            state["after_first"] += finished[1]

    try:
        for bucket in make_buckets(plans, cfg):
            hc, wc = bucket.canvas.images
            per_image = dataset.num_classes * hc * wc * 4 * (5 if cfg.pamr else 3)
            batch = max(1, min(cfg.batch, cfg.memory_bytes // per_image))
            mean_windows = float(np.mean([len(p.windows) for p in bucket.plans]))
            windows = max(bucket.canvas.windows_max, cfg.windows or int(np.ceil(batch * mean_windows)))
            matrices = WindowMatrices(cfg, bucket.canvas, patches)
            groups = list(pack(bucket.plans, batch, windows))
            steps = [groups[i : i + len(devices)] for i in range(0, len(groups), len(devices))]
            pending = None
            for host, samples in _prefetch(steps, dataset, pool, batch, windows, matrices, len(devices)):
                arrays = {k: jax.device_put(v, split) for k, v in host.items()}
                result = step(params, text, arrays)  # async dispatch: the next batch decodes meanwhile
                if pending is not None:
                    finish(pending)
                pending = (result, samples, batch)
            if pending is not None:
                finish(pending)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
        bar.close()
    end = time.perf_counter()
    seconds = end - start
    timed = end - state["first_done"] if state["first_done"] else 0.0
    rate = state["after_first"] / timed if state["after_first"] and timed > 0 else n / seconds
    return EvalResult(compute_metrics(total, names, n), total, seconds, rate, len(devices),
                      (state["first_done"] or end) - start, state["first_images"])


def _prefetch(steps, dataset, pool, batch, windows, matrices, num_devices):
    """Decodes and packs step i + 1 in a background thread while step i runs."""
    out: queue.Queue = queue.Queue(maxsize=2)
    stop = threading.Event()

    def work():
        try:
            for groups in steps:
                if stop.is_set():
                    return
                flat = [p for group in groups for p in group]
                samples = list(pool.map(lambda p: dataset.load(p.index), flat))
                it = iter(samples)
                paired = [[(p, next(it)) for p in group] for group in groups]
                paired += [[] for _ in range(num_devices - len(paired))]  # idle devices: padding only
                out.put((host_batch(paired, batch, windows, matrices), paired))
            out.put(None)
        except BaseException as error:  # surfaced in the main thread
            out.put(error)

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        while True:
            item = out.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            host, paired = item
            yield host, paired
    finally:
        stop.set()


def _finish(pending, total, bar, save_predictions, panels, num_panels, panel_count, names, label_image
            ) -> tuple[int, int]:
    (pred, areas), paired, batch = pending
    total += Areas.from_stacked(np.asarray(areas))
    count = sum(len(group) for group in paired)
    if save_predictions or (panels and panel_count < num_panels):
        pred = np.asarray(pred)
        for d, group in enumerate(paired):
            for b, (p, sample) in enumerate(group):
                labels = pred[d * batch + b, : p.h0, : p.w0]
                if save_predictions:
                    label_image(labels).save(os.path.join(save_predictions, f"{_safe(sample.id)}.png"))
                if panels and panel_count < num_panels:
                    from eval.metrics import save_panel

                    save_panel(os.path.join(panels, f"{_safe(sample.id)}.png"), sample.image, sample.label,
                               labels, names, title=sample.id)
                    panel_count += 1
    bar.update(count)
    return panel_count, count


def _safe(image_id: str) -> str:
    return image_id.replace(os.sep, "_").replace("/", "_")


def evaluate_predictions(dataset: SegDataset, predict: Callable[[Sample], np.ndarray],
                         limit: int | None = None) -> tuple[SegMetrics, Areas]:
    """Host path for any predictor (e.g. saved prediction PNGs): mmseg's metrics over the dataset."""
    n = len(dataset) if limit is None else min(limit, len(dataset))
    total = Areas.zeros(dataset.num_classes)
    for i in range(n):
        sample = dataset.load(i)
        pred = np.asarray(predict(sample))
        if pred.shape != sample.label.shape:
            raise SedinoError(f"{sample.id}: prediction {pred.shape} and label {sample.label.shape} differ")
        total += intersect_and_union(pred, sample.label, dataset.num_classes)
    return compute_metrics(total, dataset.display_names(), n), total
