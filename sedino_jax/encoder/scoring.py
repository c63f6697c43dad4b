"""The segmentation engine's methods: per window, dense per-class masks in activation space.

    dino-aligner (Talk2DINO)  score_c = max_s cos(v_p, φ(τ_c,s))           v: DINOv2 patch features
    sedino                    score_c = max_s w_p · cos(v_p, φ(τ_c,s))     w: the selected head's weights
    maskclip                  score_c = max_s cos(f_p, τ_c,s)               f: MaskCLIP's dense CLIP features
    mask_c = sigmoid(score_c)  or  softmax_c(score_c / temperature)
    optional background cleaning (DINOv2 methods, Talk2DINO): mix in head attention maps weighted by softmax
        over heads of the head–text similarity: mask = (mask + λ·attn_c) / (1 + λ), attn_c min-max scaled
        to mask's range
τ_c,s is the CLIP text embedding of synonym s of class c, averaged over prompt templates.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.encoder.heads import l2_normalize
from sedino_jax.errors import SedinoError

METHODS = ("sedino", "dino-aligner", "maskclip")


def background_clean(mask: jax.Array, patches: jax.Array, logits: jax.Array, text: jax.Array,
                     lambda_bg: float = 0.2) -> jax.Array:
    """Talk2DINO's background cleaning. mask (C, h, w) after the activation; patches (h, w, D); logits
    (H, P) raw CLS->patch attention logits; text (C, D) unit class embeddings."""
    num_classes, h, w = mask.shape
    v = patches.reshape(h * w, -1).astype(jnp.float32)  # (P, D)
    logits = logits.astype(jnp.float32)
    head_embed = logits @ v / v.shape[0]  # (H, D): raw logits as weights, as Talk2DINO does here
    head_embed = l2_normalize(head_embed)
    head_weights = jax.nn.softmax(text @ head_embed.T, axis=-1)  # (C, H), rows sum to 1
    attn = jax.nn.softmax(head_weights @ logits, axis=-1)  # (C, P) class attention over patches
    lo, hi = attn.min(), attn.max()
    attn = (attn - lo) / jnp.maximum(hi, hi - lo)
    attn = attn * (mask.max() - mask.min()) + mask.min()
    return (mask + lambda_bg * attn.reshape(num_classes, h, w)) / (1 + lambda_bg)


def class_cosines(patches: jax.Array, text: jax.Array, synonym_mask: jax.Array) -> jax.Array:
    """max_s cos(v_p, τ_c,s): patches (h, w, D), text (C, S, D) unit, synonym mask (C, S) -> (C, h, w)."""
    cos = jnp.einsum("hwd,csd->cshw", l2_normalize(patches.astype(jnp.float32)), text)
    return jnp.where(synonym_mask[:, :, None, None], cos, -jnp.inf).max(axis=1)


def class_masks(cos: jax.Array, patches: jax.Array, logits: jax.Array, text: jax.Array,
                synonym_mask: jax.Array, *, activation: str = "sigmoid", temperature: float = 0.01,
                bg_clean: bool = False, lambda_bg: float = 0.2) -> jax.Array:
    """One window's per-class scores (C, h, w) -> masks in activation space (sigmoid, or softmax over
    classes of cos / temperature), then optional background cleaning (text (C, S, D) unit, its synonyms
    averaged; logits (H, P) raw CLS->patch attention)."""
    mask = jax.nn.sigmoid(cos) if activation == "sigmoid" else jax.nn.softmax(cos / temperature, axis=0)
    if bg_clean:
        mean_text = l2_normalize((text * synonym_mask[..., None]).sum(1))
        mask = background_clean(mask, patches, logits, mean_text, lambda_bg)
    return mask


@dataclasses.dataclass
class Method:
    """A dense scorer: `fn(params, windows (N, crop, crop, 3) normalised, text) -> (N, C, h, w)` masks in
    activation space, with its normalisation, patch size, params and class text ((C, S, D) unit, (C, S))."""

    name: str
    fn: Callable
    params: Any
    text: Any
    mean: tuple[float, ...]
    std: tuple[float, ...]
    patch_size: int
    bg_clean: bool = False
    text_of: Callable | None = None  # synonyms -> text: the same scorer for other classes

    def with_classes(self, synonyms: Sequence[Sequence[str]]) -> Method:
        return dataclasses.replace(self, text=self.text_of(synonyms))


def class_text(clip: Any, synonyms: Sequence[Sequence[str]], templates: Any) -> tuple[np.ndarray, np.ndarray]:
    """Raw template-mean CLIP embeddings of every synonym (C, S, P) and the synonym mask (C, S)."""
    from sedino_jax.towers.prompts import class_text_embeddings

    emb = class_text_embeddings(clip, [list(s) for s in synonyms], templates)
    return emb.embeddings, emb.mask


def _options(cfg: Any) -> dict:
    return dict(activation=cfg.activation, temperature=cfg.temperature, bg_clean=cfg.bg_clean,
                lambda_bg=cfg.lambda_bg)


def dino_method(name: str, dinov2: Any, clip: Any, aligner: Any, synonyms: Sequence[Sequence[str]] | None,
                cfg: Any) -> Method:
    """`dino-aligner`: max over synonyms of cos(v_p, φ(t)) (Talk2DINO). `sedino`: per class (and synonym)
    the head chosen by `select_heads` against φ(t), its mean-one weights w_p applied, scored as
    ⟨ṽ_p, φ̂(t)⟩ / ‖v_p‖ = w_p · cos(v_p, φ(t)): the plain cosine of ṽ_p = w_p v_p would ignore w, since a
    cosine is blind to positive factors. Below `threshold` margin w = 1, i.e. dino-aligner."""
    from sedino_jax.encoder.aligner import apply_aligner
    from sedino_jax.encoder.heads import cls_patch_logits, select_heads
    from sedino_jax.towers.image import IMAGENET_MEAN, IMAGENET_STD

    def text_of(synonyms):
        raw, mask = class_text(clip, synonyms, cfg.templates)
        return np.asarray(l2_normalize(apply_aligner(aligner.params, jnp.asarray(raw), aligner.config))), mask

    module, registers = dinov2.module, dinov2.config.num_register_tokens
    options = _options(cfg)
    selection = name == "sedino"
    threshold, mode = cfg.threshold, cfg.mode

    def one(patches, logits, text, syn_mask):  # (h, w, D), (H, P), (C, S, D), (C, S)
        if selection:
            c, s, d = text.shape
            _, sel = select_heads(patches[None], logits[None], text.reshape(c * s, d),
                                  syn_mask.reshape(1, c * s), threshold=threshold, mode=mode)
            score = (sel.weights * sel.dense_similarity)[0].reshape(c, s, *patches.shape[:2])
            cos = jnp.where(syn_mask[:, :, None, None], score, -jnp.inf).max(axis=1)  # (C, h, w)
        else:
            cos = class_cosines(patches, text, syn_mask)
        return class_masks(cos, patches, logits, text, syn_mask, **options)

    def fn(params, windows, text):
        out = module.apply({"params": params}, windows)
        patches = out.patch_tokens.astype(jnp.float32)  # (N, h, w, D)
        logits = cls_patch_logits(out.attn_logits, registers).astype(jnp.float32)  # (N, H, P)
        return jax.vmap(one, in_axes=(0, 0, None, None))(patches, logits, *text)

    text = None if synonyms is None else text_of(synonyms)
    return Method(name, fn, dinov2.params, text, IMAGENET_MEAN, IMAGENET_STD, dinov2.config.patch_size,
                  cfg.bg_clean, text_of)


def maskclip_method(clip: Any, synonyms: Sequence[Sequence[str]] | None, cfg: Any) -> Method:
    """MaskCLIP: cos(f_p, t̂) with f_p `towers.maskclip.maskclip_features`, t the template-mean CLIP
    text embedding; the activation and background rule as the other methods (no background cleaning:
    it needs DINOv2's heads)."""
    from sedino_jax.towers.image import CLIP_MEAN, CLIP_STD
    from sedino_jax.towers.maskclip import maskclip_features

    def text_of(synonyms):
        raw, mask = class_text(clip, synonyms, cfg.templates)
        return np.asarray(l2_normalize(jnp.asarray(raw))), mask

    config, dtype = clip.config, clip.dtype
    options = dict(activation=cfg.activation, temperature=cfg.temperature)

    def fn(params, windows, text):
        feats = maskclip_features(params, config, windows, dtype=dtype)  # (N, h, w, P)
        one = lambda f, t, m: class_masks(class_cosines(f, t, m), f, None, t, m, **options)  # noqa: E731
        return jax.vmap(one, in_axes=(0, None, None))(feats, *text)

    text = None if synonyms is None else text_of(synonyms)
    return Method("maskclip", fn, clip.params, text, CLIP_MEAN, CLIP_STD, clip.config.vision.patch_size,
                  text_of=text_of)


def build_method(name: str, synonyms: Sequence[Sequence[str]] | None, cfg: Any, *, dinov2: Any = None,
                 clip: Any = None, aligner: Any = None) -> Method:
    """The method `name` (METHODS) scoring `synonyms` under `cfg` (a SegmentationConfig: activation,
    temperature, background cleaning, templates, sedino's threshold and mode) with the given towers.
    `synonyms` None: no class text yet (`Method.with_classes` adds it)."""
    if name not in METHODS:
        raise SedinoError(f"unknown method {name!r}; expected one of {', '.join(METHODS)} or 'all'")
    if name == "maskclip":
        if cfg.bg_clean:
            warnings.warn("maskclip has no DINOv2 heads: background cleaning is skipped", stacklevel=2)
        return maskclip_method(clip, synonyms, cfg)
    return dino_method(name, dinov2, clip, aligner, synonyms, cfg)
