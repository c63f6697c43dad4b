"""Pieces shared by the towers: attention with a fast path on NVIDIA GPUs and a portable fallback."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.cache
def _cudnn_available() -> bool:
    return any(d.platform == "gpu" for d in jax.devices())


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
    if implementation is None:
        implementation = "cudnn" if (q.dtype in (jnp.bfloat16, jnp.float16) and _cudnn_available()) else "xla"
    return jax.nn.dot_product_attention(q, k, v, is_causal=is_causal, implementation=implementation)
