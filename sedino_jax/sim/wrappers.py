"""Wrappers in MuJoCo Playground / Brax style: batching with jax.vmap, episode limits, auto-reset."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sedino_jax.errors import SedinoError
from sedino_jax.sim.env import State, TabletopEnv


class Wrapper:
    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)


class EpisodeWrapper(Wrapper):
    """Ends an episode (done = 1, info['truncated'] = 1) after `episode_length` steps, or after the task's own
    step budget when `episode_length` is None."""

    def __init__(self, env, episode_length: int | None = None):
        super().__init__(env)
        self.episode_length = episode_length

    def _limit(self, state: State) -> jax.Array:
        if self.episode_length is not None:
            return jnp.asarray(self.episode_length, jnp.int32)
        return self.env.tables.max_steps[state.info["task_id"]]

    def reset(self, rng, task_id=None) -> State:
        state = self.env.reset(rng, task_id)
        return state.replace(info=dict(state.info, truncated=jnp.zeros(())))

    def step(self, state: State, action) -> State:
        state = self.env.step(state, action)
        out_of_time = state.info["step"] >= self._limit(state)
        truncated = (out_of_time & (state.done == 0)).astype(jnp.float32)
        done = jnp.maximum(state.done, out_of_time.astype(jnp.float32))
        return state.replace(done=done, info=dict(state.info, truncated=truncated))


class AutoResetWrapper(Wrapper):
    """Replaces a finished world by a fresh reset (new layout from the world's rng, same task). The reset is
    computed every step and selected where done: one `mjx.forward` extra per control step, so the episode
    starts are fresh draws, not a cached first state."""

    def reset(self, rng, task_id=None) -> State:
        return self.env.reset(rng, task_id)

    def step(self, state: State, action) -> State:
        state = self.env.step(state, action)
        rng, k_reset = jax.random.split(state.info["rng"])
        fresh = self.env.reset(k_reset, state.info["task_id"])
        done = state.done > 0
        chosen = jax.tree.map(lambda new, old: jnp.where(done, new, old), fresh, state)
        # the finished step's reward, done, success and truncation stay visible; the data is the fresh world's
        info = dict(chosen.info, rng=rng)
        for key in ("success", "truncated"):
            if key in state.info:
                info[key] = state.info[key]
        return chosen.replace(reward=state.reward, done=state.done, metrics=state.metrics, info=info)


class VmapWrapper(Wrapper):
    """Batched reset(rngs (N, 2), task_ids (N,) | None) and step(states, actions (N, 5)). Concrete task ids
    out of range and actions of the wrong shape are SedinoErrors."""

    def reset(self, rngs, task_ids=None) -> State:
        if hasattr(self.env, "check_task_ids"):
            self.env.check_task_ids(task_ids)
        if task_ids is None:
            return jax.vmap(lambda r: self.env.reset(r))(rngs)
        return jax.vmap(self.env.reset)(rngs, task_ids)

    def step(self, state: State, action) -> State:
        worlds = jnp.shape(state.info["step"])[0]  # (N,) step counters
        if jnp.ndim(action) != 2 or jnp.shape(action)[0] != worlds:
            raise SedinoError(
                f"actions of shape {tuple(jnp.shape(action))} for {worlds} worlds; expected ({worlds}, 5)"
            )
        return jax.vmap(self.env.step)(state, action)


def wrap_for_training(env: TabletopEnv, episode_length: int | None = None) -> VmapWrapper:
    """Episode limit, then auto-reset, then batching: the usual stack for RL or behaviour-cloning rollouts."""
    return VmapWrapper(AutoResetWrapper(EpisodeWrapper(env, episode_length)))
