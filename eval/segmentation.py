"""Open-vocabulary segmentation evaluation: whole datasets through one compiled program, mmseg's metrics.

Protocol (mmseg's `slide_inference`, as the SCLIP / Talk2DINO harnesses run it):
    resize so the short side is `size` and the long side at most `max_long` (mmseg `Resize((2048, 448),
    keep_ratio=True)`: scale = min(2048 / long, 448 / short), sides rounded); windows crop×crop at
    `stride` (Talk2DINO: 448 / 224; the last window of a row or column flush with the edge; an image
    smaller than a window is zero-padded); per window the method's class masks at patch resolution, upsampled
    bilinearly (align_corners) to the window; windows averaged where they overlap; the average upsampled
    (align_corners) to the ground truth's size; optional PAMR there; a constant background channel first
    for datasets whose class 0 is background; argmax. Without `slide`, the whole image is resized to
    size×size and is one window. Per-window scoring is `Segmenter`'s (`class_cosines`, `class_masks`,
    `background_clean`, `resize_bilinear`'s align-corners matrices).

Fixed shapes. Each image is decoded on the host into a canvas (Hc, Wc) (the dataset's largest size,
rounded up to 32; outliers get a second canvas), and all sizes enter as matrices: window w of image b is
    window_w = R_w · image_b · C_wᵀ            R_w (crop, Hc): rows y..y+crop of the resize matrix (zero
                                                rows past the resized image: the zero padding); C_w columns
    scores_b = Σ_{w of b} A_w · masks_w · B_wᵀ  A_w (Hc, h) = F[:, y:y+crop] · diag(1 / rows covered) · U
where U (crop, h) upsamples patch maps to the window and F (H0, H1) resizes back to the image (both
align-corners); window counts are separable (rows × columns), so the overlap average folds into A and B.
A step takes `batch` images and up to `windows` windows per device; windows are packed greedily and
padded with zero matrices, so a dataset compiles once per canvas. Several devices: the batch is split
over a 1-D `jax.sharding.Mesh` with `shard_map` (images and their windows stay on one device; the
per-class areas are summed with `psum`). Decoding runs in a background thread, a step ahead.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from eval.datasets import IGNORE_INDEX, Sample, SegDataset
from eval.metrics import Areas, SegMetrics, compute_metrics, intersect_and_union
from sedino_jax.encoder.segmentation import PAMR_DILATIONS, class_cosines, class_masks
from sedino_jax.errors import SedinoError

METHODS = ("sedino", "dino-aligner", "maskclip")
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_HIGHEST = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    size: int = 448  # short side (slide) or square side (whole image)
    slide: bool = False
    crop: int | None = None  # window side (default: size)
    stride: int | None = None  # default crop // 2 (Talk2DINO: 224 for 448)
    max_long: int = 2048  # mmseg's Resize scale (2048, size): the long side's cap
    resize_method: str = "bilinear"  # mmseg's Resize (cv2 bilinear); "bicubic" as the training transform
    antialias: bool = False  # False: cv2 / PyTorch sampling; True: PIL's filter
    activation: str = "sigmoid"
    temperature: float = 0.01
    background: float | None = 0.55  # constant channel for datasets whose class 0 is background
    bg_clean: bool = False
    lambda_bg: float = 0.2
    pamr: bool = False
    pamr_iterations: int = 10
    pamr_dilations: tuple[int, ...] = PAMR_DILATIONS
    templates: Any = "talk2dino"
    threshold: float = 0.0  # sedino: minimum head margin for the selected head's weights
    mode: str = "embedding"  # sedino: head similarity (heads.MODES)
    batch: int = 8  # images per device per step
    windows: int | None = None  # windows per device per step (default from the dataset's mean count)
    memory_bytes: int = 4 << 30  # cap on a step's full-resolution score maps per device (shrinks `batch`)

    def __post_init__(self):
        if self.activation not in ("sigmoid", "softmax"):
            raise SedinoError(f"activation must be 'sigmoid' or 'softmax', got {self.activation!r}")
        if self.size <= 0 or (self.crop or 1) <= 0 or (self.stride or 1) <= 0 or self.batch < 1:
            raise SedinoError(f"bad sizes: size {self.size}, crop {self.crop}, stride {self.stride}, "
                              f"batch {self.batch}")

    @property
    def window(self) -> int:
        return (self.crop or self.size) if self.slide else self.size

    @property
    def step(self) -> int:
        return self.stride or self.window // 2


# ----------------------------------------------------------------------------------------- geometry
def resized_size(height: int, width: int, cfg: EvalConfig) -> tuple[int, int]:
    """mmseg's keep-ratio rescale (sides rounded) for slide; (size, size) for whole-image inference."""
    if not cfg.slide:
        return cfg.size, cfg.size
    scale = min(cfg.max_long / max(height, width), cfg.size / min(height, width))
    return int(height * scale + 0.5), int(width * scale + 0.5)


def window_starts(n: int, crop: int, stride: int) -> list[int]:
    """mmseg's slide grid along a side: ceil((n - crop) / stride) + 1 starts, the last flush with the edge."""
    grids = max(n - crop + stride - 1, 0) // stride + 1
    return sorted({max(min(i * stride, n - crop), 0) for i in range(grids)})


@dataclasses.dataclass
class Plan:
    """One image's geometry: original (h0, w0), resized (h1, w1), window corners in the resized image."""

    index: int
    h0: int
    w0: int
    h1: int
    w1: int
    windows: list[tuple[int, int]]


def plan(index: int, height: int, width: int, cfg: EvalConfig) -> Plan:
    h1, w1 = resized_size(height, width, cfg)
    crop = cfg.window
    windows = [(y, x) for y in window_starts(h1, crop, cfg.step) for x in window_starts(w1, crop, cfg.step)]
    return Plan(index, height, width, h1, w1, windows)


def _axis_matrices(n0: int, n1: int, starts: Sequence[int], crop: int, patches: int, canvas: int,
                   cfg: EvalConfig) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Per window start along one axis: the input matrix (crop, canvas) and the output matrix
    (canvas, patches) described in the module docstring."""
    from sedino_jax.towers.image import resize_matrix

    down = resize_matrix(n0, n1, method=cfg.resize_method, antialias=cfg.antialias)  # (n1, n0)
    back = resize_matrix(n1, n0, method="bilinear", antialias=False, align_corners=True)  # (n0, n1)
    up = resize_matrix(patches, crop, method="bilinear", antialias=False, align_corners=True)  # (crop, p)
    covered = np.zeros(n1, np.float32)
    for s in starts:
        covered[s : s + crop] += 1
    ins, outs = {}, {}
    for s in starts:
        valid = min(crop, n1 - s)
        rows = np.zeros((crop, canvas), np.float32)
        rows[:valid, :n0] = down[s : s + valid]
        out = np.zeros((canvas, patches), np.float32)
        out[:n0] = (back[:, s : s + valid] / covered[s : s + valid]) @ up[:valid]
        ins[s], outs[s] = rows, out
    return ins, outs


# ------------------------------------------------------------------------------------------ methods
@dataclasses.dataclass
class Method:
    """A dense scorer: `fn(params, windows (N, crop, crop, 3) normalised, text) -> (N, C, h, w)` masks in
    activation space, with its normalisation, patch size and (replicated) params and class text."""

    name: str
    fn: Callable
    params: Any
    text: Any
    mean: tuple[float, ...]
    std: tuple[float, ...]
    patch_size: int
    bg_clean: bool = False


def _text(clip: Any, synonyms: list[list[str]], templates: Any) -> tuple[np.ndarray, np.ndarray]:
    from sedino_jax.towers.prompts import class_text_embeddings

    emb = class_text_embeddings(clip, synonyms, templates)
    return emb.embeddings, emb.mask  # (C, S, P), (C, S)


def dino_method(name: str, dinov2: Any, clip: Any, aligner: Any, synonyms: list[list[str]],
                cfg: EvalConfig) -> Method:
    """`dino-aligner`: max over synonyms of cos(v_p, φ(t)) (Talk2DINO). `sedino`: per class (and synonym)
    the head chosen by `select_heads` against φ(t), its mean-one weights w_p applied, scored as
    ⟨ṽ_p, φ̂(t)⟩ / ‖v_p‖ = w_p · cos(v_p, φ(t)): the plain cosine of ṽ_p = w_p v_p would ignore w, since a
    cosine is blind to positive factors. Below `threshold` margin w = 1, i.e. dino-aligner."""
    from sedino_jax.encoder.aligner import apply_aligner
    from sedino_jax.encoder.heads import cls_patch_logits, l2_normalize, select_heads
    from sedino_jax.towers.image import IMAGENET_MEAN, IMAGENET_STD

    raw, mask = _text(clip, synonyms, cfg.templates)
    aligned = np.asarray(l2_normalize(apply_aligner(aligner.params, jnp.asarray(raw), aligner.config)))
    module, registers = dinov2.module, dinov2.config.num_register_tokens
    options = dict(activation=cfg.activation, temperature=cfg.temperature, bg_clean=cfg.bg_clean,
                   lambda_bg=cfg.lambda_bg)
    selection = name == "sedino"
    threshold, mode = cfg.threshold, cfg.mode

    def one(patches, logits, text, syn_mask):  # (h, w, D), (H, P), (C, S, D), (C, S)
        if selection:
            c, s, d = text.shape
            _, sel = select_heads(patches[None], logits[None], text.reshape(c * s, d),
                                  syn_mask.reshape(1, c * s), threshold=threshold, mode=mode)
            score = (sel.weights * sel.dense_similarity)[0].reshape(c, s, *patches.shape[:2])
            cos = jnp.where(syn_mask[:, :, None, None], score, -jnp.inf).max(axis=1)  # (C, h, w)
        else:
            cos = class_cosines(patches, text, syn_mask)
        return class_masks(cos, patches, logits, text, syn_mask, **options)

    def fn(params, windows, text):
        out = module.apply({"params": params}, windows)
        patches = out.patch_tokens.astype(jnp.float32)  # (N, h, w, D)
        logits = cls_patch_logits(out.attn_logits, registers).astype(jnp.float32)  # (N, H, P)
        return jax.vmap(one, in_axes=(0, 0, None, None))(patches, logits, *text)

    return Method(name, fn, dinov2.params, (aligned, mask), IMAGENET_MEAN, IMAGENET_STD,
                  dinov2.config.patch_size, cfg.bg_clean)


def maskclip_method(clip: Any, synonyms: list[list[str]], cfg: EvalConfig) -> Method:
    """MaskCLIP: cos(f_p, t̂) with f_p `towers.maskclip.maskclip_features`, t the template-mean CLIP
    text embedding; the activation and background rule as the other methods (no background cleaning:
    it needs DINOv2's heads)."""
    from sedino_jax.encoder.heads import l2_normalize
    from sedino_jax.towers.image import CLIP_MEAN, CLIP_STD
    from sedino_jax.towers.maskclip import maskclip_features

    raw, mask = _text(clip, synonyms, cfg.templates)
    unit = np.asarray(l2_normalize(jnp.asarray(raw)))
    config, dtype = clip.config, clip.dtype
    options = dict(activation=cfg.activation, temperature=cfg.temperature)

    def fn(params, windows, text):
        feats = maskclip_features(params, config, windows, dtype=dtype)  # (N, h, w, P)
        one = lambda f, t, m: class_masks(class_cosines(f, t, m), f, None, t, m, **options)  # noqa: E731
        return jax.vmap(one, in_axes=(0, None, None))(feats, *text)

    return Method("maskclip", fn, clip.params, (unit, mask), CLIP_MEAN, CLIP_STD,
                  clip.config.vision.patch_size)


def scored_classes(dataset: SegDataset, cfg: EvalConfig) -> list[list[str]]:
    """The classes a method scores with text: all of them, or all but class 0 when a dataset's background
    is the constant channel."""
    if dataset.has_background and cfg.background is not None:
        return dataset.class_names[1:]
    return dataset.class_names


def build_method(name: str, synonyms: list[list[str]], cfg: EvalConfig, *, dinov2: Any = None,
                 clip: Any = None, aligner: Any = None) -> Method:
    if name not in METHODS:
        raise SedinoError(f"unknown method {name!r}; expected one of {', '.join(METHODS)} or 'all'")
    if name == "maskclip":
        if cfg.bg_clean:
            warnings.warn("maskclip has no DINOv2 heads: background cleaning is skipped", stacklevel=2)
        return maskclip_method(clip, synonyms, cfg)
    return dino_method(name, dinov2, clip, aligner, synonyms, cfg)


# ---------------------------------------------------------------------------------------------- PAMR
def pamr_padded(image: jax.Array, masks: jax.Array, valid: jax.Array, iterations: int = 10,
                dilations: tuple[int, ...] = PAMR_DILATIONS) -> jax.Array:
    """`segmentation.pamr` of the top-left (h, w) = `valid` part of a padded canvas: image (K, Hc, Wc),
    masks (C, Hc, Wc). Each pass pads by gathering with indices clamped to the valid part (PAMR's edge
    replication of the unpadded image), so inside it the result equals `pamr` on the cropped arrays."""
    height, width = image.shape[-2:]
    pad = max(dilations)
    rows = jnp.clip(jnp.arange(height + 2 * pad) - pad, 0, valid[0] - 1)  # (Hc + 2p,)
    cols = jnp.clip(jnp.arange(width + 2 * pad) - pad, 0, valid[1] - 1)

    def padded(x):  # (..., Hc, Wc) -> (..., Hc + 2p, Wc + 2p), edges of the valid part replicated
        return jnp.take(jnp.take(x, rows, axis=-2), cols, axis=-1)

    def shift(x, dy, dx):  # of a padded array: the value at (y + dy, x + dx)
        return x[..., pad + dy : pad + dy + height, pad + dx : pad + dx + width]

    taps = [(dy * d, dx * d) for d in dilations for dy, dx in _NEIGHBOURS]
    image = padded(image.astype(jnp.float32))
    center = shift(image, 0, 0)
    windows = jnp.stack([center] * len(dilations) + [shift(image, dy, dx) for dy, dx in taps])
    std = jnp.std(windows, axis=0, ddof=1)  # (K, Hc, Wc)
    diffs = jnp.stack([jnp.abs(center - shift(image, dy, dx)) for dy, dx in taps])  # (8·n, K, Hc, Wc)
    affinity = jax.nn.softmax((-diffs / (1e-8 + 0.1 * std)).mean(axis=1), axis=0)  # (8·n, Hc, Wc)

    def step(m, _):
        p = padded(m)
        return sum(affinity[k] * shift(p, dy, dx) for k, (dy, dx) in enumerate(taps)), None

    refined, _ = jax.lax.scan(step, masks.astype(jnp.float32), None, length=iterations)
    return refined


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

    mean = jnp.asarray(method.mean, jnp.float32) * 255.0
    std = jnp.asarray(method.std, jnp.float32) * 255.0

    def body(params, text, batch):
        images = batch["images"].astype(jnp.float32)  # (B, Hc, Wc, 3), 0..255
        normalised = (images - mean) / std
        # windows: R · image · Cᵀ (zero rows outside the resized image = zero padding after normalising)
        src = normalised[batch["win_image"]]  # (N, Hc, Wc, 3)
        tmp = jnp.einsum("nrH,nHWk->nrWk", batch["win_rows"], src, precision=_HIGHEST)
        windows = jnp.einsum("nrWk,ncW->nrck", tmp, batch["win_cols"], precision=_HIGHEST)  # (N, c, c, 3)
        masks = method.fn(params, windows, text).astype(jnp.float32)  # (N, C', h, w)
        per_image = masks[batch["out_window"]]  # (B, K, C', h, w)
        tmp = jnp.einsum("bkHh,bkchw->bkcHw", batch["out_rows"], per_image, precision=_HIGHEST)
        scores = jnp.einsum("bkcHw,bkWw->bcHW", tmp, batch["out_cols"], precision=_HIGHEST)  # (B, C', Hc, Wc)
        if cfg.pamr:
            rgb = images.transpose(0, 3, 1, 2)  # (B, 3, Hc, Wc)
            refine = lambda im, m, v: pamr_padded(im, m, v, cfg.pamr_iterations,  # noqa: E731
                                                  tuple(cfg.pamr_dilations))
            scores = jax.vmap(refine)(rgb, scores, batch["valid"])
        if background is not None:
            const = jnp.full((scores.shape[0], 1, *scores.shape[2:]), background, scores.dtype)
            scores = jnp.concatenate([const, scores], axis=1)
        pred = jnp.argmax(scores, axis=1).astype(jnp.int32)  # (B, Hc, Wc)
        areas = jax.lax.psum(_areas(pred, batch["labels"], num_classes), "d")
        return pred.astype(jnp.uint8 if num_classes <= 256 else jnp.int32), areas

    sharded = jax.shard_map(body, mesh=mesh, in_specs=(P(), P(), P("d")), out_specs=(P("d"), P()))
    return jax.jit(sharded)


# ------------------------------------------------------------------------------------------- batching
@dataclasses.dataclass
class Bucket:
    canvas: tuple[int, int]
    plans: list[Plan]
    windows_max: int  # most windows of one image (K)


def _round_up(n: int, multiple: int = 32) -> int:
    return -(-n // multiple) * multiple


def make_buckets(plans: list[Plan]) -> list[Bucket]:
    """One canvas for the images up to the 95th percentile size per side, one for the rest (if any)."""
    heights = np.array([p.h0 for p in plans])
    widths = np.array([p.w0 for p in plans])
    hq, wq = int(np.percentile(heights, 95, method="higher")), int(np.percentile(widths, 95, method="higher"))
    small = [p for p in plans if p.h0 <= hq and p.w0 <= wq]
    large = [p for p in plans if not (p.h0 <= hq and p.w0 <= wq)]
    buckets = []
    for group in (small, large):
        if group:
            canvas = (_round_up(max(p.h0 for p in group)), _round_up(max(p.w0 for p in group)))
            buckets.append(Bucket(canvas, group, max(len(p.windows) for p in group)))
    return buckets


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


class _Matrices:
    """Per (image size) cache of the window / output matrices of one canvas and method."""

    def __init__(self, cfg: EvalConfig, canvas: tuple[int, int], patches: int):
        self.cfg, self.canvas, self.patches = cfg, canvas, patches
        self._cache: dict[tuple[int, int], tuple] = {}

    def __call__(self, p: Plan):
        key = (p.h0, p.w0)
        if key not in self._cache:
            crop, cfg = self.cfg.window, self.cfg
            ys, xs = sorted({y for y, _ in p.windows}), sorted({x for _, x in p.windows})
            self._cache[key] = (_axis_matrices(p.h0, p.h1, ys, crop, self.patches, self.canvas[0], cfg),
                                _axis_matrices(p.w0, p.w1, xs, crop, self.patches, self.canvas[1], cfg))
        return self._cache[key]


def host_batch(groups: list[list[tuple[Plan, Sample]]], bucket: Bucket, cfg: EvalConfig, batch: int,
               windows: int, matrices: _Matrices) -> dict[str, np.ndarray]:
    """Numpy arrays of one step: `groups` (one per device) of (plan, decoded sample)."""
    hc, wc = bucket.canvas
    crop, k, hp = cfg.window, bucket.windows_max, matrices.patches
    g = len(groups)
    out = {
        "images": np.zeros((g, batch, hc, wc, 3), np.uint8),
        "labels": np.full((g, batch, hc, wc), IGNORE_INDEX, np.uint8),
        "valid": np.ones((g, batch, 2), np.int32),
        "win_image": np.zeros((g, windows), np.int32),
        "win_rows": np.zeros((g, windows, crop, hc), np.float32),
        "win_cols": np.zeros((g, windows, crop, wc), np.float32),
        "out_window": np.zeros((g, batch, k), np.int32),
        "out_rows": np.zeros((g, batch, k, hc, hp), np.float32),
        "out_cols": np.zeros((g, batch, k, wc, hp), np.float32),
    }
    for d, group in enumerate(groups):
        w = 0
        for b, (p, sample) in enumerate(group):
            out["images"][d, b, : p.h0, : p.w0] = sample.image
            out["labels"][d, b, : p.h0, : p.w0] = sample.label
            out["valid"][d, b] = (p.h0, p.w0)
            (rin, rout), (cin, cout) = matrices(p)
            for j, (y, x) in enumerate(p.windows):
                out["win_image"][d, w] = b
                out["win_rows"][d, w], out["win_cols"][d, w] = rin[y], cin[x]
                out["out_window"][d, b, j] = w
                out["out_rows"][d, b, j], out["out_cols"][d, b, j] = rout[y], cout[x]
                w += 1
    return {key: v.reshape(g * v.shape[1], *v.shape[2:]) for key, v in out.items()}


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


def check_writable(path: str | os.PathLike | None, is_dir: bool) -> None:
    """Create the folder (or the file's folder) now and check it can be written, before any work."""
    if path is None:
        return
    folder = str(path) if is_dir else (os.path.dirname(os.path.abspath(str(path))) or ".")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise SedinoError(f"cannot create {folder} ({error})") from None
    if not os.access(folder, os.W_OK):
        raise SedinoError(f"{folder} is not writable")
    if not is_dir and os.path.isdir(str(path)):
        raise SedinoError(f"{path} is a folder; expected a file path")


def evaluate(dataset: SegDataset, method: Method, cfg: EvalConfig, *, limit: int | None = None,
             save_predictions: str | None = None, panels: str | None = None, num_panels: int = 8,
             devices: Sequence[Any] | None = None, progress: bool = True) -> EvalResult:
    """Evaluates `method` on `dataset` (the first `limit` images) and returns mmseg's metrics."""
    from tqdm.auto import tqdm

    from sedino_jax.encoder.segmentation import label_image

    check_writable(save_predictions, True)
    check_writable(panels, True)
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
        for bucket in make_buckets(plans):
            hc, wc = bucket.canvas
            per_image = dataset.num_classes * hc * wc * 4 * (5 if cfg.pamr else 3)
            batch = max(1, min(cfg.batch, cfg.memory_bytes // per_image))
            mean_windows = float(np.mean([len(p.windows) for p in bucket.plans]))
            windows = max(bucket.windows_max, cfg.windows or int(np.ceil(batch * mean_windows)))
            matrices = _Matrices(cfg, bucket.canvas, patches)
            groups = list(pack(bucket.plans, batch, windows))
            steps = [groups[i : i + len(devices)] for i in range(0, len(groups), len(devices))]
            pending = None
            for host, samples in _prefetch(steps, dataset, pool, bucket, cfg, batch, windows, matrices,
                                           len(devices)):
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


def _prefetch(steps, dataset, pool, bucket, cfg, batch, windows, matrices, num_devices):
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
                out.put((host_batch(paired, bucket, cfg, batch, windows, matrices), paired))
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
