"""Per-head selection against a numpy transcription of the equations, loop = vmap, padding is inert."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.encoder.heads import cls_patch_logits, select_heads, select_heads_one, selected_features

B, T, H, h, w, D = 2, 3, 5, 3, 4, 16
P = h * w


def _inputs(seed=0, tags=T):
    rng = np.random.default_rng(seed)
    patches = rng.standard_normal((B, h, w, D)).astype(np.float32)
    logits = (3 * rng.standard_normal((B, H, P))).astype(np.float32)
    tag_emb = rng.standard_normal((B, tags, D)).astype(np.float32)
    return patches, logits, tag_emb


def _numpy_reference(patches, logits, tag_emb, mask, threshold, mode):
    """Loops over images, tags and heads, written straight from the equations in heads.py's docstring."""
    merged = np.zeros_like(patches, dtype=np.float64)
    heads = np.full(mask.shape, -1)
    sims_all = np.zeros(mask.shape + (H,))
    per_tag = np.zeros(mask.shape + (h, w, D))
    for b in range(patches.shape[0]):
        v = patches[b].reshape(P, D).astype(np.float64)
        for j in range(tag_emb.shape[1]):
            if not mask[b, j]:
                continue
            tau = tag_emb[b, j].astype(np.float64)
            sims = np.zeros(H)
            attn = np.zeros((H, P))
            for i in range(H):
                a = np.exp(logits[b, i] - logits[b, i].max())
                a = a / a.sum()
                attn[i] = a
                if mode == "embedding":
                    e = sum(a[p] * v[p] for p in range(P))
                    sims[i] = e @ tau / (np.linalg.norm(e) * np.linalg.norm(tau))
                else:
                    sims[i] = sum(a[p] * (v[p] @ tau) / (np.linalg.norm(v[p]) * np.linalg.norm(tau))
                                  for p in range(P))
            order = np.argsort(-sims)
            best = order[0]
            margin = sims[order[0]] - sims[order[1]]
            weight = P * attn[best] if margin >= threshold else np.ones(P)
            v_j = weight[:, None] * v
            heads[b, j] = best
            sims_all[b, j] = sims
            per_tag[b, j] = v_j.reshape(h, w, D)
            merged[b] += v_j.reshape(h, w, D)
    return merged, heads, sims_all, per_tag


@pytest.mark.parametrize("mode", ["embedding", "patch"])
@pytest.mark.parametrize("threshold", [0.0, 0.05])
def test_selection_matches_numpy_equations(mode, threshold):
    patches, logits, tag_emb = _inputs(1)
    mask = np.array([[True, True, True], [True, False, True]])
    merged, sel = select_heads(jnp.asarray(patches), jnp.asarray(logits), jnp.asarray(tag_emb),
                               jnp.asarray(mask), threshold=threshold, mode=mode)
    ref_merged, ref_heads, ref_sims, ref_per_tag = _numpy_reference(patches, logits, tag_emb, mask,
                                                                    threshold, mode)
    np.testing.assert_array_equal(np.asarray(sel.head), ref_heads)
    np.testing.assert_allclose(np.asarray(sel.similarities), ref_sims, atol=1e-5)
    np.testing.assert_allclose(np.asarray(merged), ref_merged, rtol=1e-4, atol=1e-4)
    per_tag = np.asarray(selected_features(jnp.asarray(patches), sel.weights))
    np.testing.assert_allclose(per_tag, ref_per_tag, rtol=1e-4, atol=1e-4)
    # the dense map is the per-patch cosine
    v = patches / np.linalg.norm(patches, axis=-1, keepdims=True)
    t = tag_emb / np.linalg.norm(tag_emb, axis=-1, keepdims=True)
    dense = np.einsum("bhwd,btd->bthw", v, t) * mask[..., None, None]
    np.testing.assert_allclose(np.asarray(sel.dense_similarity), dense, atol=1e-5)


def test_threshold_controls_fallback():
    patches, logits, tag_emb = _inputs(2)
    mask = np.ones((B, T), bool)
    _, sel0 = select_heads(patches, logits, tag_emb, mask, threshold=0.0)
    assert bool(np.all(sel0.confident))
    merged, sel = select_heads(patches, logits, tag_emb, mask, threshold=10.0)  # margins are ≤ 2
    assert not bool(np.any(sel.confident))
    np.testing.assert_allclose(np.asarray(merged), T * patches, rtol=1e-6)  # Σ_j v = T·v
    # an intermediate threshold splits the tags by their margin
    margins = np.asarray(sel0.margin)
    cut = float(np.median(margins))
    _, sel_mid = select_heads(patches, logits, tag_emb, mask, threshold=cut)
    np.testing.assert_array_equal(np.asarray(sel_mid.confident), margins >= cut)


def test_vmap_equals_python_loop():
    patches, logits, tag_emb = _inputs(3)
    mask = np.ones((B, T), bool)
    merged, sel = jax.jit(lambda *a: select_heads(*a, threshold=0.01))(patches, logits, tag_emb, mask)
    loop_merged = np.zeros_like(patches)
    for b in range(B):
        for j in range(T):
            one = select_heads_one(patches[b].reshape(P, D), logits[b], tag_emb[b, j], True, threshold=0.01)
            assert int(one.head) == int(sel.head[b, j])
            np.testing.assert_allclose(np.asarray(one.similarities), np.asarray(sel.similarities[b, j]),
                                       atol=1e-6)
            loop_merged[b] += np.asarray(one.weights).reshape(h, w, 1) * patches[b]
    np.testing.assert_allclose(np.asarray(merged), loop_merged, rtol=1e-5, atol=1e-5)


def test_tag_padding_changes_nothing():
    patches, logits, tag_emb = _inputs(4, tags=2)
    rng = np.random.default_rng(9)
    padded = np.concatenate([tag_emb, rng.standard_normal((B, 4, D)).astype(np.float32)], axis=1)
    mask_padded = np.zeros((B, 6), bool)
    mask_padded[:, :2] = True
    merged, sel = select_heads(patches, logits, tag_emb, np.ones((B, 2), bool))
    merged_p, sel_p = select_heads(patches, logits, padded, mask_padded)
    np.testing.assert_array_equal(np.asarray(merged_p), np.asarray(merged))
    np.testing.assert_array_equal(np.asarray(sel_p.head[:, :2]), np.asarray(sel.head))
    assert np.all(np.asarray(sel_p.head[:, 2:]) == -1)
    assert np.all(np.asarray(sel_p.weights[:, 2:]) == 0)


def test_cls_patch_logits_drops_cls_and_registers():
    rng = np.random.default_rng(5)
    registers = 4
    logits = rng.standard_normal((2, 3, 1 + registers + P, 1 + registers + P)).astype(np.float32)
    out = np.asarray(cls_patch_logits(jnp.asarray(logits), registers))
    np.testing.assert_array_equal(out, logits[:, :, 0, 5:])
    assert out.shape == (2, 3, P)


def test_shared_tags_broadcast_over_batch():
    patches, logits, tag_emb = _inputs(6)
    shared = tag_emb[0]
    merged, _ = select_heads(patches, logits, shared, np.ones((B, T), bool))
    merged_b, _ = select_heads(patches, logits, np.broadcast_to(shared, (B, T, D)), np.ones((B, T), bool))
    np.testing.assert_array_equal(np.asarray(merged), np.asarray(merged_b))
