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

import functools
import os
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from sedino_jax.checkpoint import read_model_checkpoint
from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers import layers
from sedino_jax.towers.dinov2_block import block, dense, layer_norm

# what a checkpoint is and how it runs live beside this module; their names are this module's too
from sedino_jax.towers.dinov2_config import (  # noqa: F401
    INTERPOLATION_RULES,
    PRESETS,
    VARIANTS,
    Dinov2Compute,
    Dinov2Config,
    swiglu_hidden_dim,
)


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
        x = dense(patches, {"kernel": kernel, "bias": patch_kernel["bias"]}, compute.dtype)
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
        h = layer_norm(x, _take_layer(blocks["norm1"], 0), c.layer_norm_eps)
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

        x = layer_norm(x, final_norm, c.layer_norm_eps)  # (B, T, D) float32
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
