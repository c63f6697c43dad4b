"""Pieces shared by the towers: attention with a fast path on NVIDIA GPUs and a portable fallback, and
bicubic resampling that matches PyTorch (position-embedding interpolation, via `towers.resampling`)."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.towers import image, resampling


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
# Bicubic resampling that reproduces torch.nn.functional.interpolate(mode="bicubic", align_corners=False), for
# position embeddings: the weight matrices live in `towers.resampling`, their application in `towers.image`.


def bicubic_resize_matrix(
    in_size: int, out_size: int, *, scale_factor: float | None = None, antialias: bool = False
) -> np.ndarray:
    """(out_size, in_size) float32 matrix M with `resized = M @ signal`, as PyTorch's bicubic `interpolate`
    resamples one axis (`resampling.resize_matrix`: a = -0.75 without antialias, PIL's filter with it)."""
    return resampling.resize_matrix(in_size, out_size, method="bicubic", antialias=antialias,
                                    scale_factor=scale_factor)


def resize_bicubic(
    x: jax.Array,
    out_hw: tuple[int, int],
    *,
    scale_factor: tuple[float, float] | None = None,
    antialias: bool = False,
) -> jax.Array:
    """Resize (H, W, C) or (B, H, W, C) to (..., h, w, C) like PyTorch's bicubic `interpolate`
    (align_corners=False; `image.resize`). Runs in float32 at full matmul precision whatever the global
    default, as PyTorch does for the position embeddings."""
    return image.resize(x, out_hw, "bicubic", antialias=antialias, scale_factor=scale_factor)
