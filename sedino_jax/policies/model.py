"""A language-conditioned visuomotor policy: frozen towers -> pooled patch tokens -> a small Flax head that
predicts the next H actions (action chunking).

    head(tokens (B, N, D), proprio (B, 12), text (B, P)) -> actions (B, H, 5)

- the condition c = MLP([text / ‖text‖, (proprio − mean) / std]) (B, W);
- a learned query plus c attends over LayerNorm'd, projected tokens with learned positions (attention
  pooling); `encoder="none"` has no tokens and uses c alone;
- an MLP on [pooled, c] gives the H x 5 chunk (linear output; the env clips to [-1, 1]).

`PolicyModel` holds the module, its params, the config and the frozen towers (Octo style), with a jitted
`sample_actions(obs, instruction_rows)`; `model.policy()` is the `sim.policy.Policy` the rollout vmaps,
executing the chunk's first action (re-planning every step) or a temporal ensemble of the chunks predicted
over the last H steps (ACT: weights exp(−m·i), i = 0 for the oldest prediction).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sedino_jax.errors import SedinoError
from sedino_jax.policies.features import ENCODERS, Towers

EXECUTIONS = ("first", "ensemble")
POLICY_DIR = "policy"  # inside a `sedino train policy` output directory


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """What rebuilds a trained policy: head sizes, normalisation, and where its towers come from."""

    encoder: str = "sedino"
    horizon: int = 8  # H actions per chunk
    action_size: int = 5
    proprio_size: int = 12
    width: int = 256
    num_heads: int = 4
    mlp_dim: int = 512
    execution: str = "first"  # "first" or "ensemble"
    ensemble_decay: float = 0.01  # m in exp(-m i)
    camera: str = "agentview"
    image_size: int = 224  # rendered frame side (the demonstrations' image size)
    tower_size: int = 224
    grid: int = 4
    max_tags: int = 8
    dim: int = 0  # D of the tokens (0 for "none")
    text_dim: int = 512
    proprio_mean: tuple = ()
    proprio_std: tuple = ()
    dinov2: str | None = None  # tower checkpoints (absolute paths) the policy was trained on
    clip: str | None = None
    aligner: str | None = None
    family: str = "policy"

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise SedinoError(f"unknown encoder {self.encoder!r}; expected one of {', '.join(ENCODERS)}")
        if self.execution not in EXECUTIONS:
            raise SedinoError(
                f"unknown execution {self.execution!r}; expected one of {', '.join(EXECUTIONS)}"
            )
        if self.horizon < 1:
            raise SedinoError(f"horizon must be >= 1, got {self.horizon}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["proprio_mean"], d["proprio_std"] = list(self.proprio_mean), list(self.proprio_std)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        d = dict(d)
        if d.get("family", "policy") != "policy":
            raise SedinoError(f"checkpoint holds a {d.get('family')!r} model, expected a 'policy'")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SedinoError(f"unknown policy config fields {unknown}")
        d["proprio_mean"], d["proprio_std"] = (
            tuple(d.get("proprio_mean", ())),
            tuple(d.get("proprio_std", ())),
        )
        return cls(**d)


class PolicyHead(nn.Module):
    horizon: int
    action_size: int
    width: int = 256
    num_heads: int = 4
    mlp_dim: int = 512

    @nn.compact
    def __call__(self, tokens: jax.Array, proprio: jax.Array, text: jax.Array) -> jax.Array:
        text = text / jnp.maximum(jnp.linalg.norm(text, axis=-1, keepdims=True), 1e-6)
        c = nn.gelu(nn.Dense(self.width, name="cond_in")(jnp.concatenate([text, proprio], -1)))
        c = nn.Dense(self.width, name="cond_out")(c)  # (B, W)
        parts = [c]
        if tokens.shape[1] > 0:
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
    return PolicyHead(config.horizon, config.action_size, config.width, config.num_heads, config.mlp_dim)


def init_head_params(config: PolicyConfig, seed: int = 0) -> Any:
    n = 0 if config.encoder == "none" else config.grid * config.grid
    tokens = jnp.zeros((1, n, max(config.dim, 1) if n else 0), jnp.float32)
    proprio = jnp.zeros((1, config.proprio_size), jnp.float32)
    text = jnp.zeros((1, config.text_dim), jnp.float32)
    return make_head(config).init(jax.random.PRNGKey(seed), tokens, proprio, text)["params"]


@struct.dataclass
class EnsembleState:
    """Per world: the chunks predicted over the last H steps (age k = 0 newest) and how many there are."""

    chunks: jax.Array  # (H, H, A)
    count: jax.Array  # () int32


class LearnedPolicy:
    """`sim.policy.Policy` of a PolicyModel: params = `model.rollout_params` (head, normalisation, towers),
    instruction_features = the packed instruction row of the world's task (`model.instruction_table`)."""

    privileged = False

    def __init__(self, model: PolicyModel):
        self.model = model
        self.name = f"policy-{model.config.encoder}"

    def init(self, rng: jax.Array, obs_spec: dict) -> EnsembleState:
        cfg = self.model.config
        if cfg.encoder != "none" and "rgb" not in obs_spec:
            raise SedinoError(
                f"the {cfg.encoder!r} policy needs camera images: make the env with "
                f"EnvConfig(camera={cfg.camera!r}, image_size=({cfg.image_size}, {cfg.image_size}))"
            )
        h, a = cfg.horizon, cfg.action_size
        return EnsembleState(jnp.zeros((h, h, a), jnp.float32), jnp.zeros((), jnp.int32))

    def act(self, params, state: EnsembleState, obs: dict, instruction_features, rng):
        cfg = self.model.config
        frames = obs["rgb"][None] if "rgb" in obs else jnp.zeros((1, 1, 1, 3), jnp.uint8)
        chunk = self.model.apply(params, frames, obs["proprio"][None], instruction_features[None])[
            0
        ]  # (H, A)
        if cfg.execution == "first":
            return chunk[0], state
        h = cfg.horizon
        chunks = jnp.concatenate([chunk[None], state.chunks[:-1]])  # (H, H, A), age k at row k
        count = jnp.minimum(state.count + 1, h)  # chunks held, newest included
        ages = jnp.arange(h)
        valid = ages < count
        order = (count - 1) - ages  # 0 for the oldest held chunk (ACT weights it most)
        w = jnp.where(valid, jnp.exp(-cfg.ensemble_decay * order.astype(jnp.float32)), 0.0)  # (H,)
        now = chunks[ages, ages]  # (H, A): what the chunk of age k predicted for this step
        action = jnp.sum(w[:, None] * now, 0) / jnp.sum(w)
        return action, EnsembleState(chunks, state.count + 1)


class PolicyModel:
    """Module + params + config + frozen towers. `apply` is pure; `sample_actions` is its jitted form."""

    def __init__(self, config: PolicyConfig, params: Any, towers: Towers):
        if towers.encoder != config.encoder:
            raise SedinoError(f"towers for {towers.encoder!r} given to a {config.encoder!r} policy")
        if config.encoder != "none" and towers.dim != config.dim:
            raise SedinoError(
                f"the towers give {towers.dim}-d tokens but the policy was built for {config.dim}"
            )
        self.config, self.params, self.towers = config, params, towers
        self.module = make_head(config)
        self._mean = jnp.asarray(config.proprio_mean or np.zeros(config.proprio_size), jnp.float32)
        self._std = jnp.asarray(config.proprio_std or np.ones(config.proprio_size), jnp.float32)
        self._sample = jax.jit(self.apply)

    # ------------------------------------------------------------------------------------------ pure
    def head(
        self,
        head_params: Any,
        tokens: jax.Array,
        proprio: jax.Array,
        text: jax.Array,
        norm: dict | None = None,
    ) -> jax.Array:
        """tokens (B, N, D), raw proprio (B, 12), text (B, P) -> (B, H, A). `norm` {"mean", "std"} of the
        proprioception (default: this model's)."""
        norm = self.norm if norm is None else norm
        proprio = (proprio - norm["mean"]) / norm["std"]
        return self.module.apply({"params": head_params}, tokens, proprio, text)

    def apply(self, params: dict, frames: jax.Array, proprio: jax.Array, rows: jax.Array) -> jax.Array:
        """params {"head", "norm", "towers"} (`rollout_params`); frames (B, S, S, 3) uint8; proprio (B, 12);
        packed instruction rows (B, F) -> action chunks (B, H, A). Everything a trained policy changes is in
        params, so one compiled rollout serves every checkpoint of the same shapes."""
        tokens = self.towers.features(params["towers"], frames, rows)  # (B, N, D)
        text, _, _ = self.towers.unpack(rows)
        return self.head(params["head"], tokens, proprio, text, params["norm"])

    # ------------------------------------------------------------------------------------------ use
    @property
    def norm(self) -> dict:
        return {"mean": self._mean, "std": self._std}

    @property
    def rollout_params(self) -> dict:
        return {"head": self.params, "norm": self.norm, "towers": self.towers.params}

    def instruction_table(self, instructions: list[str]) -> np.ndarray:
        return self.towers.instruction_table(instructions)

    def sample_actions(self, obs: dict, instructions: list[str] | np.ndarray) -> jax.Array:
        """obs {"rgb" (B, S, S, 3) uint8, "proprio" (B, 12)}; one instruction per row (strings, or packed
        rows (B, F)) -> (B, H, A) action chunks."""
        rows = (
            instructions
            if isinstance(instructions, np.ndarray | jax.Array)
            else self.instruction_table(list(instructions))
        )
        proprio = jnp.asarray(obs["proprio"], jnp.float32)
        frames = obs.get("rgb")
        if frames is None:
            frames = jnp.zeros((proprio.shape[0], 1, 1, 3), jnp.uint8)
        return self._sample(self.rollout_params, jnp.asarray(frames), proprio, jnp.asarray(rows))

    def policy(self) -> LearnedPolicy:
        return LearnedPolicy(self)

    def env_config_kwargs(self) -> dict:
        """EnvConfig fields the policy needs: its camera at the demonstrations' image size."""
        if self.config.encoder == "none":
            return {"camera": None}
        s = self.config.image_size
        return {"camera": self.config.camera, "image_size": (s, s)}

    # ------------------------------------------------------------------------------------------ disk
    def save(self, out: str | os.PathLike, overwrite: bool = False) -> None:
        from sedino_jax.checkpoint import save_checkpoint

        save_checkpoint(out, jax.device_get(self.params), self.config.to_dict(), overwrite=overwrite)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        towers: Towers | None = None,
        *,
        dtype: Any = jnp.float32,
        dinov2: str | None = None,
        clip: str | None = None,
        aligner: str | None = None,
    ) -> PolicyModel:
        """A policy checkpoint (`sedino train policy`'s OUT or OUT/policy). Its towers are loaded from the
        paths recorded at training unless `towers` (or replacement paths) are given."""
        from sedino_jax.checkpoint import CONFIG_FILE, PARAMS_DIR
        from sedino_jax.policies.features import load_towers

        path = Path(path)
        if (path / POLICY_DIR / CONFIG_FILE).is_file():
            path = path / POLICY_DIR
        if not (path / CONFIG_FILE).is_file() or not (path / PARAMS_DIR).is_dir():
            raise SedinoError(f"{path} is not a policy checkpoint (expected {CONFIG_FILE} and {PARAMS_DIR}/)")
        config = PolicyConfig.from_dict(json.loads((path / CONFIG_FILE).read_text()))
        from sedino_jax.checkpoint import load_checkpoint

        params, _ = load_checkpoint(path)
        if towers is None:
            clip = clip or config.clip
            if clip is None:
                raise SedinoError(f"{path} records no CLIP checkpoint; pass clip=")
            towers = load_towers(
                config.encoder,
                clip=clip,
                dinov2=dinov2 or config.dinov2,
                aligner=aligner or config.aligner,
                dtype=dtype,
                tower_size=config.tower_size,
                grid=config.grid,
                max_tags=config.max_tags,
            )
        return cls(config, jax.tree.map(jnp.asarray, params), towers)
