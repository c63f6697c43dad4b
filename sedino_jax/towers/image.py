"""Image resizing, cropping and normalisation in `jnp`: pure, jittable, on the device.

Everything that depends only on sizes is decided in numpy at trace time: resampling is separable, so each
axis becomes a constant (out, in) weight matrix applied with one einsum (`towers.resampling`); crop offsets
are Python integers.
A jitted policy, the encoder and the segmenter can therefore prepare rendered frames or photos inside the
compiled program (no host round trip, no PIL).

Two resampling conventions, chosen by `antialias` (`towers.resampling` describes them): PIL's filter
(`antialias=True`, the default, also PyTorch's `interpolate(..., antialias=True)`) and PyTorch's default
`interpolate` (`antialias=False`). In float the weights are computed in float32 as PyTorch computes them
(within a float32 ulp of `F.interpolate`). `round_uint8=True` instead reproduces PIL's 8-bit resampling
exactly: PIL's weights in float64, quantised to its 22-bit fixed point, the horizontal pass first, each
pass rounded and clipped to 0..255 (the integer sums are carried through float32 matmuls split into 8-bit
pieces, so every partial sum is an exact integer), giving the same uint8 pixels as
`Image.resize(..., BICUBIC | BILINEAR)`.

`preprocess` chains shortest-edge resize, center crop (transformers' integer offsets, zero padding when the
image is smaller than the crop) and normalisation; with `round_uint8=True` it equals the Hugging Face
processors' PIL path (`towers.preprocessing.preprocess`), which stays the host reference.

For batches of images of different sizes (one compiled program for all), `resize_tables` gives per image
and axis PIL's 8-bit coefficients as a band (a start and `taps` coefficients per output pixel, crop
included) and `device_resize_crop` applies them to images padded into a common canvas with PIL's integer
arithmetic: the same uint8 pixels as PIL's bicubic resize followed by a center crop at torchvision's
offsets (`center_crop_offset`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import ImageError
from sedino_jax.towers.resampling import (
    PIL_PRECISION_BITS,
    apply_fixed_point,
    apply_float,
    check_method,
    pil_fixed_point_matrix,
    resize_matrix,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


# ----------------------------------------------------------------------------------------------- sizes
def shortest_edge_size(height: int, width: int, shortest_edge: int) -> tuple[int, int]:
    """(new_height, new_width) with the shorter side equal to `shortest_edge`; the longer one is truncated,
    as transformers' `get_resize_output_image_size(default_to_square=False)` does."""
    if min(height, width, shortest_edge) <= 0:
        raise ImageError(f"sizes must be positive, got image {height}x{width}, shortest edge {shortest_edge}")
    short, long = (width, height) if width <= height else (height, width)
    new_long = int(shortest_edge * long / short)
    return (new_long, shortest_edge) if width <= height else (shortest_edge, new_long)


def _pair(size: int | Sequence[int], what: str) -> tuple[int, int]:
    pair = (size, size) if isinstance(size, int | np.integer) else tuple(size)
    if len(pair) != 2 or not all(isinstance(s, int | np.integer) and s > 0 for s in pair):
        raise ImageError(f"{what} must be a positive int or a (height, width) pair of them, got {size!r}")
    return int(pair[0]), int(pair[1])



def _check_images(images: Any, what: str = "images", channels: int | None = None) -> None:
    shape = getattr(images, "shape", None)
    if shape is None or len(shape) not in (3, 4):
        raise ImageError(f"{what} must be an array (B, H, W, C) or (H, W, C), got shape {shape}")
    if channels is not None and shape[-1] != channels:
        raise ImageError(f"{what} must have {channels} channels (..., H, W, {channels}), got shape {shape}")
    if min(shape[-3:]) <= 0:
        raise ImageError(f"{what} are empty: shape {shape}")


# ------------------------------------------------------------------- PIL's weights as gathered bands
def center_crop_offset(resized: int, size: int) -> int:
    """Where a center crop of `size` starts in `resized`: torchvision's CenterCrop, int(round(margin / 2)),
    which rounds half to even (an odd margin of 223 starts the crop at 112, not 111)."""
    return round((resized - size) / 2)


def band_taps(canvas: int, size: int) -> int:
    """Coefficients per output pixel that cover a bicubic resize of any image fitting a `canvas` square to
    a shortest edge of `size` (4 × the scale + 2)."""
    return int(np.ceil(4 * max(canvas / size, 1.0))) + 2


@functools.lru_cache(maxsize=4096)
def resize_tables(in_size: int, resized: int, size: int, taps: int, canvas: int
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """PIL's 8-bit bicubic resize of one axis, in_size -> resized, then the center `size` of it
    (`center_crop_offset`), as a band: start (size,) int32 and coefficients (size, taps) int32 in units of
    2**-22, such that output[o] = Σ_k coefficients[o, k] · input[start[o] + k] for an input zero-padded to
    `canvas` pixels. An axis that keeps its size is PIL's skipped pass (the identity). None when the band is
    wider than `taps`. Cached and read-only."""
    if in_size == resized:
        matrix = np.eye(in_size, dtype=np.int64) << PIL_PRECISION_BITS
    else:
        matrix = pil_fixed_point_matrix(in_size, resized, "bicubic")
    top = center_crop_offset(resized, size)
    rows = matrix[top : top + size]  # (size, in_size)
    nonzero = rows != 0
    first = nonzero.argmax(axis=1)
    last = in_size - 1 - nonzero[:, ::-1].argmax(axis=1)
    if (last - first + 1).max() > taps:
        return None
    # the band may reach past the image into the canvas's zero padding, never past the canvas
    start = np.minimum(first, max(canvas - taps, 0))
    columns = start[:, None] + np.arange(taps)  # (size, taps)
    inside = columns < in_size
    coefficients = np.where(inside, np.take_along_axis(rows, np.minimum(columns, in_size - 1), axis=1), 0)
    start, coefficients = start.astype(np.int32), coefficients.astype(np.int32)
    start.flags.writeable = coefficients.flags.writeable = False  # cached: shared by every image of the size
    return start, coefficients


def device_resize_crop(canvas: jax.Array, rows_start: jax.Array, rows_coef: jax.Array, cols_start: jax.Array,
                       cols_coef: jax.Array) -> jax.Array:
    """PIL's 8-bit two-pass resample (horizontal first, each pass rounded and clipped to 0..255) of a batch
    of canvases, jittable. canvas (B, C, C, 3) uint8; *_start (B, S) int32; *_coef (B, S, K) int32 from
    `resize_tables` -> (B, S, S, 3) uint8."""
    half = 1 << (PIL_PRECISION_BITS - 1)

    def one_pass(x, start, coef, axis):  # x (B, R, C, 3) uint8; gathers along `axis` (1 rows, 2 columns)
        total = None
        for k in range(coef.shape[-1]):  # PIL's int32 sum over the band
            index = (start + k)[:, :, None, None] if axis == 1 else (start + k)[:, None, :, None]
            weight = coef[:, :, k, None, None] if axis == 1 else coef[:, None, :, k, None]
            term = weight * jnp.take_along_axis(x, index, axis=axis).astype(jnp.int32)
            total = term if total is None else total + term
        return jnp.clip(jnp.right_shift(total + half, PIL_PRECISION_BITS), 0, 255).astype(jnp.uint8)  # clip8

    x = one_pass(canvas, cols_start, cols_coef, axis=2)  # (B, C, S, 3)
    return one_pass(x, rows_start, rows_coef, axis=1)  # (B, S, S, 3)



def resize(
    images: jax.Array,
    size: int | Sequence[int],
    method: str = "bicubic",
    *,
    antialias: bool = True,
    align_corners: bool = False,
    round_uint8: bool = False,
    scale_factor: Sequence[float] | None = None,
) -> jax.Array:
    """Resize images (B, H, W, C) or (H, W, C) to (..., h, w, C); pure and jittable (sizes are static).

    method: "bicubic" or "bilinear". antialias=True: PIL's filter (= PyTorch's antialias=True);
    antialias=False: PyTorch's default `interpolate` (`align_corners` as there; `scale_factor` (sh, sw)
    as PyTorch's `scale_factor=` coordinate mapping). Returns float32 on the input's scale (uint8 input is
    read as 0..255).
    round_uint8=True (uint8 input, antialias=True): PIL's 8-bit resampling exactly, horizontal pass first,
    each pass rounded to 0..255; returns uint8.
    """
    _check_images(images)
    check_method(method)
    out_h, out_w = _pair(size, "resize size")
    in_h, in_w = images.shape[-3], images.shape[-2]
    if round_uint8:
        if jnp.dtype(images.dtype) != jnp.uint8:
            raise ImageError(f"round_uint8=True reproduces PIL on uint8 images, got dtype {images.dtype}")
        if not antialias or align_corners or scale_factor is not None:
            raise ImageError("round_uint8=True reproduces PIL, which always antialiases (antialias=True, "
                             "no align_corners or scale_factor)")
        x = images.astype(jnp.float32)
        if in_w != out_w:  # PIL skips a pass whose size does not change
            x = apply_fixed_point(x, pil_fixed_point_matrix(in_w, out_w, method), "w")
        if in_h != out_h:
            x = apply_fixed_point(x, pil_fixed_point_matrix(in_h, out_h, method), "h")
        return x.astype(jnp.uint8)
    sh, sw = (None, None) if scale_factor is None else tuple(float(s) for s in scale_factor)
    x = images.astype(jnp.float32)
    if in_w != out_w or sw is not None:
        cols = resize_matrix(in_w, out_w, method=method, antialias=antialias, align_corners=align_corners,
                             scale_factor=sw)
        x = apply_float(x, cols, "w")
    if in_h != out_h or sh is not None:
        rows = resize_matrix(in_h, out_h, method=method, antialias=antialias, align_corners=align_corners,
                             scale_factor=sh)
        x = apply_float(x, rows, "h")
    return x


def resize_shortest_edge(
    images: jax.Array,
    size: int,
    method: str = "bicubic",
    *,
    antialias: bool = True,
    round_uint8: bool = False,
) -> jax.Array:
    """Resize so the shorter side is `size`, the longer one scaled and truncated as transformers does
    (`shortest_edge_size`). images (B, H, W, C) or (H, W, C); see `resize` for the options."""
    _check_images(images)
    if not isinstance(size, int | np.integer) or size <= 0:
        raise ImageError(f"shortest edge must be a positive int, got {size!r}")
    new_hw = shortest_edge_size(images.shape[-3], images.shape[-2], int(size))
    return resize(images, new_hw, method, antialias=antialias, round_uint8=round_uint8)


def center_crop(images: jax.Array, size: int | Sequence[int]) -> jax.Array:
    """Center crop (B, H, W, C) or (H, W, C) to (..., h, w, C) with transformers' integer offsets
    (top = (H - h) // 2); a side smaller than the crop is zero-padded first, as transformers does.
    numpy in -> numpy out (the host path), otherwise jnp."""
    _check_images(images)
    xp = np if isinstance(images, np.ndarray) else jnp
    crop_h, crop_w = _pair(size, "crop size")
    height, width = images.shape[-3], images.shape[-2]
    top, left = (height - crop_h) // 2, (width - crop_w) // 2
    if top < 0 or left < 0:
        new_h, new_w = max(crop_h, height), max(crop_w, width)
        pad_top, pad_left = -(-(new_h - height) // 2), -(-(new_w - width) // 2)  # ceil
        widths = [(0, 0)] * (images.ndim - 3)
        widths += [(pad_top, new_h - height - pad_top), (pad_left, new_w - width - pad_left), (0, 0)]
        images = xp.pad(images, widths)
        top, left = max(0, top + pad_top), max(0, left + pad_left)
    return images[..., top : top + crop_h, left : left + crop_w, :]


def normalize(images: Any, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD
              ) -> Any:
    """uint8 images -> /255, or float images in [0, 1] as they are -> (x - mean) / std in float32.

    The one normaliser: numpy in -> numpy out (the host path), jax arrays and tracers -> jnp. Channels last;
    `mean`/`std` have one value per channel (or one for all). uint8 values are looked up in a (256, C)
    table computed in numpy, so host and device give transformers' rescale + normalise bit for bit
    (float32 x / 255 is what its float64 `x * (1/255)` rounds to for every uint8 value; XLA's division
    is not correctly rounded, a gather is exact).
    """
    xp = np if isinstance(images, np.ndarray) else jnp
    shape = getattr(images, "shape", None)
    if shape is None or len(shape) < 1:
        raise ImageError(f"normalize takes an array (..., C), got {type(images).__name__}")
    mean32, std32 = np.asarray(mean, np.float32).reshape(-1), np.asarray(std, np.float32).reshape(-1)
    if mean32.shape != std32.shape or mean32.shape[0] not in (1, shape[-1]):
        raise ImageError(f"mean {tuple(mean)} / std {tuple(std)} must have one value per channel "
                         f"({shape[-1]}) or one in all")
    if not (std32 > 0).all():
        raise ImageError(f"std must be positive, got {tuple(std)}")
    if xp.dtype(images.dtype) == xp.uint8:
        channels = shape[-1]
        levels = np.arange(256, dtype=np.float32)[:, None] / np.float32(255.0)  # (256, 1)
        table = (levels - np.broadcast_to(mean32, (channels,))) / np.broadcast_to(std32, (channels,))
        return xp.asarray(table)[images, xp.arange(channels)]  # (..., C) float32
    if not xp.issubdtype(images.dtype, xp.floating):
        raise ImageError(f"normalize takes uint8 (0..255) or float (0..1) images, got dtype {images.dtype}")
    return (images.astype(xp.float32) - mean32) / std32


def preprocess(
    images: jax.Array,
    *,
    size: int,
    crop: int | Sequence[int],
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
    method: str = "bicubic",
    round_uint8: bool = True,
) -> jax.Array:
    """images (B, H, W, 3) uint8 (or float in [0, 1]) -> (B, crop_h, crop_w, 3) float32, normalised.

    Shortest edge to `size` (PIL's filter), center crop `crop`, /255, (x - mean) / std: the Hugging Face
    DINOv2 / CLIP processors. round_uint8=True (uint8 input only) rounds the resized image to uint8 as PIL
    does, which makes the result equal to the host path `towers.preprocessing.preprocess`; False keeps the
    resized values in float (a mean absolute difference of ~0.2 / 255 from PIL).
    """
    _check_images(images, channels=3)
    if images.ndim != 4:
        raise ImageError(f"preprocess takes a batch (B, H, W, 3), got shape {tuple(images.shape)}")
    is_uint8 = jnp.dtype(images.dtype) == jnp.uint8
    if not is_uint8 and not jnp.issubdtype(images.dtype, jnp.floating):
        raise ImageError(f"preprocess takes uint8 (0..255) or float (0..1) images, got {images.dtype}")
    if round_uint8 and is_uint8:
        resized = resize_shortest_edge(images, size, method, round_uint8=True)  # (B, h, w, 3) uint8
        return normalize(center_crop(resized, crop), mean, std)
    pixels = images.astype(jnp.float32) * (1.0 if is_uint8 else 255.0)  # resample on 0..255 as PIL does
    resized = jnp.clip(resize_shortest_edge(pixels, size, method), 0.0, 255.0)  # (B, h, w, 3), as PIL clips
    return normalize(center_crop(resized, crop) / 255.0, mean, std)
