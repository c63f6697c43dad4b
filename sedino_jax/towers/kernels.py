"""Pallas (Triton) GPU kernels that fuse a ViT's memory-bound steps into their neighbours.

- `residual_layer_norm(x, branch, γ, norm, bias=b)`: x + γ·(branch + b) and the LayerNorm of the result
  in one pass over the rows. Through XLA the same step is one or two fusions; the kernel is faster at
  large batches (bench/RESULTS.md). DINOv2's default for 16-bit compute on NVIDIA GPUs at large batches
  (`norm_implementation`).
- `dense_gelu(x, kernel, bias)`: gelu(x @ kernel + bias) with the bias and the exact GELU applied to the
  float32 accumulator before the single store, saving XLA's separate GELU pass over the (M, 4·D)
  activations. Its Triton GEMM is slower than cuBLAS, so for ViT-B/14's fc1 it loses more than the fusion
  saves (bench/RESULTS.md): kept opt-in, for other shapes and cards.

Triton has no erf, so the exact GELU is written with erfc from exp and a rational polynomial
(`gelu_erfc`, relative error below 1.2e-7): PyTorch's erf GELU to float32 rounding. Off the GPU the same
programs run through Pallas' interpreter (`interpret=True`, the default there), which the tests use.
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
from sedino_jax.towers import layers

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
    """One program's output tile (block_m × block_n), the K step, and Triton's launch settings. The default
    was the fastest of those `bench/pallas_kernels.py` tries for ViT-B/14's fc1."""

    block_m: int = 128
    block_n: int = 128
    block_k: int = 64
    num_warps: int = 8
    num_stages: int = 3


def gelu_tanh(x: jax.Array) -> jax.Array:
    """GELU's tanh approximation in float32, x/2 · (1 + tanh(√(2/π)(x + 0.044715 x³))): within 5e-4 of the
    exact form, below bfloat16's rounding, and far cheaper than erfc in a matmul's epilogue."""
    x = x.astype(jnp.float32)
    inner = np.float32(np.sqrt(2 / np.pi)) * (x + np.float32(0.044715) * x * x * x)
    return 0.5 * x * (1.0 + jnp.tanh(inner))


def _dense_gelu_kernel(
    x_ref, w_ref, b_ref, o_ref, *, tiles: GemmTiles, rows: int, n_tiles: int, approximate: bool
):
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
        return acc + jnp.dot(x, w, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, x_ref.shape[1] // bk, step, jnp.zeros((bm, bn), jnp.float32))  # (bm, bn)
    acc = acc + plgpu.load(b_ref.at[col_block]).astype(jnp.float32)[None, :]
    activation = gelu_tanh if approximate else gelu_erfc
    plgpu.store(o_ref.at[row_block, col_block], activation(acc).astype(o_ref.dtype), mask=row_ok)


def dense_gelu_supported(k: int, n: int, tiles: GemmTiles = GemmTiles()) -> bool:
    """Whether `dense_gelu` takes a (K, N) kernel with these tiles (K and N whole multiples of them)."""
    return k % tiles.block_k == 0 and n % tiles.block_n == 0


def dense_gelu(
    x: jax.Array,
    kernel: jax.Array,
    bias: jax.Array,
    *,
    tiles: GemmTiles = GemmTiles(),
    approximate: bool = False,
    interpret: bool | None = None,
) -> jax.Array:
    """gelu(x @ kernel + bias), exact GELU, in one GPU pass. x (..., K), kernel (K, N), bias (N,) -> (..., N).

    The matmul runs in x's dtype with a float32 accumulator; bias and GELU are applied in float32 and the
    result is rounded once to x's dtype. `approximate` takes GELU's tanh form (`gelu_tanh`). `interpret`
    (default: when the backend is not a GPU) runs the same program through XLA on any backend (slow; the
    tests use it on the CPU).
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
        functools.partial(
            _dense_gelu_kernel, tiles=tiles, rows=rows, n_tiles=n_tiles, approximate=approximate
        ),
        out_shape=jax.ShapeDtypeStruct((rows, n), x.dtype),
        grid=(m_tiles * n_tiles,),
        compiler_params=compiler_params,
        interpret=interpret,
        name="dense_gelu",
    )(x2, kernel.astype(x.dtype), bias)
    return out.reshape(*lead, n)


def _check_implementation(option: str, implementation: str | None) -> None:
    if implementation not in (None, "pallas", "xla"):
        raise SedinoError(f"{option} must be 'pallas' or 'xla', got {implementation!r}")


def mlp_implementation(implementation: str | None = None) -> str:
    """The MLP's first layer: "xla" unless `implementation` names "pallas" (`dense_gelu`).

    The fused kernel saves the GELU pass, but its Triton GEMM is slower than cuBLAS, so it is slower
    overall for ViT-B/14's fc1; hence opt-in.
    """
    _check_implementation("mlp_impl", implementation)
    return implementation or "xla"


# below this many rows the kernel's grid (rows / 8 programs) is too small to fill the GPU: at batch 1 on
# an H100 it made ViT-B/14 slower (1.27 against 1.09 ms); at batch 256 (65,792 rows) faster (bench/RESULTS.md)
PALLAS_NORM_MIN_ROWS = 16_384


def norm_implementation(implementation: str | None = None, *, dtype: Any = jnp.float32, rows: int = 0) -> str:
    """The bias + residual add + LayerNorm over `rows` rows with matmuls in `dtype`: `implementation` if
    named, else "pallas" (`residual_layer_norm`) for 16-bit compute on an NVIDIA GPU with at least
    `PALLAS_NORM_MIN_ROWS` rows, else "xla". DINOv2 uses the kernel for widths that are multiples of 64.

    The kernel speeds up the whole model at large batches but is slower at batch 1, whose few rows leave
    most of the GPU idle: hence the row threshold (figures in bench/RESULTS.md). Float32 compute stays on
    XLA, where the kernel has not been timed.
    """
    _check_implementation("norm_impl", implementation)
    if implementation:
        return implementation
    sixteen_bit = jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16)
    large = rows >= PALLAS_NORM_MIN_ROWS
    return "pallas" if sixteen_bit and large and layers.nvidia_gpu_available() else "xla"


def _norm_chunk(width: int) -> int:
    """The widest power of two up to 256 that divides `width` (Triton blocks are powers of two)."""
    chunk = 256
    while width % chunk:
        chunk //= 2
    return chunk


def _residual_layer_norm_kernel(
    x_ref,
    branch_ref,
    branch_bias_ref,
    gamma_ref,
    scale_ref,
    bias_ref,
    x_out_ref,
    h_out_ref,
    *,
    rows,
    block_rows,
    eps,
):
    from jax.experimental.pallas import triton as plgpu

    width = x_ref.shape[1]
    chunk = _norm_chunk(width)
    i = pl.program_id(0)
    row_block = pl.ds(i * block_rows, block_rows)
    row_ok = (i * block_rows + jnp.arange(block_rows) < rows)[:, None]  # (R, 1)
    columns = [pl.ds(c * chunk, chunk) for c in range(width // chunk)]
    xs, total = [], jnp.zeros((block_rows,), jnp.float32)
    for cols in columns:  # x + γ·(branch + b), the update rounded to the residual dtype
        branch = plgpu.load(branch_ref.at[row_block, cols], mask=row_ok, other=0).astype(jnp.float32)
        branch = branch + plgpu.load(branch_bias_ref.at[cols])[None, :]
        update = (branch * plgpu.load(gamma_ref.at[cols])[None, :]).astype(x_ref.dtype)
        x = plgpu.load(x_ref.at[row_block, cols], mask=row_ok, other=0) + update  # (R, chunk)
        plgpu.store(x_out_ref.at[row_block, cols], x, mask=row_ok)
        xs.append(x.astype(jnp.float32))
        total += xs[-1].sum(axis=1)
    mean = (total / width)[:, None]  # (R, 1)
    var = sum(jnp.square(x - mean).sum(axis=1) for x in xs) / width
    inv = jax.lax.rsqrt(var + eps)[:, None]
    for cols, x in zip(columns, xs, strict=True):
        scale, bias = plgpu.load(scale_ref.at[cols])[None, :], plgpu.load(bias_ref.at[cols])[None, :]
        h = (x - mean) * inv * scale + bias
        plgpu.store(h_out_ref.at[row_block, cols], h.astype(h_out_ref.dtype), mask=row_ok)


def residual_layer_norm(
    x: jax.Array,
    branch: jax.Array,
    gamma: jax.Array,
    norm: dict,
    *,
    bias: jax.Array | None = None,
    eps: float,
    out_dtype: Any,
    block_rows: int = 8,
    num_warps: int = 4,
    interpret: bool | None = None,
) -> tuple[jax.Array, jax.Array]:
    """(x + γ·(branch + bias), LayerNorm of it) in one pass: x (..., D) residual stream, branch (..., D) a
    matmul's output before its bias, γ and bias (D,), `norm` {"scale", "bias"} (D,).

    The update γ·(branch + bias) is formed in float32 and rounded to x's dtype, the sum stays in x's dtype,
    and the LayerNorm runs in float32 on it and is rounded once to `out_dtype` (the next matmul's input).
    Through XLA the bias add would be a pass of its own. Returns (new x in x's dtype, normalised).
    """
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    width = x.shape[-1]
    if branch.shape != x.shape or gamma.shape != (width,):
        raise SedinoError(
            f"residual_layer_norm takes x (..., D), branch like x, gamma (D,); got x {x.shape}, "
            f"branch {branch.shape}, gamma {gamma.shape}"
        )
    x2, branch2 = x.reshape(-1, width), branch.reshape(-1, width)  # (M, D)
    rows = x2.shape[0]
    compiler_params = None
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        compiler_params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    f32 = jnp.float32
    x_new, h = pl.pallas_call(
        functools.partial(_residual_layer_norm_kernel, rows=rows, block_rows=block_rows, eps=eps),
        out_shape=(jax.ShapeDtypeStruct(x2.shape, x.dtype), jax.ShapeDtypeStruct(x2.shape, out_dtype)),
        grid=(pl.cdiv(rows, block_rows),),
        compiler_params=compiler_params,
        interpret=interpret,
        name="residual_layer_norm",
    )(
        x2,
        branch2,
        jnp.zeros((width,), f32) if bias is None else bias.astype(f32),
        gamma.astype(f32),
        norm["scale"].astype(f32),
        norm["bias"].astype(f32),
    )
    return x_new.reshape(x.shape), h.reshape(x.shape)
