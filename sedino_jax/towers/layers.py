"""Pieces shared by the towers: attention with a fast path on NVIDIA GPUs and a portable fallback, and
bicubic resampling that matches PyTorch (position-embedding interpolation)."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def nvidia_gpu_available() -> bool:
    """Whether JAX sees a CUDA GPU (where cuDNN attention and the Pallas Triton kernels run)."""
    return any(d.platform == "gpu" for d in jax.devices())


def attention_implementation(dtype: Any, implementation: str | None = None) -> str:
    """The implementation `dot_product_attention` uses for inputs of `dtype` ("cudnn" or "xla")."""
    if implementation is not None:
        return implementation
    return "cudnn" if (jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16) and nvidia_gpu_available()) else "xla"


def dot_product_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    is_causal: bool = False,
    implementation: str | None = None,
) -> jax.Array:
    """Softmax attention. q, k, v: (B, T, H, Dh) -> (B, T, H, Dh).

    `implementation=None` picks cuDNN's fused kernel on an NVIDIA GPU for 16-bit inputs (the fused path
    is the single largest speed-up on H100/H200) and plain XLA elsewhere (CPU, TPU, float32, where XLA's
    result is the exact reference).
    """
    implementation = attention_implementation(q.dtype, implementation)
    return jax.nn.dot_product_attention(q, k, v, is_causal=is_causal, implementation=implementation)


# ----------------------------------------------------------------------------------------------------------
# Bicubic resampling that reproduces torch.nn.functional.interpolate(mode="bicubic", align_corners=False).
# Resampling is separable and depends only on sizes, so each axis becomes a constant (out, in) matrix built in
# numpy at trace time; applying it is two small matmuls.


def _fma(a, b, c):
    """float32 fused multiply-add: PyTorch's compiled kernels contract `a * b + c` into one rounding."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


def _cubic_near(x, a):  # Keys' kernel on |x| <= 1: ((a + 2) x - (a + 3)) x^2 + 1
    return _fma(_fma(a + 2, x, -(a + 3)) * x, x, np.float32(1.0))


def _cubic_far(x, a):  # on 1 < |x| < 2: ((a x - 5a) x + 8a) x - 4a
    return _fma(_fma(_fma(a, x, -5 * a), x, 8 * a), x, -4 * a)


def bicubic_resize_matrix(
    in_size: int, out_size: int, *, scale_factor: float | None = None, antialias: bool = False
) -> np.ndarray:
    """(out_size, in_size) float32 matrix M with `resized = M @ signal`, as PyTorch resamples one axis.

    `scale_factor`, when given, is what PyTorch uses to map output to input coordinates
    (src = (dst + 0.5) / scale_factor - 0.5) instead of in_size / out_size: passing `scale_factor=` to
    `interpolate` therefore gives different numbers from passing the `size=` it rounds to.

    Without antialias: Keys cubic convolution with a = -0.75, four taps, indices clamped at the border.
    With antialias (PIL-style): Keys a = -0.5, the kernel stretched by the scale when downsampling, taps
    cut at the border and the weights renormalised to sum to one.
    Coordinates and weights are computed in float32 with fused multiply-adds, as PyTorch's compiled kernels
    do for float32 tensors (within one float32 ulp); in float64 the weights differ by ~2e-6.
    """
    f32 = np.float32
    matrix = np.zeros((out_size, in_size), dtype=np.float32)
    # input pixels per output pixel
    scale = f32(1.0 / scale_factor) if scale_factor else f32(in_size) / f32(out_size)
    if not antialias:
        a = f32(-0.75)
        for i in range(out_size):
            real = _fma(scale, f32(i + 0.5), f32(-0.5))
            index = min(int(np.floor(real)), in_size - 1)
            t = min(max(real - f32(index), f32(0.0)), f32(1.0))
            one = f32(1.0)
            taps = [_cubic_far(t + one, a), _cubic_near(t, a), _cubic_near(one - t, a)]
            taps.append(_cubic_far(one - t + one, a))
            for j, weight in enumerate(taps):
                matrix[i, min(max(index - 1 + j, 0), in_size - 1)] += weight
        return matrix

    a = f32(-0.5)
    support = f32(2.0) * scale if scale >= 1.0 else f32(2.0)
    inv_scale = f32(1.0) / scale if scale >= 1.0 else f32(1.0)

    def kernel(x):
        x = abs(x)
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
    return matrix


def resize_bicubic(
    x: jax.Array,
    out_hw: tuple[int, int],
    *,
    scale_factor: tuple[float, float] | None = None,
    antialias: bool = False,
) -> jax.Array:
    """Resize (..., H, W, C) to (..., h, w, C) like PyTorch's bicubic `interpolate` (align_corners=False).

    Runs in float32 at full matmul precision whatever the global default, as PyTorch does for the
    position embeddings.
    """
    in_h, in_w = x.shape[-3], x.shape[-2]
    rows = bicubic_resize_matrix(
        in_h, out_hw[0], scale_factor=None if scale_factor is None else scale_factor[0], antialias=antialias
    )
    cols = bicubic_resize_matrix(
        in_w, out_hw[1], scale_factor=None if scale_factor is None else scale_factor[1], antialias=antialias
    )
    x = x.astype(jnp.float32)
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("hH,...HWc->...hWc", jnp.asarray(rows, jnp.float32), x, precision=hi)
    return jnp.einsum("wW,...hWc->...hwc", jnp.asarray(cols, jnp.float32), x, precision=hi)
