"""The aligner's InfoNCE objective, optimiser and jitted train step, on cached features.

For a batch of B pairs (image b, caption b), with per-head image embeddings e_b,i (H, D) and CLIP text
features t_b (P), τ_b = φ(t_b) / ‖φ(t_b)‖ and ê = e / ‖e‖:

    h_b      = argmax_i ê_b,i · τ_b               max-score head: image b's head, chosen by its own caption
    z_bc     = s · ê_b,h_b · τ_c                  the same head is reused when image b is a negative for c
    loss     = ½ [CE(z, diag) + CE(zᵀ, diag)]     symmetric InfoNCE; s = 1 / temperature

s is a constant (1 / 0.07, as Talk2DINO) or, with `learn_temperature`, exp of a learned log-scale. The
selection is an argmax, so gradients reach φ only through τ in z.

`make_train_chunk` compiles K such steps as one `lax.scan` over the batches' indices into device-resident
feature tables, data-parallel over a "data" mesh axis (the batch sharded, params and tables replicated;
XLA inserts the all-gathers the B × B logits need).
"""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sedino_jax.encoder.heads import head_cosines
from sedino_jax.encoder.heads import l2_normalize as _normalize
from train.config import AlignerTrainConfig


def max_score_heads(heads: jax.Array, tau: jax.Array) -> jax.Array:
    """heads (B, H, D) image embeddings, tau (B, D) its own captions' φ(t) -> (B,) int32 max-score head:
    the argmax of the encoder's head cosines (`encoder.heads.head_cosines`)."""
    return jnp.argmax(head_cosines(heads, tau), axis=-1).astype(jnp.int32)  # over (B, H)


def info_nce(heads: jax.Array, tau: jax.Array, scale: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Symmetric InfoNCE of a batch. heads (B, H, D), tau (B, D) = φ(t) -> (loss, selected head (B,))."""
    heads = heads.astype(jnp.float32)
    head = jax.lax.stop_gradient(max_score_heads(heads, tau))
    chosen = _normalize(jnp.take_along_axis(heads, head[:, None, None], axis=1)[:, 0])  # (B, D)
    logits = scale * chosen @ _normalize(tau).T  # (B images, B texts)
    labels = jnp.arange(logits.shape[0])
    image_to_text = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
    text_to_image = optax.softmax_cross_entropy_with_integer_labels(logits.T, labels).mean()
    return 0.5 * (image_to_text + text_to_image), head


def pair_scores(heads: jax.Array, tau: jax.Array) -> jax.Array:
    """Retrieval scores: max over heads of cos(e_n,i, φ(t_m)). heads (N, H, D), tau (M, D) -> (N, M)."""
    sims = jnp.einsum("nhd,md->nhm", _normalize(heads.astype(jnp.float32)), _normalize(tau))
    return sims.max(axis=1)


# ------------------------------------------------------------------------------------------ optimiser
def make_schedule(config: AlignerTrainConfig, total_steps: int) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_steps`, then constant or cosine to lr × final_lr_fraction."""
    warmup = min(config.warmup_steps, max(total_steps - 1, 0))
    if config.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            0.0 if warmup else config.lr, config.lr, warmup, max(total_steps, warmup + 1),
            end_value=config.lr * config.final_lr_fraction)
    if warmup:
        return optax.join_schedules([optax.linear_schedule(0.0, config.lr, warmup),
                                     optax.constant_schedule(config.lr)], [warmup])
    return optax.constant_schedule(config.lr)


def make_optimizer(config: AlignerTrainConfig, total_steps: int) -> tuple[optax.GradientTransformation,
                                                                           optax.Schedule]:
    schedule = make_schedule(config, total_steps)
    if config.optimizer == "adamw":
        opt = optax.adamw(schedule, weight_decay=config.weight_decay)
    else:
        opt = optax.adam(schedule)
    if config.grad_clip > 0:
        opt = optax.chain(optax.clip_by_global_norm(config.grad_clip), opt)
    return opt, schedule


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32, completed updates
    params: Any  # {"phi": aligner params[, "log_scale": ()]}
    opt_state: Any


def init_params(phi_params: Any, config: AlignerTrainConfig) -> dict:
    params = {"phi": phi_params}
    if config.learn_temperature:
        params["log_scale"] = jnp.asarray(math.log(1.0 / config.temperature), jnp.float32)
    return params


def scale_of(params: dict, config: AlignerTrainConfig) -> jax.Array:
    if "log_scale" in params:
        return jnp.exp(params["log_scale"])
    return jnp.asarray(1.0 / config.temperature, jnp.float32)


def batch_loss(params: dict, heads: jax.Array, text: jax.Array, config: AlignerTrainConfig,
               aligner_config: Any) -> tuple[jax.Array, jax.Array]:
    from sedino_jax.encoder.aligner import apply_aligner

    tau = apply_aligner(params["phi"], text.astype(jnp.float32), aligner_config)  # (B, D)
    return info_nce(heads, tau, scale_of(params, config))


def make_train_chunk(config: AlignerTrainConfig, aligner_config: Any, optimizer: optax.GradientTransformation,
                     mesh: jax.sharding.Mesh):
    """jitted (state, heads_table (N, H, D), text_table (U, P), image_idx (K, B), text_idx (K, B))
    -> (state, losses (K,)): K optimiser steps, the batch axis sharded on "data"."""
    replicated = NamedSharding(mesh, P())
    batch_sharding = NamedSharding(mesh, P("data"))

    def one_step(carry, idx):
        state, heads_table, text_table = carry
        image_idx, text_idx = idx
        heads = jax.lax.with_sharding_constraint(heads_table[image_idx], batch_sharding)  # (B, H, D)
        text = jax.lax.with_sharding_constraint(text_table[text_idx], batch_sharding)  # (B, P)
        grad_fn = jax.value_and_grad(batch_loss, has_aux=True)
        (loss, _), grads = grad_fn(state.params, heads, text, config, aligner_config)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return (TrainState(state.step + 1, params, opt_state), heads_table, text_table), loss

    def chunk(state, heads_table, text_table, image_idx, text_idx):
        carry = (state, heads_table, text_table)
        (state, _, _), losses = jax.lax.scan(one_step, carry, (image_idx, text_idx))
        return state, losses

    chunk_sharding = NamedSharding(mesh, P(None, "data"))
    return jax.jit(chunk, in_shardings=(replicated, replicated, replicated, chunk_sharding, chunk_sharding),
                   out_shardings=(replicated, replicated), donate_argnums=(0,))


def make_eval_fns(config: AlignerTrainConfig, aligner_config: Any):
    """(loss_fn(params, heads (B, H, D), text (B, P)) -> loss, scores_fn(params, heads (n, H, D),
    text (M, P)) -> (n, M) max-over-heads cosines), both jitted."""
    from sedino_jax.encoder.aligner import apply_aligner

    def loss_fn(params, heads, text):
        return batch_loss(params, heads, text, config, aligner_config)[0]

    def scores_fn(params, heads, text):
        return pair_scores(heads, apply_aligner(params["phi"], text.astype(jnp.float32), aligner_config))

    return jax.jit(loss_fn), jax.jit(scores_fn)


def recall_at_k(scores: np.ndarray, pair_image: np.ndarray, captions: list[str],
                ks: tuple[int, ...] = (1, 5)) -> dict:
    """Image→text and text→image recall@k from scores (N images, M captions).

    Image n's hits are the captions whose string is one of n's captions; caption m's hits are the images
    that have m's string among their captions (an identical caption string counts as a hit)."""
    num_images, num_captions = scores.shape
    strings = {s: k for k, s in enumerate(dict.fromkeys(captions))}
    string_id = np.asarray([strings[c] for c in captions])  # (M,)
    has = np.zeros((num_images, len(strings)), bool)  # image n has caption string u
    has[pair_image, string_id] = True
    out = {}
    order_i2t = np.argsort(-scores, axis=1, kind="stable")  # (N, M)
    order_t2i = np.argsort(-scores, axis=0, kind="stable")  # (N, M)
    for k in ks:
        top_captions = string_id[order_i2t[:, :k]]  # (N, k)
        i2t = np.take_along_axis(has, top_captions, axis=1).any(axis=1)
        top_images = order_t2i[:k, :]  # (k, M)
        t2i = has[top_images, string_id[None, :]].any(axis=0)
        out[k] = {"image_to_text": float(i2t.mean()), "text_to_image": float(t2i.mean())}
    return out
