"""The policy head: a small Flax module on pooled tokens that predicts the next H actions.

    head(tokens (B, N, D), proprio (B, 12), text (B, P)) -> actions (B, H, 5)

- the condition c = MLP([text / ‖text‖, proprio]) (B, W) (the caller standardises proprio and text);
- a learned query plus c attends over LayerNorm'd, projected tokens with learned positions (attention
  pooling); with no tokens (`encoder="none"`) c alone goes on; `pool="flatten"` concatenates the tokens;
- an MLP on [pooled, c] gives the H x 5 chunk, standardised (`denormalise` gives actions).

`init_params` gives a fresh policy's params {"head", "encoder"}.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sedino_jax.policies import encoders
from sedino_jax.policies.policy_config import PolicyConfig


def denormalise(chunks: jax.Array, norm: dict) -> jax.Array:
    """Normalised head outputs (..., A) -> actions."""
    return chunks * norm["action_std"] + norm["action_mean"]


class PolicyHead(nn.Module):
    horizon: int
    action_size: int
    width: int = 256
    num_heads: int = 4
    mlp_dim: int = 512
    pool: str = (
        "attention"  # "attention": a query attends over the tokens; "flatten": all tokens, concatenated
    )

    @nn.compact
    def __call__(self, tokens: jax.Array, proprio: jax.Array, text: jax.Array) -> jax.Array:
        text = text / jnp.maximum(jnp.linalg.norm(text, axis=-1, keepdims=True), 1e-6)
        c = nn.gelu(nn.Dense(self.width, name="cond_in")(jnp.concatenate([text, proprio], -1)))
        c = nn.Dense(self.width, name="cond_out")(c)  # (B, W)
        parts = [c]
        if (
            tokens.shape[1] > 0 and self.pool == "flatten"
        ):  # few tokens (object states): the MLP sees them all
            x = nn.LayerNorm(name="token_norm")(tokens)  # (B, N, D)
            parts.append(x.reshape(x.shape[0], -1))
        elif tokens.shape[1] > 0:
            x = nn.Dense(self.width, name="token_proj")(nn.LayerNorm(name="token_norm")(tokens))  # (B, N, W)
            x = x + self.param("positions", nn.initializers.normal(0.02), (tokens.shape[1], self.width))
            query = (
                self.param("query", nn.initializers.normal(0.02), (1, self.width)) + c[:, None]
            )  # (B, 1, W)
            pooled = nn.MultiHeadDotProductAttention(self.num_heads, name="pool")(query, x)[:, 0]  # (B, W)
            parts.append(nn.LayerNorm(name="pool_norm")(pooled))
        h = jnp.concatenate(parts, -1)
        h = nn.gelu(nn.Dense(self.mlp_dim, name="mlp_0")(h))
        h = nn.gelu(nn.Dense(self.mlp_dim, name="mlp_1")(h))
        out = nn.Dense(self.horizon * self.action_size, name="actions")(h)
        return out.reshape(-1, self.horizon, self.action_size)  # (B, H, A)


def make_head(config: PolicyConfig) -> PolicyHead:
    return PolicyHead(
        config.horizon, config.action_size, config.width, config.num_heads, config.mlp_dim, config.pool
    )


def token_shape(config: PolicyConfig) -> tuple[int, int]:
    """(N, D) of the tokens the head reads."""
    enc = encoders.get(config.encoder, config)
    if enc.frozen:
        return config.grid * config.grid, config.dim
    if config.num_tokens:
        return config.num_tokens, config.dim
    return enc.token_shape(config)


def init_head_params(config: PolicyConfig, seed: int = 0) -> Any:
    n, d = token_shape(config)
    tokens = jnp.zeros((1, n, max(d, 1) if n else 0), jnp.float32)
    proprio = jnp.zeros((1, config.proprio_size), jnp.float32)
    text = jnp.zeros((1, config.text_dim), jnp.float32)
    return make_head(config).init(jax.random.PRNGKey(seed), tokens, proprio, text)["params"]


def init_params(config: PolicyConfig, seed: int = 0) -> dict:
    """{"head": ..., "encoder": ...} of a fresh policy (the encoder's are {} for the frozen towers)."""
    enc = encoders.get(config.encoder, config)
    k_head, k_enc = jax.random.split(jax.random.PRNGKey(seed))
    return {
        "head": init_head_params(config, seed),
        "encoder": enc.init(k_enc, config),
    }
