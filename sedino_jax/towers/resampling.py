"""Resampling one axis at a time: the constant (out, in) weight matrices of a resize, decided in numpy at
trace time from the sizes alone, and their application to images with one einsum per axis
(`towers.image.resize` chains them).

Two conventions, chosen by `antialias`:
- `antialias=True` (the default): PIL's `Image.resize` filter, which is also PyTorch's
  `interpolate(..., antialias=True)`: bicubic is Keys' kernel with a = -0.5, bilinear the triangle; when
  downsampling the kernel is stretched by the scale (so every input pixel contributes); taps outside the
  image are dropped and the rest renormalised to sum to one.
- `antialias=False`: PyTorch's default `interpolate`: bicubic a = -0.75 with four taps and clamped
  indices, bilinear two taps; `align_corners` as in PyTorch.
In float the weights are computed in float32 as PyTorch computes them (within a float32 ulp of
`F.interpolate`: `resize_matrix`). PIL's 8-bit resampling is reproduced exactly by `pil_fixed_point_matrix`
(PIL's weights in float64, quantised to its 22-bit fixed point) applied by `apply_fixed_point` (the integer
sums carried through float32 matmuls split into 8-bit pieces, so every partial sum is an exact integer).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import ImageError

METHODS = ("bilinear", "bicubic")  # the resize methods every function here takes
_HIGHEST = jax.lax.Precision.HIGHEST
PIL_PRECISION_BITS = 22  # PIL's fixed point for 8-bit images: 32 - 8 - 2 bits


def check_method(method: str) -> None:
    """An ImageError unless `method` is one of METHODS."""
    if method not in METHODS:
        raise ImageError(f"unknown resize method {method!r}; expected one of {METHODS}")


# ------------------------------------------------------------------------- PyTorch's weights (float32)
def _fma(a, b, c):
    """float32 fused multiply-add: PyTorch's compiled kernels contract `a * b + c` into one rounding."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


def _cubic_near(x, a):  # Keys' kernel on |x| <= 1: ((a + 2) x - (a + 3)) x^2 + 1
    return _fma(_fma(a + 2, x, -(a + 3)) * x, x, np.float32(1.0))


def _cubic_far(x, a):  # on 1 < |x| < 2: ((a x - 5a) x + 8a) x - 4a
    return _fma(_fma(_fma(a, x, -5 * a), x, 8 * a), x, -4 * a)


@functools.lru_cache(maxsize=256)
def resize_matrix(
    in_size: int,
    out_size: int,
    *,
    method: str = "bicubic",
    antialias: bool = True,
    align_corners: bool = False,
    scale_factor: float | None = None,
) -> np.ndarray:
    """(out_size, in_size) float32 matrix M with `resized = M @ signal`, as PyTorch's `interpolate`
    resamples one axis (`antialias`, `align_corners` as there; see the module docstring).

    `scale_factor`, when given, is what PyTorch uses to map output to input coordinates
    (src = (dst + 0.5) / scale_factor - 0.5) instead of in_size / out_size: passing `scale_factor=` to
    `interpolate` therefore gives different numbers from passing the `size=` it rounds to.
    Coordinates and weights are computed in float32 with fused multiply-adds, as PyTorch's compiled kernels
    do for float32 tensors (within one float32 ulp); in float64 the weights differ by ~2e-6.
    The result is cached and read-only.
    """
    check_method(method)
    if in_size <= 0 or out_size <= 0:
        raise ImageError(f"resize sizes must be positive, got {in_size} -> {out_size}")
    if align_corners and antialias:
        raise ImageError("align_corners applies to antialias=False only (PIL's filter has no such option)")
    f32 = np.float32
    matrix = np.zeros((out_size, in_size), dtype=np.float32)
    one = f32(1.0)
    if align_corners:  # input pixels per output pixel, corner to corner
        scale = f32(in_size - 1) / f32(out_size - 1) if out_size > 1 else f32(0.0)
    else:
        scale = f32(1.0 / scale_factor) if scale_factor else f32(in_size) / f32(out_size)
    if not antialias:
        for i in range(out_size):
            if align_corners:
                real = scale * f32(i)
            else:
                real = _fma(scale, f32(i + 0.5), f32(-0.5))
            if method == "bilinear":
                if in_size == out_size and not scale_factor:
                    matrix[i, i] = 1.0  # PyTorch's shortcut: equal sizes copy
                    continue
                real = max(real, f32(0.0))  # linear (not cubic) clamps negative source coordinates
                index = min(int(np.floor(real)), in_size - 1)
                frac = min(max(real - f32(index), f32(0.0)), one)
                matrix[i, index] += one - frac
                matrix[i, min(index + 1, in_size - 1)] += frac
                continue
            a = f32(-0.75)
            index = min(int(np.floor(real)), in_size - 1)
            t = min(max(real - f32(index), f32(0.0)), one)
            taps = [_cubic_far(t + one, a), _cubic_near(t, a), _cubic_near(one - t, a)]
            taps.append(_cubic_far(one - t + one, a))
            for j, weight in enumerate(taps):
                matrix[i, min(max(index - 1 + j, 0), in_size - 1)] += weight
        matrix.flags.writeable = False
        return matrix

    half = f32(2.0) if method == "bicubic" else f32(1.0)  # the kernel's support at scale 1
    support = half * scale if scale >= 1.0 else half
    inv_scale = f32(1.0) / scale if scale >= 1.0 else f32(1.0)
    a = f32(-0.5)

    def kernel(x):
        x = abs(x)
        if method == "bilinear":
            return one - x if x < 1.0 else f32(0.0)
        return _cubic_near(x, a) if x < 1.0 else (_cubic_far(x, a) if x < 2.0 else f32(0.0))

    for i in range(out_size):
        center = scale * f32(i + 0.5)
        lo = max(int(center - support + f32(0.5)), 0)  # C++ truncation toward zero, then clamp, as PyTorch
        hi = min(int(center + support + f32(0.5)), in_size)
        weights = np.array([kernel((f32(j) - center + f32(0.5)) * inv_scale) for j in range(lo, hi)], f32)
        total = f32(0.0)
        for weight in weights:  # sequential float32 sum, as the C++ loop
            total = total + weight
        matrix[i, lo:hi] = weights / total if total != 0.0 else weights
    matrix.flags.writeable = False
    return matrix


# ---------------------------------------------------------------------------- PIL's weights (float64)
def _pil_bicubic(x: float) -> float:  # PIL's bicubic_filter, a = -0.5, in its evaluation order
    a = -0.5
    x = -x if x < 0.0 else x
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    if x < 2.0:
        return (((x - 5) * x + 8) * x - 4) * a
    return 0.0


def _pil_bilinear(x: float) -> float:
    x = -x if x < 0.0 else x
    return 1.0 - x if x < 1.0 else 0.0


@functools.lru_cache(maxsize=256)
def pil_fixed_point_matrix(in_size: int, out_size: int, method: str = "bicubic") -> np.ndarray:
    """(out_size, in_size) int64: PIL's 8-bit resampling coefficients (`precompute_coeffs` in float64,
    then `normalize_coeffs_8bpc`), in units of 2**-22. Cached and read-only."""
    check_method(method)
    if in_size <= 0 or out_size <= 0:
        raise ImageError(f"resize sizes must be positive, got {in_size} -> {out_size}")
    filt, base_support = (_pil_bicubic, 2.0) if method == "bicubic" else (_pil_bilinear, 1.0)
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = base_support * filterscale
    matrix = np.zeros((out_size, in_size), np.int64)
    for i in range(out_size):
        center = (i + 0.5) * scale
        inv = 1.0 / filterscale
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        weights = [filt((j - center + 0.5) * inv) for j in range(lo, hi)]
        total = 0.0
        for w in weights:
            total += w
        if total != 0.0:
            weights = [w / total for w in weights]
        unit = float(1 << PIL_PRECISION_BITS)
        matrix[i, lo:hi] = [int(w * unit - 0.5) if w < 0 else int(w * unit + 0.5) for w in weights]
    matrix.flags.writeable = False
    return matrix


# ------------------------------------------------------------------------------------------ applying
def apply_float(x: jax.Array, matrix: np.ndarray, axis: str) -> jax.Array:
    """x (..., H, W, C) float32; matrix (out, in) along H (`axis="h"`) or W."""
    m = jnp.asarray(matrix, jnp.float32)
    spec = "hH,...HWc->...hWc" if axis == "h" else "wW,...hWc->...hwc"
    return jnp.einsum(spec, m, x, precision=_HIGHEST, preferred_element_type=jnp.float32)


def apply_fixed_point(x: jax.Array, matrix: np.ndarray, axis: str) -> jax.Array:
    """One PIL 8-bit pass: x (..., H, W, C) float32 holding integers 0..255 -> the same, rounded as PIL.

    PIL sums pixel * coefficient in int32 (coefficients in units of 2**-22), adds 2**21 and shifts: the
    coefficients are cut into pieces of `bits` bits so that every product and partial sum of the float32
    matmuls is an integer of at most 2**24 (exact), then recombined in int32.
    """
    taps = int((matrix != 0).sum(axis=1).max())
    bits = int(math.floor(math.log2((1 << 24) / (255 * max(taps, 1)))))  # 2 pieces up to 16 taps
    if bits < 1:
        raise ImageError(f"a downscale with {taps} taps per pixel is too large for the exact uint8 path")
    pieces, shift, rest = [], 0, matrix.astype(np.int64)
    while True:
        if (rest >= -(1 << bits)).all() and (rest < (1 << bits)).all():
            pieces.append((shift, rest))  # the top piece, signed
            break
        pieces.append((shift, rest & ((1 << bits) - 1)))
        rest, shift = rest >> bits, shift + bits
    acc = jnp.full(x.shape[:-3] + ((matrix.shape[0], x.shape[-2]) if axis == "h" else
                                   (x.shape[-3], matrix.shape[0])) + x.shape[-1:],
                   1 << (PIL_PRECISION_BITS - 1), jnp.int32)
    for shift, piece in pieces:
        partial = apply_float(x, piece.astype(np.float32), axis)  # exact integers
        acc = acc + jnp.left_shift(jnp.round(partial).astype(jnp.int32), shift)
    return jnp.clip(jnp.right_shift(acc, PIL_PRECISION_BITS), 0, 255).astype(jnp.float32)
