"""DINOv2 ViT (S/B/L/g, with or without register tokens) in Flax, equal to the PyTorch references.

The forward pass is a pure function of (params, images):
`Dinov2(config, compute).apply({"params": p}, images)`.
`Dinov2Config` says what a checkpoint is; `Dinov2Compute` says how to run it (dtypes, kernels), with named
presets (`PRESETS`: "default", "throughput").
Block parameters are stacked over layers (leading axis L), so the blocks can run unrolled or as a scan
without changing the checkpoint. Every block uses fused attention (cuDNN on NVIDIA GPUs for 16-bit compute)
except the last, which forms its q·k/√d logits explicitly because SeDINO reads them.

Numerics follow the checkpoint's origin, kept in the config:
- position-embedding interpolation (bicubic, PyTorch's exact kernels, see `layers.resize_bicubic`):
  Hugging Face `Dinov2Model`: size=(h, w), no antialias; `Dinov2WithRegistersModel`: the same with
  antialias; facebookresearch non-register models: scale_factor=((h + 0.1)/M, (w + 0.1)/M), no antialias;
  facebookresearch register models: antialias, size=(h, w). All skip it when the grid matches a square image.
- token order [CLS, registers, patches]; registers are inserted after the position embedding is added.
- LayerNorm eps 1e-6, exact (erf) GELU, SwiGLU for g/14; LayerNorm and softmax in float32 under bf16.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, ClassVar

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.checkpoint import ModelConfig, read_model_checkpoint
from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers import kernels, layers
from sedino_jax.towers.variants import decode_variant

# width, depth, heads; head_dim is 64 in every released DINOv2
VARIANTS = {"S": (384, 12, 6), "B": (768, 12, 12), "L": (1024, 24, 16), "g": (1536, 40, 24)}

# origin -> (antialias, offset) of the position-embedding interpolation; offset > 0 means PyTorch gets
# scale_factor=(n + offset) / grid instead of size=n
INTERPOLATION_RULES = {
    "hf": (False, 0.0),
    "hf-registers": (True, 0.0),
    "facebookresearch": (False, 0.1),
    "facebookresearch-registers": (True, 0.0),
}


def swiglu_hidden_dim(hidden_size: int, mlp_ratio: float = 4.0) -> int:
    """DINOv2's SwiGLU width: two thirds of the MLP width, rounded up to a multiple of 8 (4096 for g/14)."""
    return (int(int(hidden_size * mlp_ratio) * 2 / 3) + 7) // 8 * 8


@dataclasses.dataclass(frozen=True)
class Dinov2Config(ModelConfig):
    """What a DINOv2 checkpoint is: sizes, FFN kind, and the numerics rules of where it came from."""

    family: ClassVar[str] = "dinov2"
    title: ClassVar[str] = "DINOv2"

    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    mlp_dim: int = 3072  # hidden width of the FFN (per branch for SwiGLU)
    ffn: str = "mlp"  # "mlp" (Linear-GELU-Linear) or "swiglu" (g/14)
    patch_size: int = 14
    num_channels: int = 3
    num_register_tokens: int = 0
    pos_grid: int = 37  # the learned position embeddings form a pos_grid × pos_grid grid (518 / 14)
    interpolate_antialias: bool = False
    interpolate_offset: float = 0.0
    layer_norm_eps: float = 1e-6
    origin: str = "hf"  # a key of INTERPOLATION_RULES; kept for the record

    def __post_init__(self):
        if self.ffn not in ("mlp", "swiglu"):
            raise SedinoError(f"Dinov2Config.ffn must be 'mlp' or 'swiglu', got {self.ffn!r}")
        if self.num_heads <= 0 or self.hidden_size % self.num_heads:
            raise SedinoError(
                f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}"
            )

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @classmethod
    def from_variant(
        cls, variant: str, *, registers: int = 0, origin: str | None = None, **overrides
    ) -> Dinov2Config:
        """ "S/14", "B/14", "L/14", "g/14" (SwiGLU; "ViT-B/14" too); `registers=4` for the register models;
        overrides win."""
        name = decode_variant(variant, family="DINOv2", sizes=VARIANTS, patches=(14,),
                              examples="S/14, B/14, L/14, g/14").size
        width, depth, heads = VARIANTS[name]
        origin = origin or ("hf-registers" if registers else "hf")
        if origin not in INTERPOLATION_RULES:
            raise SedinoError(f"unknown origin {origin!r}; expected one of {', '.join(INTERPOLATION_RULES)}")
        antialias, offset = INTERPOLATION_RULES[origin]
        fields = dict(
            hidden_size=width,
            num_layers=depth,
            num_heads=heads,
            mlp_dim=swiglu_hidden_dim(width) if name == "g" else 4 * width,
            ffn="swiglu" if name == "g" else "mlp",
            num_register_tokens=registers,
            interpolate_antialias=antialias,
            interpolate_offset=offset,
            origin=origin,
        )
        fields.update(overrides)
        return cls(**fields)


def _dtype(value: Any) -> Any:
    return None if value is None else jnp.dtype(value)


@dataclasses.dataclass(frozen=True)
class Dinov2Compute:
    """How a DINOv2 runs (not what it is): the numbers it computes in and the kernels it uses.

    Named presets are in `PRESETS`; `Dinov2Compute.preset("throughput", norm_impl="xla")` takes one and
    overrides fields. Every option keeps the checkpoint; all but `residual_dtype` keep the float32 numerics
    within rounding (see the README for the measured errors).
    """

    dtype: Any = jnp.float32  # compute dtype of matmuls and attention (LayerNorm/softmax stay float32)
    param_dtype: Any = None  # dtype the matmul kernels are stored in; None: `dtype`
    scan_layers: bool = False  # lax.scan over blocks (faster compile) instead of unrolled
    attention_impl: str | None = None  # None: cuDNN on NVIDIA GPUs for 16-bit compute, XLA otherwise
    residual_dtype: Any = jnp.float32  # bfloat16 halves the residual stream's memory traffic (less exact)
    split_qkv: bool = False  # q, k, v from three matmuls, k/v biases folded (see _split_attention_params)
    mlp_impl: str | None = None  # "pallas": fc1 + bias + GELU in one Pallas kernel; None/"xla": XLA (faster)
    # bias + residual + LayerNorm: "pallas" (one Pallas kernel) or "xla"; None: Pallas for 16-bit compute on
    # NVIDIA GPUs at >= 16,384 rows (batch >= 64 at 224), where it is faster (kernels.norm_implementation)
    norm_impl: str | None = None

    def __post_init__(self):
        for name in ("dtype", "param_dtype", "residual_dtype"):  # hashable, comparable dtypes
            object.__setattr__(self, name, _dtype(getattr(self, name)))
        if self.attention_impl not in (None, "xla", "cudnn"):
            raise SedinoError(f"attention_impl must be 'cudnn', 'xla' or None, got {self.attention_impl!r}")
        kernels.mlp_implementation(self.mlp_impl)  # raises on an unknown name
        kernels.norm_implementation(self.norm_impl)

    @property
    def kernel_dtype(self) -> Any:
        return self.dtype if self.param_dtype is None else self.param_dtype

    @classmethod
    def preset(cls, name: str | Dinov2Compute = "default", **overrides) -> Dinov2Compute:
        """A preset by name (or a Dinov2Compute), with `overrides` replacing its fields; None values are
        skipped, so callers can pass optional arguments straight through."""
        if isinstance(name, Dinov2Compute):
            base = name
        elif name in PRESETS:
            base = PRESETS[name]
        else:
            raise SedinoError(f"unknown DINOv2 compute preset {name!r}; expected one of {', '.join(PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise SedinoError(f"unknown DINOv2 compute options {unknown}; known: {sorted(fields)}")
        return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


PRESETS = {
    # float32 everywhere: the reference numerics
    "default": Dinov2Compute(),
    # large batches on a GPU: bf16 matmuls and residual stream, split q/k/v (README: Throughput settings)
    "throughput": Dinov2Compute(dtype=jnp.bfloat16, residual_dtype=jnp.bfloat16, split_qkv=True),
}


@flax.struct.dataclass
class Dinov2Output:
    cls_token: jax.Array  # (B, D), after the final norm
    patch_tokens: jax.Array  # (B, h, w, D), after the final norm
    register_tokens: jax.Array  # (B, R, D), after the final norm; R may be 0
    attn_logits: jax.Array  # (B, heads, T, T) last block, pre-softmax q·k/√d; tokens [CLS, R.., patches]
    hidden_states: dict  # {i: (B, T, D)}: tokens after i blocks (0 = embeddings), before the final norm


def check_images(images: Any, config: Dinov2Config) -> None:
    """Raise ImageError unless `images` is (B, H, W, C) with H, W multiples of the patch and C channels."""
    shape = tuple(getattr(images, "shape", ()))
    p, c = config.patch_size, config.num_channels
    if len(shape) != 4:
        hint = " (add a batch axis: images[None])" if len(shape) == 3 else ""
        raise ImageError(f"DINOv2 takes NHWC images (B, H, W, {c}); got an array of shape {shape}{hint}")
    _, height, width, channels = shape
    if channels != c:
        hint = " (this looks like NCHW: transpose to NHWC)" if shape[1] == c else ""
        raise ImageError(f"DINOv2 takes images with {c} channels (B, H, W, {c}); got shape {shape}{hint}")
    bad = [(name, n) for name, n in (("height", height), ("width", width)) if n % p or n == 0]
    if bad:
        what = ", ".join(f"{name} {n} (nearest: {max(p, n // p * p)} or {n // p * p + p})" for name, n in bad)
        raise ImageError(f"image height and width must be multiples of the patch size {p}; got {what}")


def _layer_norm(x: jax.Array, p: dict, eps: float) -> jax.Array:
    """LayerNorm over the last axis in float32, whatever the compute dtype."""
    x = x.astype(jnp.float32)
    mean = x.mean(-1, keepdims=True)
    var = jnp.square(x - mean).mean(-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def _dense(x: jax.Array, p: dict, dtype: Any) -> jax.Array:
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
        gate, up = jnp.split(_dense(x, p["w12"], dtype), 2, axis=-1)  # (B, T, F) each; the gate comes first
        last, hidden = p["w3"], jax.nn.silu(gate) * up
    else:
        fc1, last = p["fc1"], p["fc2"]
        if kernels.mlp_implementation(mlp_impl) == "pallas" and kernels.dense_gelu_supported(
            *fc1["kernel"].shape
        ):
            hidden = kernels.dense_gelu(x.astype(dtype), fc1["kernel"], fc1["bias"])  # (B, T, F), one pass
        else:
            hidden = gelu(_dense(x, fc1, dtype))  # (B, T, F)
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
    return _dense(x, p, dtype) if "bias" in p else jnp.dot(x.astype(dtype), p["kernel"].astype(dtype))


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
    return x, None if norm is None else _layer_norm(x, norm, eps).astype(dtype)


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
        qkv = _dense(h, p["attn"]["qkv"], dtype).reshape(batch, tokens, 3, heads, head_dim)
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


def interpolated_pos_embed(pos_embed: jax.Array, config: Dinov2Config, grid_hw: tuple[int, int]) -> jax.Array:
    """(1, 1 + M*M, D) learned embeddings -> (1, 1 + h*w, D) for an h × w patch grid, by the origin's rule."""
    h, w = grid_hw
    m = config.pos_grid
    if (h, w) == (m, m):  # both references skip when the grid matches and the image is square
        return pos_embed.astype(jnp.float32)
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:].reshape(m, m, -1)  # (M, M, D)
    offset = config.interpolate_offset
    scale_factor = ((h + offset) / m, (w + offset) / m) if offset else None
    patch_pos = layers.resize_bicubic(
        patch_pos, (h, w), scale_factor=scale_factor, antialias=config.interpolate_antialias
    )  # (h, w, D)
    return jnp.concatenate([cls_pos.astype(jnp.float32), patch_pos.reshape(1, h * w, -1)], axis=1)


def _take_layer(blocks: dict, i: Any) -> dict:
    return jax.tree.map(lambda a: a[i], blocks)


class Dinov2(nn.Module):
    """DINOv2 forward pass. images (B, H, W, C) float32, normalised; H, W multiples of the patch size."""

    config: Dinov2Config
    compute: Dinov2Compute = Dinov2Compute()  # dtypes and kernels; param_dtype is the caller's business

    def _init_blocks(self, rng: jax.Array) -> dict:
        c = self.config
        n, d, f = c.num_layers, c.hidden_size, c.mlp_dim
        keys = iter(jax.random.split(rng, 8))

        def dense(fan_in: int, fan_out: int) -> dict:
            kernel = 0.02 * jax.random.truncated_normal(next(keys), -2.0, 2.0, (n, fan_in, fan_out))
            return {"kernel": kernel, "bias": jnp.zeros((n, fan_out))}

        def norm() -> dict:
            return {"scale": jnp.ones((n, d)), "bias": jnp.zeros((n, d))}

        mlp = (
            {"w12": dense(d, 2 * f), "w3": dense(f, d)}
            if c.ffn == "swiglu"
            else {"fc1": dense(d, f), "fc2": dense(f, d)}
        )
        return {
            "norm1": norm(),
            "attn": {"qkv": dense(d, 3 * d), "out": dense(d, d)},
            "ls1": jnp.ones((n, d)),
            "norm2": norm(),
            "mlp": mlp,
            "ls2": jnp.ones((n, d)),
        }

    @nn.compact
    def __call__(self, images: jax.Array, *, hidden_layers: tuple[int, ...] = ()) -> Dinov2Output:
        c, compute = self.config, self.compute
        check_images(images, c)
        batch, height, width, _ = images.shape
        p, d, r = c.patch_size, c.hidden_size, c.num_register_tokens
        gh, gw = height // p, width // p
        normal = nn.initializers.truncated_normal(0.02)

        patch_kernel = self.param(
            "patch_embed",
            lambda k: {
                "kernel": normal(k, (p, p, c.num_channels, d)),  # HWIO
                "bias": jnp.zeros((d,)),
            },
        )
        cls_token = self.param("cls_token", normal, (1, 1, d))
        pos_embed = self.param("pos_embed", normal, (1, 1 + c.pos_grid**2, d))
        register_tokens = self.param("register_tokens", nn.initializers.zeros, (1, r, d)) if r else None
        blocks = self.param("blocks", self._init_blocks)
        final_norm = self.param("norm", lambda k: {"scale": jnp.ones((d,)), "bias": jnp.zeros((d,))})

        # A stride-p, p×p convolution is a matmul over non-overlapping patches.
        patches = images.reshape(batch, gh, p, gw, p, c.num_channels).transpose(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(batch, gh * gw, p * p * c.num_channels)  # (B, N, p*p*C), (y, x, c) order
        kernel = patch_kernel["kernel"].reshape(p * p * c.num_channels, d)
        x = _dense(patches, {"kernel": kernel, "bias": patch_kernel["bias"]}, compute.dtype)
        x = x.astype(jnp.float32)
        x = jnp.concatenate([jnp.broadcast_to(cls_token.astype(jnp.float32), (batch, 1, d)), x], axis=1)
        x = x + interpolated_pos_embed(pos_embed, c, (gh, gw))  # (B, 1 + N, D)
        if r:
            regs = jnp.broadcast_to(register_tokens.astype(jnp.float32), (batch, r, d))
            x = jnp.concatenate([x[:, :1], regs, x[:, 1:]], axis=1)  # (B, T = 1 + R + N, D)
        x = x.astype(compute.residual_dtype)

        wanted = sorted({i % (c.num_layers + 1) for i in hidden_layers})
        hidden = {0: x} if 0 in wanted else {}
        run_block = functools.partial(block, config=c, compute=compute)
        h = _layer_norm(x, _take_layer(blocks["norm1"], 0), c.layer_norm_eps)
        h = h.astype(compute.dtype)  # (B, T, D)
        body_layers = c.num_layers - 1  # all but the last, which forms explicit logits
        if compute.scan_layers and body_layers > 0:
            keep = any(0 < i <= body_layers for i in wanted)

            def step(carry, i):
                x, h = run_block(
                    _take_layer(blocks, i), *carry, next_norm=_take_layer(blocks["norm1"], i + 1)
                )[:2]
                return (x, h), (x if keep else None)

            (x, h), per_layer = jax.lax.scan(
                step, (x, h), jnp.arange(body_layers)
            )  # per_layer (L-1, B, T, D)
            hidden.update({i: per_layer[i - 1] for i in wanted if 0 < i <= body_layers})
        else:
            for i in range(body_layers):
                x, h, _ = run_block(
                    _take_layer(blocks, i), x, h, next_norm=_take_layer(blocks["norm1"], i + 1)
                )
                if i + 1 in wanted:
                    hidden[i + 1] = x
        x, _, out = run_block(_take_layer(blocks, c.num_layers - 1), x, h, explicit_logits=True)
        if c.num_layers in wanted:
            hidden[c.num_layers] = x

        x = _layer_norm(x, final_norm, c.layer_norm_eps)  # (B, T, D) float32
        return Dinov2Output(
            cls_token=x[:, 0],
            patch_tokens=x[:, 1 + r :].reshape(batch, gh, gw, d),
            register_tokens=x[:, 1 : 1 + r],
            attn_logits=out["attn_logits"],
            hidden_states=hidden,
        )


_MATMUL_WEIGHTS = ("kernel",)


def cast_matmul_weights(params: Any, dtype: Any) -> Any:
    """Cast only the matmul kernels to `dtype` (LayerNorm, LayerScale, tokens and biases stay float32).

    With bf16 compute the kernels are cast at every use anyway; casting them once saves that traffic and
    gives the same numbers.
    """

    def cast(path, leaf):
        name = getattr(path[-1], "key", None)
        return leaf.astype(dtype) if name in _MATMUL_WEIGHTS else leaf

    return jax.tree_util.tree_map_with_path(cast, params)


def _param_shapes(config: Dinov2Config) -> Any:
    """The params pytree of `config` as shapes only (traced, nothing computed)."""
    size = 2 * config.patch_size
    dummy = jax.ShapeDtypeStruct((1, size, size, config.num_channels), jnp.float32)
    return jax.eval_shape(Dinov2(config).init, jax.random.key(0), dummy)["params"]


class Dinov2Model:
    """A DINOv2 tower with its config and params: `model(images, hidden_layers=())` -> Dinov2Output.

    `Dinov2Model(config, params, preset="throughput", norm_impl="xla")`: how it runs is a `Dinov2Compute`,
    a preset name (or a Dinov2Compute) with fields overridden by keyword. `model.compute` holds it, and
    `model.module.apply({"params": model.params}, images)` is the same pure function, unjitted.
    """

    def __init__(
        self,
        config: Dinov2Config,
        params: Any,
        *,
        preset: str | Dinov2Compute = "default",
        **compute_options: Any,
    ):
        self.config = config
        self.compute = Dinov2Compute.preset(preset, **compute_options)
        self.dtype = self.compute.dtype
        self.module = Dinov2(config, self.compute)
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
        kernel_dtype = self.compute.kernel_dtype
        self.params = cast_matmul_weights(params, kernel_dtype) if kernel_dtype != jnp.float32 else params
        self._forward = jax.jit(self.module.apply, static_argnames=("hidden_layers",))

    def __call__(self, images: Any, *, hidden_layers: tuple[int, ...] = ()) -> Dinov2Output:
        check_images(images, self.config)
        n = self.config.num_layers
        if hidden_layers:
            bad = [i for i in hidden_layers if not -(n + 1) <= int(i) <= n]
            if bad:
                raise SedinoError(
                    f"hidden_layers {bad} out of range: this model has {n} blocks "
                    f"(0 = embeddings, {n} = last block, negatives count back)"
                )
            hidden_layers = tuple(sorted({int(i) % (n + 1) for i in hidden_layers}))
        if not (isinstance(images, jax.Array) and images.dtype == jnp.float32):
            images = jnp.asarray(images, jnp.float32)
        return self._forward(self._variables, images, hidden_layers=tuple(hidden_layers))

    @property
    def params(self) -> Any:
        return self._variables["params"]

    @params.setter
    def params(self, value: Any) -> None:
        self._variables = {"params": value}

    @classmethod
    def random(cls, config: Dinov2Config, *, seed: int = 0, **kwargs: Any) -> Dinov2Model:
        """Random weights (for benchmarks and smoke tests); kwargs as the constructor's."""
        size = 2 * config.patch_size
        dummy = jnp.zeros((1, size, size, config.num_channels))
        params = jax.jit(Dinov2(config).init)(jax.random.key(seed), dummy)
        return cls(config, params["params"], **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, verify: bool = True, strict: bool = False,
                        **kwargs: Any) -> Dinov2Model:
        """From a converted checkpoint directory (`sedino convert dinov2`); kwargs as the constructor's;
        `verify=False` skips the manifest hashes and finiteness check (`checkpoint.load_checkpoint`).
        Raw sources (Hugging Face, facebookresearch, Hub ids) go through `sedino_jax.load_dinov2`."""
        params, config = read_model_checkpoint(path, Dinov2Config, verify=verify, strict=strict,
                                               param_shapes=_param_shapes)
        return cls(config, params, **kwargs)
