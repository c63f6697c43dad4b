"""ACT's temporal ensemble: a world's action at step t from the chunks predicted over its last H steps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnsembleState:
    """Per world: the chunks predicted over the last H steps (age k = 0 newest) and how many there are."""

    chunks: jax.Array  # (H, H, A)
    count: jax.Array  # () int32


def ensemble(state: EnsembleState, chunk: jax.Array, decay: float) -> tuple[jax.Array, EnsembleState]:
    """ACT's temporal ensemble: this step's action from the chunks predicted over the last H steps,
    weights exp(-decay i), i = 0 for the oldest held chunk."""
    h = chunk.shape[0]
    chunks = jnp.concatenate([chunk[None], state.chunks[:-1]])  # (H, H, A), age k at row k
    count = jnp.minimum(state.count + 1, h)  # chunks held, newest included
    ages = jnp.arange(h)
    valid = ages < count
    order = (count - 1) - ages  # 0 for the oldest held chunk (ACT weights it most)
    w = jnp.where(valid, jnp.exp(-decay * order.astype(jnp.float32)), 0.0)  # (H,)
    now = chunks[ages, ages]  # (H, A): what the chunk of age k predicted for this step
    action = jnp.sum(w[:, None] * now, 0) / jnp.sum(w)
    return action, EnsembleState(chunks, state.count + 1)
