"""One DINOv2 transformer block, as the model runs it: LayerNorm in float32, the FFN (MLP or SwiGLU,
optionally one Pallas kernel), fused or explicit attention (the last block forms its logits, which SeDINO
reads), and bias + residual + LayerNorm fused across blocks. `sedino_jax.towers.dinov2.Dinov2` stacks them."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.towers import kernels, layers
from sedino_jax.towers.dinov2_config import Dinov2Compute, Dinov2Config


def layer_norm(x: jax.Array, p: dict, eps: float) -> jax.Array:
    """LayerNorm over the last axis in float32, whatever the compute dtype."""
    x = x.astype(jnp.float32)
    mean = x.mean(-1, keepdims=True)
    var = jnp.square(x - mean).mean(-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def dense(x: jax.Array, p: dict, dtype: Any) -> jax.Array:
    return jnp.dot(x.astype(dtype), p["kernel"].astype(dtype)) + p["bias"].astype(dtype)


def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU in float32 as PyTorch writes it, x/2 · (1 + erf(x/√2)), returned in x's dtype.

    jax.nn.gelu's exact form goes through erfc, which XLA splits into two passes over the activations on a
    GPU; this form fuses with the bias add into one pass and is as fast as the tanh approximation.
    """
    y = x.astype(jnp.float32)
    return (0.5 * y * (1.0 + jax.lax.erf(y * np.float32(1 / np.sqrt(2))))).astype(x.dtype)


def _ffn(
    x: jax.Array, p: dict, ffn: str, dtype: Any, mlp_impl: str | None = None
) -> tuple[jax.Array, jax.Array]:
    """The FFN's output before its last bias, and that bias (added with the residual, see _add_and_norm)."""
    if ffn == "swiglu":
        gate, up = jnp.split(dense(x, p["w12"], dtype), 2, axis=-1)  # (B, T, F) each; the gate comes first
        last, hidden = p["w3"], jax.nn.silu(gate) * up
    else:
        fc1, last = p["fc1"], p["fc2"]
        if kernels.mlp_implementation(mlp_impl) == "pallas" and kernels.dense_gelu_supported(
            *fc1["kernel"].shape
        ):
            hidden = kernels.dense_gelu(x.astype(dtype), fc1["kernel"], fc1["bias"])  # (B, T, F), one pass
        else:
            hidden = gelu(dense(x, fc1, dtype))  # (B, T, F)
    return jnp.dot(hidden.astype(dtype), last["kernel"].astype(dtype)), last["bias"]  # (B, T, D), (D,)


def _split_attention_params(p: dict, *, keep_k_bias: bool = False) -> tuple[dict, dict, dict, dict]:
    """(q, k, v, output) dense params with the v bias (and, unless `keep_k_bias`, the k bias) folded away.

    softmax(q·(k + b_k)) = softmax(q·k): b_k adds a constant to each query's row of logits. Softmax rows
    sum to one, so b_v passes through the attention unchanged and joins the output projection's bias:
    (a + b_v) W_o + b_o = a W_o + (b_v W_o + b_o). What is left is one bias pass, on q, and three
    matmuls whose outputs are contiguous, instead of a fused qkv matmul and a copy of each strided slice.
    The last block returns its logits, which b_k does shift, so it keeps b_k (`keep_k_bias`).
    """
    kernel, bias, out = p["qkv"]["kernel"], p["qkv"]["bias"], p["out"]
    w_q, w_k, w_v = jnp.split(kernel, 3, axis=1)
    b_q, b_k, b_v = jnp.split(bias, 3)
    hi = jax.lax.Precision.HIGHEST
    out_bias = out["bias"] + jnp.dot(b_v.astype(jnp.float32), out["kernel"].astype(jnp.float32), precision=hi)
    k = {"kernel": w_k, "bias": b_k} if keep_k_bias else {"kernel": w_k}
    return {"kernel": w_q, "bias": b_q}, k, {"kernel": w_v}, {"kernel": out["kernel"], "bias": out_bias}


def _project(x: jax.Array, p: dict, dtype: Any) -> jax.Array:
    """x·W (+ b where `p` has a bias) in `dtype`."""
    return dense(x, p, dtype) if "bias" in p else jnp.dot(x.astype(dtype), p["kernel"].astype(dtype))


def _add_and_norm(
    x: jax.Array,
    branch: jax.Array,
    bias: jax.Array,
    gamma: jax.Array,
    norm: dict | None,
    *,
    eps: float,
    dtype: Any,
    fused: bool,
) -> tuple[jax.Array, jax.Array | None]:
    """x + γ·(branch + bias) in x's dtype, and its LayerNorm under `norm` in `dtype` (the next matmul's
    input; None without `norm`). `branch` is a matmul's output before its bias, so that the bias, the
    residual add and the LayerNorm are one pass (one Pallas kernel when `fused`, one XLA fusion otherwise)."""
    if fused and norm is not None:
        return kernels.residual_layer_norm(x, branch, gamma, norm, bias=bias, eps=eps, out_dtype=dtype)
    branch = branch + bias.astype(branch.dtype)
    x = x + (branch.astype(jnp.float32) * gamma).astype(x.dtype)
    return x, None if norm is None else layer_norm(x, norm, eps).astype(dtype)


def block(
    p: dict,
    x: jax.Array,
    h: jax.Array,
    *,
    config: Dinov2Config,
    compute: Dinov2Compute,
    next_norm: dict | None = None,
    explicit_logits: bool = False,
) -> tuple[jax.Array, jax.Array | None, dict]:
    """One pre-norm ViT block with LayerScale: (x, h = norm1(x)) -> (x, next_norm(x), out), out holding
    {"attn_logits": (B, H, T, T)} when `explicit_logits`. x (B, T, D); h in `dtype`; None without next_norm.

    Each LayerNorm is formed with the residual add before it (one Pallas kernel where
    `kernels.norm_implementation` picks "pallas"), so a block hands the next one its normalised input.
    The matmuls run in `dtype`; the residual stream keeps x's dtype (float32 by default, as under PyTorch
    autocast, where LayerScale's float32 gamma promotes each branch back to float32).
    """
    dtype, attention_impl = compute.dtype, compute.attention_impl
    batch, tokens, width = x.shape
    heads, head_dim = config.num_heads, config.head_dim
    heads_shape = (batch, tokens, heads, head_dim)
    eps = config.layer_norm_eps
    norm_choice = kernels.norm_implementation(compute.norm_impl, dtype=dtype, rows=batch * tokens)
    fused_norm = norm_choice == "pallas" and width % 64 == 0
    out, out_proj = {}, p["attn"]["out"]
    if compute.split_qkv:
        q_proj, k_proj, v_proj, out_proj = _split_attention_params(p["attn"], keep_k_bias=explicit_logits)
        q, k, v = (_project(h, proj, dtype).reshape(heads_shape) for proj in (q_proj, k_proj, v_proj))
    else:
        qkv = dense(h, p["attn"]["qkv"], dtype).reshape(batch, tokens, 3, heads, head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # (B, T, H, Dh) each
    if explicit_logits:
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        logits = logits * head_dim**-0.5  # (B, H, T, T), like PyTorch: (q @ k^T) * scale
        out["attn_logits"] = logits
        if layers.attention_implementation(dtype, attention_impl) == "cudnn":
            # the fused kernel beats a softmax and a second einsum over (B, H, T, T)
            attn = layers.dot_product_attention(q, k, v, implementation="cudnn")
        else:
            probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
            attn = jnp.einsum("bhqk,bkhd->bqhd", probs, v)  # (B, T, H, Dh)
    else:
        attn = layers.dot_product_attention(q, k, v, implementation=attention_impl)
    attn = jnp.dot(attn.reshape(batch, tokens, width).astype(dtype), out_proj["kernel"].astype(dtype))
    add_norm = functools.partial(_add_and_norm, eps=eps, dtype=dtype, fused=fused_norm)
    x, h = add_norm(x, attn, out_proj["bias"], p["ls1"], p["norm2"])  # (B, T, D) each
    mlp, mlp_bias = _ffn(h, p["mlp"], config.ffn, dtype, compute.mlp_impl)  # (B, T, D), (D,)
    x, h = add_norm(x, mlp, mlp_bias, p["ls2"], next_norm)
    return x, h, out
