"""CLIP text and image towers as Flax modules, and `ClipModel`, a small object with jitted encoders.

Numerics follow Hugging Face `CLIPModel` (itself OpenAI's CLIP): pre-LN transformer blocks with LayerNorm
eps 1e-5, `quick_gelu` MLPs (x·sigmoid(1.702x)) unless the config says `gelu`, a causal mask on text,
text pooled at the end-of-text token after the final LayerNorm, images as a class token plus patch
tokens with learned position embeddings, `pre_layrnorm` before the encoder and `post_layernorm` on the
class token only; both projections are bias-free. Outputs are the projected, un-normalised features of
`get_text_features` / `get_image_features`.

Pooling rule (Hugging Face's): a config whose `eos_token_id` is 2 (every original OpenAI config on the
Hub) pools at `argmax(ids)`, as OpenAI does; any other `eos_token_id` pools at the first position holding
that id. Both give the end-of-text position for ids from `tokenize`.

Pure functions: `ClipModule(config).apply({"params": params}, ids, method="encode_text")` etc.; the
`ClipModel` object wraps them with `jax.jit`, batching, tokenisation and preprocessing.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.checkpoint import read_model_checkpoint
from sedino_jax.errors import ImageError, SedinoError

# what a checkpoint is lives beside this module; its names are this module's too
from sedino_jax.towers.clip_config import ClipConfig, ClipTextConfig, ClipVisionConfig  # noqa: F401
from sedino_jax.towers.image import CLIP_MEAN, CLIP_STD
from sedino_jax.towers.layers import dot_product_attention, resize_bicubic


# ---------------------------------------------------------------------------------------------- modules
def _activation(name: str):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    if name == "gelu":
        return functools.partial(jax.nn.gelu, approximate=False)
    return functools.partial(jax.nn.gelu, approximate=True)  # gelu_new / gelu_pytorch_tanh


def _layer_norm(eps: float, dtype, name: str) -> nn.LayerNorm:
    # Two-pass variance (as PyTorch): the one-pass E[x²]-E[x]² loses digits on CLIP's large activations.
    return nn.LayerNorm(epsilon=eps, dtype=dtype, use_fast_variance=False, name=name)


class MlpBlock(nn.Module):
    mlp_dim: int
    hidden_act: str
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        width = x.shape[-1]
        x = nn.Dense(self.mlp_dim, dtype=self.dtype, name="fc1")(x)
        x = _activation(self.hidden_act)(x)
        return nn.Dense(width, dtype=self.dtype, name="fc2")(x)


class SelfAttention(nn.Module):
    num_heads: int
    causal: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        batch, length, width = x.shape
        head_dim = width // self.num_heads

        def heads(name):  # (B, T, H, Dh)
            y = nn.Dense(width, dtype=self.dtype, name=name)(x)
            return y.reshape(batch, length, self.num_heads, head_dim)

        y = dot_product_attention(heads("query"), heads("key"), heads("value"), is_causal=self.causal)
        return nn.Dense(width, dtype=self.dtype, name="out")(y.reshape(batch, length, width))


class EncoderBlock(nn.Module):
    """Pre-LN residual block. Returns (x, out) with the residual stream after attention and after the MLP."""

    num_heads: int
    mlp_dim: int
    hidden_act: str
    layer_norm_eps: float
    causal: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        out = {}
        y = _layer_norm(self.layer_norm_eps, self.dtype, "ln1")(x)
        x = out["+attn"] = x + SelfAttention(self.num_heads, self.causal, self.dtype, name="attn")(y)
        y = _layer_norm(self.layer_norm_eps, self.dtype, "ln2")(x)
        x = out["+mlp"] = x + MlpBlock(self.mlp_dim, self.hidden_act, self.dtype, name="mlp")(y)
        return x, out


class Encoder(nn.Module):
    depth: int
    num_heads: int
    mlp_dim: int
    hidden_act: str
    layer_norm_eps: float
    causal: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        out = {}
        for i in range(self.depth):
            block = EncoderBlock(
                self.num_heads, self.mlp_dim, self.hidden_act, self.layer_norm_eps, self.causal, self.dtype,
                name=f"block{i}",
            )
            x, out[f"block{i:02d}"] = block(x)
        return x, out


class TextTower(nn.Module):
    """ids int (B, T) -> (pooled (B, D), out) with out["tokens"]: (B, T, D) final-LN hidden states."""

    config: ClipTextConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ids):
        cfg = self.config
        _, length = ids.shape
        embed = nn.Embed(cfg.vocab_size, cfg.width, dtype=self.dtype, name="token_embedding")
        positions = self.param(
            "position_embedding", nn.initializers.normal(0.01), (cfg.context_length, cfg.width)
        )
        x = embed(ids) + positions[:length].astype(self.dtype)  # (B, T, D)
        x, out = Encoder(
            cfg.depth, cfg.num_heads, cfg.mlp_dim, cfg.hidden_act, cfg.layer_norm_eps, causal=True,
            dtype=self.dtype, name="encoder",
        )(x)
        x = out["tokens"] = _layer_norm(cfg.layer_norm_eps, self.dtype, "final_ln")(x)  # (B, T, D)
        if cfg.eos_token_id == 2:
            eos_index = jnp.argmax(ids, axis=-1)  # first maximum, as torch.argmax
        else:
            eos_index = jnp.argmax(ids == cfg.eos_token_id, axis=-1)
        out["eos_index"] = eos_index
        pooled = jnp.take_along_axis(x, eos_index[:, None, None], axis=1)[:, 0]  # (B, D)
        return pooled, out


class VisionTower(nn.Module):
    """images (B, H, W, C) normalised -> (pooled (B, D), out).

    At the config's image size the position embeddings are used as they are; at any other size they are
    resized bicubically to the patch grid exactly as Hugging Face's `interpolate_pos_encoding=True`
    (PyTorch bicubic, align_corners=False, float32).

    out["tokens"]: (B, 1 + N, D) the encoder's last hidden states ([CLS, patches], before `post_layernorm`,
    as Hugging Face's `last_hidden_state`); out["patch_tokens"]: (B, h, w, D) the same without CLS.
    """

    config: ClipVisionConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images):
        cfg = self.config
        p = cfg.patch_size
        x = nn.Conv(cfg.width, (p, p), strides=(p, p), padding="VALID", use_bias=False, dtype=self.dtype,
                    name="patch_embedding")(images.astype(self.dtype))  # (B, h, w, D)
        batch, h, w, width = x.shape
        x = x.reshape(batch, h * w, width)
        cls = self.param("class_embedding", nn.initializers.normal(0.02), (width,))
        positions = self.param("position_embedding", nn.initializers.normal(0.01), (cfg.grid**2 + 1, width))
        if (h, w) != (cfg.grid, cfg.grid):
            grid = positions[1:].reshape(cfg.grid, cfg.grid, width)
            positions = jnp.concatenate([positions[:1], resize_bicubic(grid, (h, w)).reshape(h * w, width)])
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(self.dtype), (batch, 1, width)), x], axis=1)
        x = x + positions.astype(self.dtype)  # (B, 1 + N, D)
        x = _layer_norm(cfg.layer_norm_eps, self.dtype, "pre_ln")(x)
        x, out = Encoder(
            cfg.depth, cfg.num_heads, cfg.mlp_dim, cfg.hidden_act, cfg.layer_norm_eps, causal=False,
            dtype=self.dtype, name="encoder",
        )(x)
        out["tokens"] = x
        out["patch_tokens"] = x[:, 1:].reshape(batch, h, w, width)
        pooled = _layer_norm(cfg.layer_norm_eps, self.dtype, "post_ln")(x[:, 0])  # (B, D)
        return pooled, out


class ClipModule(nn.Module):
    """Both towers and their projections. `__call__` (used by init) runs both."""

    config: ClipConfig
    dtype: Any = jnp.float32

    def setup(self):
        cfg = self.config
        self.text = TextTower(cfg.text, self.dtype)
        self.vision = VisionTower(cfg.vision, self.dtype)
        self.text_projection = nn.Dense(cfg.projection_dim, use_bias=False, dtype=self.dtype)
        self.visual_projection = nn.Dense(cfg.projection_dim, use_bias=False, dtype=self.dtype)
        self.logit_scale = self.param("logit_scale", nn.initializers.constant(np.log(1 / 0.07)), ())

    def encode_text(self, ids):
        """ids (B, T) -> (features (B, P), out with "pooled" (B, Dt), "tokens" (B, T, Dt), ...)."""
        pooled, out = self.text(ids)
        out["pooled"] = pooled
        return self.text_projection(pooled), out

    def encode_image(self, images):
        """images (B, S, S, C) -> (features (B, P), out with "pooled", "tokens", "patch_tokens")."""
        pooled, out = self.vision(images)
        out["pooled"] = pooled
        return self.visual_projection(pooled), out

    def __call__(self, ids, images):
        return self.encode_text(ids)[0], self.encode_image(images)[0], self.logit_scale


def init_params(config: ClipConfig, rng: jax.Array | int = 0) -> dict:
    """Random parameters (float32) for `config`, e.g. for benchmarks."""
    if isinstance(rng, int):
        rng = jax.random.key(rng)
    s = config.vision.image_size
    ids = jnp.zeros((1, config.text.context_length), jnp.int32)
    images = jnp.zeros((1, s, s, config.vision.num_channels), jnp.float32)
    return jax.jit(ClipModule(config).init)(rng, ids, images)["params"]


# ------------------------------------------------------------------------------------------ preprocessing
def preprocess_images(images: Sequence[Any] | np.ndarray, size: int = 224, *, device: bool = False
                      ) -> np.ndarray | jax.Array:
    """Hugging Face `CLIPImageProcessor`: RGB, shortest edge to `size` (PIL bicubic), center crop to
    size×size, /255, CLIP mean/std. images: uint8 arrays (H, W, 3) / (B, H, W, 3) or PIL images -> float32
    (B, S, S, 3). The DINOv2 processor's steps with CLIP's statistics (`preprocessing.preprocess`): on the
    host with PIL (numpy out), or with `device=True` the same pixels computed on the device (jax.Array)."""
    from sedino_jax.towers.preprocessing import preprocess

    return preprocess(images, shortest_edge=size, crop_size=size, mean=CLIP_MEAN, std=CLIP_STD, device=device)


# ------------------------------------------------------------------------------------------ model object
def _bucket(n: int, max_batch: int) -> int:
    """Batch sizes compiled: powers of two up to max_batch, so odd batch sizes reuse a compiled program."""
    return min(max_batch, 1 << max(0, (n - 1).bit_length()))


class ClipModel:
    """CLIP with its config and params on device, and jitted encoders: `ClipModel(config, params)`.
    Features are float32 whatever the compute dtype."""

    def __init__(self, config: ClipConfig, params: Any, *, dtype: Any = jnp.float32, max_batch: int = 256):
        self.config = config
        self.dtype = jnp.dtype(dtype)
        self.max_batch = max_batch
        self.module = ClipModule(config, self.dtype)
        self.params = jax.tree.map(jnp.asarray, params)
        from sedino_jax.towers.tokenizer import get_tokenizer

        self.tokenizer = get_tokenizer(config.text.context_length)

        def text_fn(params, ids):
            features, out = self.module.apply({"params": params}, ids, method=ClipModule.encode_text)
            return features.astype(jnp.float32), out["pooled"].astype(jnp.float32), out["tokens"]

        def image_fn(params, images):
            features, out = self.module.apply(
                {"params": params}, images.astype(self.dtype), method=ClipModule.encode_image
            )
            return features.astype(jnp.float32), out["pooled"].astype(jnp.float32), out["tokens"]

        self._text_fn = jax.jit(text_fn)
        self._image_fn = jax.jit(image_fn)

    @property
    def projection_dim(self) -> int:
        return self.config.projection_dim

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, verify: bool = True, strict: bool = False,
                        **kwargs: Any) -> ClipModel:
        """From a converted checkpoint directory (`sedino convert clip`); kwargs as the constructor's;
        `verify=False` skips the manifest hashes and finiteness check (`checkpoint.load_checkpoint`).
        Raw sources (Hugging Face, OpenAI, open_clip, Hub ids) go through `sedino_jax.load_clip`."""
        params, config = read_model_checkpoint(path, ClipConfig, verify=verify, strict=strict,
                                               param_shapes=lambda c: jax.eval_shape(lambda: init_params(c)))
        return cls(config, params, **kwargs)

    def tokenize(self, texts: Sequence[str]) -> np.ndarray:
        """int32 (B, 77), ids equal to Hugging Face `CLIPTokenizer` (see `sedino_jax.towers.tokenizer`)."""
        return self.tokenizer(texts)

    def _batched(self, fn, inputs: np.ndarray) -> tuple[jax.Array, ...]:
        n = inputs.shape[0]
        if n == 0:
            raise SedinoError("an empty batch: pass at least one text or image")
        chunks = []
        for start in range(0, n, self.max_batch):
            chunk = inputs[start : start + self.max_batch]
            size = _bucket(len(chunk), self.max_batch)
            if size > len(chunk):  # pad to a compiled batch size with copies of the first row
                chunk = np.concatenate([chunk, np.repeat(chunk[:1], size - len(chunk), axis=0)])
            chunks.append(tuple(x[: min(self.max_batch, n - start)] for x in fn(self.params, chunk)))
        columns = zip(*chunks, strict=True)
        return tuple(jnp.concatenate(parts) if len(parts) > 1 else parts[0] for parts in columns)

    def text_tower(self, ids: np.ndarray) -> tuple[jax.Array, jax.Array]:
        """ids (B, T) -> (pooled (B, Dt) before projection, tokens (B, T, Dt) final-LN hidden states)."""
        ids = self._check_ids(ids)
        _, pooled, tokens = self._batched(self._text_fn, ids)
        return pooled, tokens

    def encode_text_ids(self, ids: np.ndarray) -> jax.Array:
        """ids (B, T) -> projected text features (B, P), as `get_text_features`."""
        return self._batched(self._text_fn, self._check_ids(ids))[0]

    def encode_text(self, texts: Sequence[str]) -> jax.Array:
        """texts -> projected, un-normalised text features float32 (B, P)."""
        return self.encode_text_ids(self.tokenize(texts))

    def image_tower(self, images: np.ndarray, *, interpolate_pos_encoding: bool = False):
        """images (B, S, S, 3) -> (pooled (B, Dv) post-LN CLS before projection, tokens (B, 1 + N, Dv))."""
        images = self._check_images(images, interpolate_pos_encoding)
        _, pooled, tokens = self._batched(self._image_fn, images)
        return pooled, tokens

    def encode_image(self, images: np.ndarray, *, interpolate_pos_encoding: bool = False) -> jax.Array:
        """Normalised images NHWC (B, S, S, 3) (see `preprocess`) -> projected image features (B, P).

        Other sizes need `interpolate_pos_encoding=True` (as in Hugging Face): the position embeddings are
        then resized to the (H // patch, W // patch) grid."""
        return self._batched(self._image_fn, self._check_images(images, interpolate_pos_encoding))[0]

    def preprocess(self, images: Sequence[Any] | np.ndarray, *, device: bool = False
                   ) -> np.ndarray | jax.Array:
        """uint8 RGB arrays / PIL images -> (B, S, S, 3) as Hugging Face's `CLIPImageProcessor`; on the
        host (PIL, numpy out) or, with `device=True`, the same pixels on the device (`towers.image`)."""
        return preprocess_images(images, self.config.vision.image_size, device=device)

    def _check_ids(self, ids) -> np.ndarray:
        ids = np.asarray(ids)
        if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
            raise SedinoError(f"token ids must be an integer array (B, T), got {ids.dtype} {ids.shape}")
        if ids.shape[1] > self.config.text.context_length:
            raise SedinoError(
                f"token ids have length {ids.shape[1]} > context {self.config.text.context_length}"
            )
        if ids.size and (ids.min() < 0 or ids.max() >= self.config.text.vocab_size):
            raise SedinoError(
                f"token ids must lie in [0, {self.config.text.vocab_size}), got {ids.min()}..{ids.max()}"
            )
        return ids.astype(np.int32)

    def _check_images(self, images, interpolate_pos_encoding: bool = False) -> np.ndarray:
        images = np.asarray(images) if not isinstance(images, jax.Array) else images
        vision = self.config.vision
        s, c = vision.image_size, vision.num_channels
        if interpolate_pos_encoding and images.ndim == 4 and images.shape[-1] == c:
            if min(images.shape[1:3]) < vision.patch_size:
                raise ImageError(
                    f"images {tuple(images.shape)} are smaller than one patch ({vision.patch_size}px)"
                )
            return np.asarray(images, np.float32)
        if images.ndim != 4 or tuple(images.shape[1:]) != (s, s, c):
            raise ImageError(
                f"CLIP takes normalised images (B, {s}, {s}, {c}) (NHWC; see .preprocess; other sizes "
                f"with interpolate_pos_encoding=True), got {tuple(images.shape)}"
            )
        return np.asarray(images, np.float32)
