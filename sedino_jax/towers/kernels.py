"""Pallas (Triton) GPU kernels that fuse a ViT's memory-bound steps into the matmul before them.

`dense_gelu(x, kernel, bias)` is gelu(x @ kernel + bias) in one pass: the bias and the exact GELU are applied
to the float32 accumulator before the single store. Through XLA the same step is a cuBLAS GEMM that writes
its (M, 4·D) output and a second kernel that reads it back, adds the bias, applies GELU and writes it again
(3.7 ms of a 31 ms ViT-B/14 batch of 256 on an H200).

Triton has no erf, so GELU is written with erfc from exp and a rational polynomial (`gelu_erfc`), whose
relative error is below 1.2e-7: the same numbers as PyTorch's erf GELU to float32 rounding. Off the GPU,
`interpret=True` runs the kernel's program on any backend (the tests do, on the CPU).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from sedino_jax.errors import SedinoError

# Chebyshev fit of erfc(z) = t·exp(-z² + P(t)), t = 1 / (1 + z/2), z ≥ 0 (fractional error < 1.2e-7),
# Numerical Recipes §6.2; coefficients of P from t⁰ up
_ERFC_POLY = (
    -1.26551223,
    1.00002368,
    0.37409196,
    0.09678418,
    -0.18628806,
    0.27886807,
    -1.13520398,
    1.48851587,
    -0.82215223,
    0.17087277,
)


def gelu_erfc(x: jax.Array) -> jax.Array:
    """Exact GELU x·Φ(x) in float32 from exp only (Triton has no erf); within ~2e-7 relative of erf's.

    Φ(x) = erfc(-x/√2)/2 and erfc(z) = 2 - erfc(-z), so with z = |x|/√2 and e = erfc(z)/2:
    Φ(x) = e for x < 0 and 1 - e for x ≥ 0.
    """
    x = x.astype(jnp.float32)
    z = jnp.abs(x) * np.float32(1 / np.sqrt(2))
    t = 1.0 / (1.0 + 0.5 * z)
    poly = jnp.full_like(t, np.float32(_ERFC_POLY[-1]))
    for c in _ERFC_POLY[-2::-1]:
        poly = poly * t + np.float32(c)
    half_erfc = 0.5 * t * jnp.exp(poly - z * z)
    return x * jnp.where(x >= 0, 1.0 - half_erfc, half_erfc)


@dataclasses.dataclass(frozen=True)
class GemmTiles:
    """One program's output tile (block_m × block_n), the K step, and Triton's launch settings."""

    block_m: int = 128
    block_n: int = 256
    block_k: int = 64
    num_warps: int = 8
    num_stages: int = 3


def _dense_gelu_kernel(x_ref, w_ref, b_ref, o_ref, *, tiles: GemmTiles, rows: int, n_tiles: int):
    from jax.experimental.pallas import triton as plgpu

    bm, bn, bk = tiles.block_m, tiles.block_n, tiles.block_k
    # consecutive programs take the n tiles of one row block: its x rows are read from HBM once
    pid = pl.program_id(0)
    i, j = pid // n_tiles, pid % n_tiles
    row_ok = (i * bm + jnp.arange(bm) < rows)[:, None]  # (bm, 1): the last row block may overhang
    row_block, col_block = pl.ds(i * bm, bm), pl.ds(j * bn, bn)

    def step(s, acc):
        x = plgpu.load(x_ref.at[row_block, pl.ds(s * bk, bk)], mask=row_ok, other=0)  # (bm, bk)
        w = plgpu.load(w_ref.at[pl.ds(s * bk, bk), col_block])  # (bk, bn)
        return acc + pl.dot(x, w)

    acc = jax.lax.fori_loop(0, x_ref.shape[1] // bk, step, jnp.zeros((bm, bn), jnp.float32))  # (bm, bn)
    acc = acc + plgpu.load(b_ref.at[col_block]).astype(jnp.float32)[None, :]
    plgpu.store(o_ref.at[row_block, col_block], gelu_erfc(acc).astype(o_ref.dtype), mask=row_ok)


def dense_gelu_supported(k: int, n: int, tiles: GemmTiles = GemmTiles()) -> bool:
    """Whether `dense_gelu` takes a (K, N) kernel with these tiles (K and N whole multiples of them)."""
    return k % tiles.block_k == 0 and n % tiles.block_n == 0


def dense_gelu(
    x: jax.Array,
    kernel: jax.Array,
    bias: jax.Array,
    *,
    tiles: GemmTiles = GemmTiles(),
    interpret: bool | None = None,
) -> jax.Array:
    """gelu(x @ kernel + bias), exact GELU, in one GPU pass. x (..., K), kernel (K, N), bias (N,) -> (..., N).

    The matmul runs in x's dtype with a float32 accumulator; bias and GELU are applied in float32 and the
    result is rounded once to x's dtype. `interpret` (default: when the backend is not a GPU) runs the
    same program through XLA on any backend (slow; the tests use it on the CPU).
    """
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    *lead, k = x.shape
    if kernel.ndim != 2 or kernel.shape[0] != k or bias.shape != kernel.shape[1:]:
        raise SedinoError(
            f"dense_gelu takes x (..., K), kernel (K, N), bias (N,); got x {x.shape}, kernel "
            f"{kernel.shape}, bias {bias.shape}"
        )
    n = kernel.shape[1]
    if not dense_gelu_supported(k, n, tiles):
        raise SedinoError(
            f"dense_gelu needs K a multiple of {tiles.block_k} and N a multiple of {tiles.block_n}; "
            f"got K={k}, N={n}"
        )
    x2 = x.reshape(-1, k)  # (M, K)
    rows = x2.shape[0]
    n_tiles = n // tiles.block_n
    m_tiles = pl.cdiv(rows, tiles.block_m)
    compiler_params = None
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        compiler_params = plgpu.CompilerParams(num_warps=tiles.num_warps, num_stages=tiles.num_stages)
    out = pl.pallas_call(
        functools.partial(_dense_gelu_kernel, tiles=tiles, rows=rows, n_tiles=n_tiles),
        out_shape=jax.ShapeDtypeStruct((rows, n), x.dtype),
        grid=(m_tiles * n_tiles,),
        compiler_params=compiler_params,
        interpret=interpret,
        name="dense_gelu",
    )(x2, kernel.astype(x.dtype), bias)
    return out.reshape(*lead, n)


def mlp_implementation(dtype: Any, implementation: str | None = None) -> str:
    """The implementation of the MLP's first layer for compute `dtype`: "pallas" (fused) or "xla"."""
    if implementation is not None:
        if implementation not in ("pallas", "xla"):
            raise SedinoError(f"mlp_impl must be 'pallas' or 'xla', got {implementation!r}")
        return implementation
    on_gpu = any(d.platform == "gpu" for d in jax.devices())
    return "pallas" if (jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16) and on_gpu) else "xla"
