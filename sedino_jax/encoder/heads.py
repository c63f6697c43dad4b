"""Per-head semantic selection: which last-layer attention head of DINOv2 looks at what a tag names.

For one image with patch features v_p (P = h·w patches, D channels), last-layer CLS→patch attention logits
A_i,p of head i (CLS and register columns removed), and one aligned tag embedding τ = φ(t):

    a_i      = softmax_p(A_i)                          attention of head i over patches      (H, P)
    e_i      = Σ_p a_i,p v_p                           head embedding                        (H, D)
    s_i      = cos(e_i, τ)                             mode "embedding" (Talk2DINO)           (H,)
    s_i      = Σ_p a_i,p cos(v_p, τ)                   mode "patch" (the paper's per-patch variant)
    i*       = argmax_i s_i,  margin = s_i* − max_{i≠i*} s_i
    w_p      = P · a_i*,p   if margin ≥ threshold else 1     (mean-one weights: the fallback is v itself)
    ṽ_p      = w_p v_p                                 the tag's selected feature map         (P, D)
    ṽ        = Σ_j ṽ_j over the (unpadded) tags        the encoder output

Notes. e_i uses the sum; Talk2DINO takes the mean over patches (e_i / P), which leaves every cosine
unchanged. The paper's variant written literally, mean_p cos(a_i,p v_p, τ), does not depend on the head at
all (a cosine ignores the positive factor a_i,p), so mode "patch" weights the per-patch cosines by a_i
instead. The P factor in w makes a uniform head (a = 1/P) give exactly v, so confident and fallback maps
share one scale.

Everything is pure and vmapped: heads inside `select_heads_one`, then tags, then batch. Tags are padded to
a fixed count with a mask; padded tags get head −1 and contribute nothing.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

MODES = ("embedding", "patch")
_EPS = 1e-8


def cls_patch_logits(attn_logits: jax.Array, num_register_tokens: int) -> jax.Array:
    """(B, heads, T, T) logits, tokens [CLS, registers, patches] -> CLS row over patches (B, H, P)."""
    return attn_logits[:, :, 0, 1 + num_register_tokens :]


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """x / ‖x‖ along `axis`, safe at zero (eps 1e-8)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), _EPS)


@flax.struct.dataclass
class TagSelection:
    """Per-tag results; leading axes (B, T) from `select_heads`, none from `select_heads_one`."""

    head: jax.Array  # () int32, −1 for a padded tag
    similarities: jax.Array  # (H,) s_i for every head
    margin: jax.Array  # () best minus runner-up
    confident: jax.Array  # () bool: margin ≥ threshold (the head's map was used)
    weights: jax.Array  # (P,) w_p; ṽ_j = w[:, None] * v
    dense_similarity: jax.Array  # (P,) cos(v_p, τ)


def head_cosines(embeddings: jax.Array, tags: jax.Array) -> jax.Array:
    """s_i = cos(e_i, τ), the "embedding" similarity: embeddings (..., H, D), tags (..., D) -> (..., H).
    The aligner's trainer picks its max-score head by the argmax of the same cosines."""
    return jnp.einsum("...hd,...d->...h", l2_normalize(embeddings), l2_normalize(tags))


def head_similarities(
    patches: jax.Array, logits: jax.Array, tag: jax.Array, mode: str = "embedding"
) -> jax.Array:
    """s_i for every head. patches (P, D), logits (H, P), tag (D,) -> (H,), all in float32."""
    patches = patches.astype(jnp.float32)
    attention = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)  # (H, P)
    tag = tag.astype(jnp.float32)
    if mode == "embedding":
        return head_cosines(attention @ patches, tag)  # e_i: (H, D)
    if mode == "patch":
        patch_cosines = l2_normalize(patches) @ l2_normalize(tag)  # (P,)
        return attention @ patch_cosines
    raise ValueError(f"unknown head-similarity mode {mode!r}; expected one of {MODES}")


def select_heads_one(
    patches: jax.Array, logits: jax.Array, tag: jax.Array, valid: jax.Array | bool = True, *,
    threshold: float = 0.0, mode: str = "embedding",
) -> TagSelection:
    """Selection for one image and one tag. patches (P, D), logits (H, P), tag (D,)."""
    num_patches = patches.shape[0]
    sims = head_similarities(patches, logits, tag, mode)  # (H,)
    best = jnp.argmax(sims).astype(jnp.int32)
    top2 = jax.lax.top_k(sims, 2)[0] if sims.shape[0] > 1 else jnp.stack([sims[0], -jnp.inf])
    margin = top2[0] - top2[1]
    confident = margin >= threshold
    attention = jax.nn.softmax(logits[best].astype(jnp.float32))  # (P,)
    weights = jnp.where(confident, num_patches * attention, jnp.ones_like(attention))
    valid = jnp.asarray(valid, bool)
    dense = l2_normalize(patches.astype(jnp.float32)) @ l2_normalize(tag.astype(jnp.float32))  # (P,)
    return TagSelection(
        head=jnp.where(valid, best, -1),
        similarities=jnp.where(valid, sims, 0.0),
        margin=jnp.where(valid, margin, 0.0),
        confident=confident & valid,
        weights=jnp.where(valid, weights, 0.0),
        dense_similarity=jnp.where(valid, dense, 0.0),
    )


def select_heads(
    patch_tokens: jax.Array, cls_logits: jax.Array, tags: jax.Array, tag_mask: jax.Array, *,
    threshold: float = 0.0, mode: str = "embedding",
) -> tuple[jax.Array, TagSelection]:
    """Batched selection and merge.

    patch_tokens (B, h, w, D); cls_logits (B, H, P=h·w); tags (B, T, D) aligned tag embeddings φ(t)
    (or (T, D), shared by the batch); tag_mask (B, T) bool, False for padding.
    Returns ṽ (B, h, w, D) in the dtype of patch_tokens, and a TagSelection with leading axes (B, T)
    (weights and dense_similarity reshaped to (B, T, h, w)).
    """
    batch, h, w, dim = patch_tokens.shape
    patches = patch_tokens.reshape(batch, h * w, dim)
    if tags.ndim == 2:
        tags = jnp.broadcast_to(tags, (batch, *tags.shape))
    one = lambda p, l, t, m: select_heads_one(p, l, t, m, threshold=threshold, mode=mode)  # noqa: E731
    over_tags = jax.vmap(one, in_axes=(None, None, 0, 0))
    selection = jax.vmap(over_tags)(patches, cls_logits, tags, tag_mask)
    # Σ_j w_j,p v_p = (Σ_j w_j,p) v_p: no (B, T, P, D) intermediate
    total_weight = selection.weights.sum(axis=1)  # (B, P)
    merged = (patches.astype(jnp.float32) * total_weight[..., None]).astype(patch_tokens.dtype)
    selection = selection.replace(
        weights=selection.weights.reshape(batch, -1, h, w),
        dense_similarity=selection.dense_similarity.reshape(batch, -1, h, w),
    )
    return merged.reshape(batch, h, w, dim), selection


def selected_features(patch_tokens: jax.Array, weights: jax.Array) -> jax.Array:
    """ṽ_j for every tag: patch_tokens (B, h, w, D), weights (B, T, h, w) -> (B, T, h, w, D)."""
    return patch_tokens[:, None].astype(jnp.float32) * weights[..., None]
