"""What a policy sees: the encoder seam between observations and the policy head.

Every `--encoder` of `sedino train policy` is an `Encoder` in the registry below. The head reads tokens
(B, N, D) from it, whatever it is:

    encoder.init(rng, config)                 -> params (a pytree; {} when it has none)
    encoder.apply(params, obs, train, rng)    -> tokens (B, N, D) float32
    encoder.token_shape(config)               -> (N, D)

`obs` is a batch dict (the trainer's batches and the rollout's one-world observation with a batch of one):
    "images":  {camera: (B, H, W, 3) uint8}  every camera of `encoder.cameras(config)`
    "proprio": (B, 12) float32 raw (not normalised)
    "state":   (B, n, STATE_FIELDS) float32 privileged object state (`state_tokens`; n = `state_token_count`)
    "rows":    (B, F) packed instruction rows (`features.Towers.instruction_table`)
An encoder only reads the keys it declares (`cameras`, `privileged`); the others may be absent.

Flags of an encoder:
- `trainable`: its params train with the head (a CNN from scratch, fine-tuned tower blocks). False for the
  frozen towers ("clip", "dino", "sedino"): their tokens are extracted once and cached, and `apply` is
  never called during training (the rollout calls `features.Towers.features` instead);
- `privileged`: it reads the simulator's state, which a real robot does not have (reported as such in
  results, tables and plots; the rollout hands such a policy the env State);
- `frozen`: its tokens come from `features.Towers` (cached at training).

A new encoder registers itself with `register(name, factory)` where `factory(config) -> Encoder`;
`get(name, config)` builds one (the cnn encoder's module is imported on first use).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError

# the privileged state is the simulator's (sim/privileged.py), re-exported for the encoder's users
from sedino_jax.sim.privileged import STATE_FIELDS as STATE_FIELDS
from sedino_jax.sim.privileged import STATE_NAMES as STATE_NAMES
from sedino_jax.sim.privileged import STATE_TOKENS as STATE_TOKENS
from sedino_jax.sim.privileged import state_tokens as state_tokens


# ------------------------------------------------------------------------------------------ protocol
class Encoder(Protocol):
    name: str
    trainable: bool
    privileged: bool
    frozen: bool

    def cameras(self, config: Any) -> tuple[str, ...]: ...

    def token_shape(self, config: Any) -> tuple[int, int]: ...

    def init(self, rng: jax.Array, config: Any) -> Any: ...

    def apply(self, params: Any, obs: dict, train: bool, rng: jax.Array | None) -> jax.Array: ...


class FrozenTowers:
    """ "clip", "dino", "sedino": tokens of the frozen towers (`features.Towers`), cached at training."""

    trainable, privileged, frozen = False, False, True

    def __init__(self, name: str, config: Any):
        self.name = name

    def cameras(self, config: Any) -> tuple[str, ...]:
        return (config.camera,)

    def token_shape(self, config: Any) -> tuple[int, int]:
        return config.grid * config.grid, config.dim

    def init(self, rng: jax.Array, config: Any) -> dict:
        return {}

    def apply(self, params, obs, train, rng):
        raise SedinoError(f"the {self.name!r} encoder's tokens come from its frozen towers (Towers.features)")


class NoImage:
    """ "none": no tokens; the head reads proprioception and the instruction only."""

    name, trainable, privileged, frozen = "none", False, False, False

    def __init__(self, config: Any = None):
        pass

    def cameras(self, config: Any) -> tuple[str, ...]:
        return ()

    def token_shape(self, config: Any) -> tuple[int, int]:
        return 0, 0

    def init(self, rng: jax.Array, config: Any) -> dict:
        return {}

    def apply(self, params, obs, train, rng):
        return jnp.zeros((obs["proprio"].shape[0], 0, 0), jnp.float32)


RELATIVE_SCALE = 0.1  # metres: object positions relative to the TCP are given in units of 10 cm


class StateEncoder:
    """ "state": the privileged object state as tokens, one per object: its fields standardised by the
    policy with the demonstrations' per-field mean and std (`PolicyConfig.state_mean/std`), its position
    relative to the TCP (in RELATIVE_SCALE units: where to move is a difference the head need not learn to
    take), and a one-hot of the object's identity. No parameters of its own: the head reads the tokens."""

    name, trainable, privileged, frozen = "state", True, True, False

    def __init__(self, config: Any = None):
        pass

    def cameras(self, config: Any) -> tuple[str, ...]:
        return ()

    def token_shape(self, config: Any) -> tuple[int, int]:
        n = state_token_count(config)
        return n, STATE_FIELDS + 3 + n

    def init(self, rng: jax.Array, config: Any) -> dict:
        return {}

    def apply(self, params, obs, train, rng):
        x = obs["state"].astype(jnp.float32)  # (B, n, 6) standardised (n = 10 on the hand-written suites)
        raw = obs.get("state_raw", obs["state"]).astype(jnp.float32)
        rel = (raw[..., :3] - obs["proprio"][:, None, :3]) / RELATIVE_SCALE  # (B, n, 3)
        n = x.shape[1]
        ident = jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32), (x.shape[0], n, n))
        return jnp.concatenate([x, rel, ident], -1)  # (B, n, 9 + n)


def state_token_count(config: Any) -> int:
    """Tokens of the privileged state a policy reads: the hand-written suites' STATE_TOKENS, or as many as
    its demonstrations had (a LIBERO suite's scene: its objects, fixtures, first handle and the TCP target),
    read from the length of the per-field statistics `config.state_mean` (tokens x STATE_FIELDS)."""
    return len(getattr(config, "state_mean", ()) or ()) // STATE_FIELDS or STATE_TOKENS


# ------------------------------------------------------------------------------------------ registry
def _cnn_encoder(config: Any) -> Encoder:
    """The cnn encoder (policies/cnn.py), imported on first use: flax's conv stack is not needed otherwise."""
    from sedino_jax.policies.cnn import CnnPolicyEncoder

    return CnnPolicyEncoder(config)


def _towers_encoder(name: str, config: Any) -> Encoder:
    """Frozen towers, or with encoder_options["finetune_blocks"] = K > 0 their last K blocks trained
    (policies/finetune.py)."""
    from sedino_jax.policies.finetune import FinetunedTowers, finetune_blocks

    return FinetunedTowers(name, config) if finetune_blocks(config) > 0 else FrozenTowers(name, config)


_FACTORIES: dict[str, Callable[[Any], Encoder]] = {
    "clip": lambda c: FrozenTowers("clip", c),
    "dino": lambda c: _towers_encoder("dino", c),
    "sedino": lambda c: _towers_encoder("sedino", c),
    "none": NoImage,
    "state": StateEncoder,
    "cnn": _cnn_encoder,
}
NAMES = ("clip", "dino", "sedino", "none", "state", "cnn")


def register(name: str, factory: Callable[[Any], Encoder]) -> None:
    """Make `--encoder NAME` build `factory(policy_config)`."""
    _FACTORIES[name] = factory


def get(name: str, config: Any = None) -> Encoder:
    """The encoder `name` for a `PolicyConfig` (SedinoError for an unknown or not yet available one)."""
    if name not in _FACTORIES:
        raise SedinoError(f"unknown encoder {name!r}; expected one of {', '.join(NAMES)}")
    return _FACTORIES[name](config)


def is_privileged(name: str) -> bool:
    return name == "state" or bool(getattr(_FACTORIES.get(name), "privileged", False))


def state_stats(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per token and field mean and std (floored at 1e-3: constant fields such as a fixed cabinet stay 0)
    of (S, STATE_TOKENS, STATE_FIELDS) demonstration states."""
    mean = state.mean(0)
    std = np.maximum(state.std(0), 1e-3)
    return mean.astype(np.float32), std.astype(np.float32)
