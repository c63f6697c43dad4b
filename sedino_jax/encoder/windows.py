"""Window geometry of the segmentation engine, decided on the host: every image size enters the compiled
program as matrices, so images of mixed sizes share one program.

Each image (H0, W0) is resized to (H1, W1): the short side `size` for slide windows (transformers'
shortest-edge rule, the long side truncated, or mmseg's keep-ratio rescale: scale = min(max_long / long,
size / short), sides rounded), else size×size; windows crop×crop at `stride` (the last of a row or column
flush with the edge; an image smaller than a window is zero-padded). The image lies in a canvas (Hc, Wc)
(uint8, zero-padded) and window w of image b is
    window_w = R_w · normalise(source_b) · C_wᵀ    R_w (crop, Hs): rows y..y+crop of the resize matrix (zero
                                                    rows past the resized image: the zero padding); C_w cols
    scores_b = Σ_{w of b} A_w · masks_w · B_wᵀ      A_w (Hc, h) = F[:, y:y+crop] · diag(1 / rows covered) · U
where U (crop, h) upsamples patch maps to the window and F (H0, H1) resizes back to the image (both
bilinear, align-corners); window counts are separable (rows × columns), so the overlap average folds
into A and B. With `round_uint8` (PIL's 8-bit resampling, which rounds each pass) the source is the image
resized on the host by PIL and R_w, C_w only select the window; otherwise the source is the image itself
and R_w, C_w resize it in float (`towers.resampling.resize_matrix`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

from sedino_jax.towers.image import shortest_edge_size
from sedino_jax.towers.resampling import resize_matrix


def resized_size(height: int, width: int, cfg: Any) -> tuple[int, int]:
    """The size the windows are cut from: (size, size) for whole-image inference; with slide, the short
    side `size` by `cfg.rescale` ("shortest-edge": the long side truncated; "mmseg": keep-ratio rescale,
    sides rounded, the long side at most `max_long`)."""
    if not cfg.slide:
        return cfg.size, cfg.size
    if cfg.rescale == "shortest-edge":
        return shortest_edge_size(height, width, cfg.size)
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


def plan(index: int, height: int, width: int, cfg: Any) -> Plan:
    h1, w1 = resized_size(height, width, cfg)
    crop, stride = cfg.window, cfg.step
    windows = [(y, x) for y in window_starts(h1, crop, stride) for x in window_starts(w1, crop, stride)]
    return Plan(index, height, width, h1, w1, windows)


def round_up(n: int, multiple: int = 32) -> int:
    return -(-n // multiple) * multiple


def source_image(image: np.ndarray, p: Plan, cfg: Any) -> np.ndarray:
    """What the windows are cut from: with `round_uint8` the image resized to (h1, w1) by PIL (8-bit, each
    pass rounded: `towers.image.resize(round_uint8=True)` gives the same pixels), else the image."""
    if not cfg.round_uint8:
        return image
    if (p.h1, p.w1) == image.shape[:2]:
        return image
    filt = Image.Resampling.BICUBIC if cfg.resize_method == "bicubic" else Image.Resampling.BILINEAR
    return np.asarray(Image.fromarray(image).resize((p.w1, p.h1), filt))  # (h1, w1, 3) uint8


def axis_matrices(n0: int, n1: int, starts: Sequence[int], crop: int, patches: int, canvas_in: int,
                  canvas_out: int, cfg: Any) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Per window start along one axis: the input matrix (crop, canvas_in) and the output matrix
    (canvas_out, patches) described in the module docstring."""
    if cfg.round_uint8:  # the source is already resized: select the window's pixels
        down = np.eye(n1, dtype=np.float32)
    else:
        down = resize_matrix(n0, n1, method=cfg.resize_method, antialias=cfg.antialias)  # (n1, n0)
    back = resize_matrix(n1, n0, method="bilinear", antialias=False, align_corners=True)  # (n0, n1)
    up = resize_matrix(patches, crop, method="bilinear", antialias=False, align_corners=True)  # (crop, p)
    covered = np.zeros(n1, np.float32)
    for s in starts:
        covered[s : s + crop] += 1
    ins, outs = {}, {}
    for s in starts:
        valid = min(crop, n1 - s)
        rows = np.zeros((crop, canvas_in), np.float32)
        rows[:valid, : down.shape[1]] = down[s : s + valid]
        out = np.zeros((canvas_out, patches), np.float32)
        out[:n0] = (back[:, s : s + valid] / covered[s : s + valid]) @ up[:valid]
        ins[s], outs[s] = rows, out
    return ins, outs


@dataclasses.dataclass(frozen=True)
class Canvas:
    """The padded shapes of one compiled program: images (Hc, Wc); with `round_uint8` the resized sources
    (Hs, Ws) (else the images are the sources); `windows_max` windows of one image at most (K)."""

    images: tuple[int, int]
    source: tuple[int, int] | None
    windows_max: int

    @classmethod
    def of(cls, plans: Sequence[Plan], cfg: Any, multiple: int = 32) -> Canvas:
        images = (round_up(max(p.h0 for p in plans), multiple), round_up(max(p.w0 for p in plans), multiple))
        source = (max(p.h1 for p in plans), max(p.w1 for p in plans)) if cfg.round_uint8 else None
        return cls(images, source, max(len(p.windows) for p in plans))


class WindowMatrices:
    """Per image size, the window / output matrices of one canvas and patch grid (cached)."""

    def __init__(self, cfg: Any, canvas: Canvas, patches: int):
        self.cfg, self.canvas, self.patches = cfg, canvas, patches
        self._cache: dict[tuple[int, int], tuple] = {}

    def __call__(self, p: Plan):
        key = (p.h0, p.w0)
        if key not in self._cache:
            cfg, crop = self.cfg, self.cfg.window
            ins = self.canvas.source or self.canvas.images
            ys, xs = sorted({y for y, _ in p.windows}), sorted({x for _, x in p.windows})
            self._cache[key] = (
                axis_matrices(p.h0, p.h1, ys, crop, self.patches, ins[0], self.canvas.images[0], cfg),
                axis_matrices(p.w0, p.w1, xs, crop, self.patches, ins[1], self.canvas.images[1], cfg))
        return self._cache[key]


def batch_arrays(groups: Sequence[Sequence[tuple[Plan, np.ndarray]]], matrices: WindowMatrices, batch: int,
                 windows: int) -> dict[str, np.ndarray]:
    """The engine's host arrays of one step: `groups` (one per device, at most `batch` images and `windows`
    windows each) of (plan, uint8 image (h0, w0, 3)); each group padded with empty images and windows
    (zero matrices), the groups concatenated along the first axis."""
    cfg, canvas, hp = matrices.cfg, matrices.canvas, matrices.patches
    (hc, wc), k, crop, g = canvas.images, canvas.windows_max, cfg.window, len(groups)
    hs, ws = canvas.source or canvas.images
    out = {
        "valid": np.ones((g, batch, 2), np.int32),
        "win_image": np.zeros((g, windows), np.int32),
        "win_rows": np.zeros((g, windows, crop, hs), np.float32),
        "win_cols": np.zeros((g, windows, crop, ws), np.float32),
        "out_window": np.zeros((g, batch, k), np.int32),
        "out_rows": np.zeros((g, batch, k, hc, hp), np.float32),
        "out_cols": np.zeros((g, batch, k, wc, hp), np.float32),
    }
    if canvas.source is None or cfg.pamr:  # the images are the windows' source or PAMR's guide
        out["images"] = np.zeros((g, batch, hc, wc, 3), np.uint8)
    if canvas.source is not None:
        out["source"] = np.zeros((g, batch, hs, ws, 3), np.uint8)
    for d, group in enumerate(groups):
        w = 0
        for b, (p, image) in enumerate(group):
            if "images" in out:
                out["images"][d, b, : p.h0, : p.w0] = image
            if "source" in out:
                out["source"][d, b, : p.h1, : p.w1] = source_image(image, p, cfg)
            out["valid"][d, b] = (p.h0, p.w0)
            (rin, rout), (cin, cout) = matrices(p)
            for j, (y, x) in enumerate(p.windows):
                out["win_image"][d, w] = b
                out["win_rows"][d, w], out["win_cols"][d, w] = rin[y], cin[x]
                out["out_window"][d, b, j] = w
                out["out_rows"][d, b, j], out["out_cols"][d, b, j] = rout[y], cout[x]
                w += 1
    return {key: v.reshape(g * v.shape[1], *v.shape[2:]) for key, v in out.items()}
