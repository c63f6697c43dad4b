"""The fused Pallas kernels against what XLA makes of the same step, on one GPU, same run.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/pallas_kernels.py      # ViT-B/14 shapes at batch 256
    PYTHONPATH=. python3 bench/pallas_kernels.py --rows 65792 --k 768 --n 3072 --tiles 128x256x64w8s3

dense_gelu: gelu(x @ W + b) for x (rows, K) bf16. XLA: the GEMM (cuBLAS) and a fusion for bias + GELU.
residual_layer_norm: the step DINOv2's blocks run after each matmul (`dinov2_block._add_and_norm`), with the
kernel and with XLA. Figures: median ms per call over chains of async calls, TFLOP/s of the matmul or
TB/s moved, and the max error against a reference on the same inputs, relative to its largest value.
"""

from __future__ import annotations

import argparse
import re

import jax
import jax.numpy as jnp
import numpy as np
from benchutil import median_seconds, rel_err

from sedino_jax.towers import kernels
from sedino_jax.towers.dinov2_block import _add_and_norm, gelu

DEFAULT_TILES = "128x256x64w8s3,128x256x64w8s4,128x128x64w4s4,128x128x64w8s3,256x128x64w8s3,64x256x64w4s4"


def parse_tiles(text: str) -> kernels.GemmTiles:
    match = re.fullmatch(r"(\d+)x(\d+)x(\d+)w(\d+)s(\d+)", text)
    if not match:
        raise SystemExit(f"--tiles entries look like 128x256x64w8s3 (m x n x k, warps, stages); got {text!r}")
    m, n, k, w, s = map(int, match.groups())
    return kernels.GemmTiles(block_m=m, block_n=n, block_k=k, num_warps=w, num_stages=s)


def chain_seconds(fn, args: tuple, repeats: int, chain: int = 20) -> float:
    """Seconds per call of `fn(*args)`, from chains of `chain` calls dispatched back to back and blocked
    on once: a sub-millisecond kernel timed call by call would mostly measure dispatch and sync."""

    def run():
        out = None
        for _ in range(chain):
            out = fn(*args)
        jax.block_until_ready(out)

    return median_seconds(run, repeats, warmup=2) / chain


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rows", type=int, default=256 * 257, help="M: batch x tokens (256 x 257)")
    parser.add_argument("--k", type=int, default=768)
    parser.add_argument("--n", type=int, default=3072)
    parser.add_argument("--tiles", default=DEFAULT_TILES, help="comma list of MxNxKwWARPSsSTAGES")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    print(
        f"jax {jax.__version__} {jax.devices()[0].device_kind}; "
        f"x ({args.rows}, {args.k}) @ ({args.k}, {args.n})"
    )

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(args.rows, args.k)), jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=(args.k, args.n)) / np.sqrt(args.k), jnp.bfloat16)
    b = jnp.asarray(rng.normal(size=(args.n,)) * 0.1, jnp.float32)
    flops = 2 * args.rows * args.k * args.n
    with jax.default_matmul_precision("highest"):
        ref = jax.jit(lambda x, w, b: gelu(x.astype(jnp.float32) @ w.astype(jnp.float32) + b))(x, w, b)
        ref = np.asarray(ref)

    candidates = {
        "XLA dot only (no bias, no GELU)": jax.jit(lambda x, w, b: jnp.dot(x, w)),
        "XLA dot + bias + GELU": jax.jit(lambda x, w, b: gelu(jnp.dot(x, w) + b.astype(jnp.bfloat16))),
    }
    for text in args.tiles.split(","):
        tiles = parse_tiles(text)
        for approximate in (False, True):
            candidates[f"Pallas dense_gelu {'tanh ' if approximate else ''}{text}"] = jax.jit(
                lambda x, w, b, tiles=tiles, a=approximate: kernels.dense_gelu(
                    x, w, b, tiles=tiles, approximate=a
                )
            )
    for name, fn in candidates.items():
        timed = time_candidate(name, fn, (x, w, b), args.repeats)
        if timed:
            out, t = timed
            err = "" if "only" in name else f"  err vs fp32 {rel_err(out, ref):.1e}"
            print(f"{name:44s} {t * 1e3:7.3f} ms {flops / t / 1e12:6.0f} TFLOP/s{err}")

    # the matmul's bias + residual add + LayerScale + LayerNorm over (rows, D), XLA vs the Pallas kernel
    d = args.k
    branch = jnp.asarray(rng.normal(size=(args.rows, d)), jnp.bfloat16)
    vectors = {  # the branch's bias, LayerScale's gamma, the LayerNorm's scale and bias, (D,) each
        "bias": 0.1 * rng.normal(size=d),
        "gamma": 1 + 0.3 * rng.normal(size=d),
        "scale": 1 + 0.2 * rng.normal(size=d),
        "norm_bias": 0.1 * rng.normal(size=d),
    }
    vectors = {k: jnp.asarray(v, jnp.float32) for k, v in vectors.items()}

    def add_norm(x, br, v, **kernel_kwargs):  # the Pallas kernel with kernel_kwargs, else XLA's fusion
        norm = {"scale": v["scale"], "bias": v["norm_bias"]}
        if kernel_kwargs:
            return kernels.residual_layer_norm(
                x, br, v["gamma"], norm, bias=v["bias"], eps=1e-6, out_dtype=jnp.bfloat16, **kernel_kwargs
            )
        return _add_and_norm(x, br, v["bias"], v["gamma"], norm, eps=1e-6, dtype=jnp.bfloat16, fused=False)

    for residual in (jnp.float32, jnp.bfloat16):
        x_res = jnp.asarray(rng.normal(size=(args.rows, d)), residual)
        moved = (2 * x_res.dtype.itemsize + 2 * 2) * args.rows * d  # x, branch in; x, h out
        runs = {
            f"XLA bias + residual + LayerNorm ({jnp.dtype(residual).name} x)": jax.jit(
                lambda x, br, v: add_norm(x, br, v)
            )
        }
        for rows_per, warps in ((4, 4), (8, 4), (16, 8)):
            runs[f"Pallas residual_layer_norm, {rows_per} rows, {warps} warps"] = jax.jit(
                lambda x, br, v, r=rows_per, w=warps: add_norm(x, br, v, block_rows=r, num_warps=w)
            )
        ref_x, ref_h = next(iter(runs.values()))(x_res, branch, vectors)
        for name, fn in runs.items():
            timed = time_candidate(name, fn, (x_res, branch, vectors), args.repeats)
            if timed:
                (got_x, got_h), t = timed
                print(
                    f"{name:44s} {t * 1e3:7.3f} ms {moved / t / 1e12:5.2f} TB/s  "
                    f"x err {rel_err(got_x, ref_x):.1e}, LN err {rel_err(got_h, ref_h):.1e}"
                )


def time_candidate(name: str, fn, args: tuple, repeats: int):
    """(first output, seconds per call), or None after printing why `fn` failed to compile or run: a tile
    config that does not fit shared memory is a result, not a crash."""
    try:
        out = jax.block_until_ready(fn(*args))
    except Exception as e:
        print(f"{name:44s} failed: {type(e).__name__}: {str(e).splitlines()[0][:160]}")
        return None
    return out, chain_seconds(fn, args, repeats)


if __name__ == "__main__":
    main()
