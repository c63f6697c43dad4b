"""The policy seam: what `rollout.evaluate` runs in every world.

A policy is any object with `init` and `act` (the `Policy` protocol below), written for ONE world; the rollout
vmaps both over worlds and runs them inside its jitted `lax.scan`, so they must be pure and jittable:

    init(rng, obs_spec) -> policy_state
    act(params, policy_state, obs, instruction_features, rng) -> (action, policy_state)

- `rng`: a PRNG key of the world; `act` gets a fresh one every step.
- `obs_spec`: `env.observation_spec`, a dict name -> `jax.ShapeDtypeStruct` of one world's observation.
- `params`: anything (a pytree, or None), shared by all worlds (not vmapped), passed to `evaluate`.
- `obs`: the world's observation dict (`proprio` (12,), and `rgb`/`depth`/`segmentation` when the env has
  a camera). A policy whose `privileged` attribute is True also finds the whole env `State` of the world
  (MJX data, `info` with the task id and controller target; its own `obs` emptied) under
  `obs[PRIVILEGED]` = `obs["privileged"]`: the scripted expert reads object poses from there. Learned
  policies leave `privileged` False and see only what a robot would.
- `instruction_features`: (P,) the row of `evaluate(..., instruction_features=(num_tasks, P))` for the
  world's task (e.g. the CLIP text embedding of its instruction); zeros (1,) when none were given.
- `action`: (env.action_size,) = (5,) float, clipped to [-1, 1] by the env.

A policy may carry a `name` attribute (str) that the rollout reports; otherwise its class name is used.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from sedino_jax.sim import expert as expert_lib

PRIVILEGED = "privileged"  # obs key of the env State, for policies with `privileged = True`


@runtime_checkable
class Policy(Protocol):
    """One world's policy; see the module docstring for the meaning of each argument."""

    def init(self, rng: jax.Array, obs_spec: dict[str, jax.ShapeDtypeStruct]) -> Any: ...

    def act(
        self, params: Any, policy_state: Any, obs: dict, instruction_features: jax.Array, rng: jax.Array
    ) -> tuple[jax.Array, Any]: ...


def is_privileged(policy: Policy) -> bool:
    """Whether the rollout must hand this policy the env State under obs[PRIVILEGED]."""
    return bool(getattr(policy, "privileged", False))


def policy_name(policy: Policy) -> str:
    return str(getattr(policy, "name", type(policy).__name__))


class ExpertPolicy:
    """The scripted expert (sim/expert.py; sim/libero_expert.py for the LIBERO suites): a phase machine per
    goal that reads the privileged env State."""

    name = "expert"
    privileged = True

    def __init__(self, env):
        from sedino_jax.sim import libero, libero_expert

        self.env = env
        # the LIBERO suites' expert reads their BDDL goal tables (sim/libero_expert.py)
        self._lib = libero_expert if env.config.suite in libero.LIBERO_SUITES else expert_lib

    def init(self, rng: jax.Array, obs_spec: dict) -> expert_lib.ExpertState:
        return self._lib.init()

    def act(
        self, params: Any, policy_state: expert_lib.ExpertState, obs: dict, instruction_features, rng
    ) -> tuple[jax.Array, expert_lib.ExpertState]:
        return self._lib.act(self.env, obs[PRIVILEGED], policy_state)


class RandomPolicy:
    """Uniform actions in [-1, 1]^action_size, one fresh draw per step; no state."""

    name = "random"

    def __init__(self, action_size: int):
        self.action_size = int(action_size)

    def init(self, rng: jax.Array, obs_spec: dict) -> jax.Array:
        return jnp.zeros((), jnp.int32)  # () placeholder: the policy keeps no state

    def act(self, params, policy_state, obs, instruction_features, rng) -> tuple[jax.Array, jax.Array]:
        action = jax.random.uniform(rng, (self.action_size,), minval=-1.0, maxval=1.0)  # (A,)
        return action, policy_state
