"""The episode program: one jitted `lax.scan` over an episode of N worlds, for any policy.

`episode_fn` builds fn(rngs, task_ids, params, instruction_features) -> per-world results (and, on request,
recorded frames and per-step demonstrations); `sim.rollout.evaluate` runs it in rounds of worlds. World n
splits its PRNG key into the reset, policy-init and per-step policy keys; the scan runs `num_steps` steps
for every world and freezes a world's success and length at its episode's end (first success or its
task's step budget, capped by `max_steps`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from sedino_jax.errors import SedinoError
from sedino_jax.sim import render
from sedino_jax.sim.env import TabletopEnv
from sedino_jax.sim.policy import PRIVILEGED, ExpertPolicy, Policy, RandomPolicy, is_privileged
from sedino_jax.sim.privileged import state_tokens

POLICIES = ("expert", "random")


def resolve_policy(env: TabletopEnv, policy: Policy | str) -> Policy:
    """A Policy object; the names "expert" and "random" give ExpertPolicy(env) and RandomPolicy."""
    if isinstance(policy, str):
        if policy == "expert":
            return ExpertPolicy(env)
        if policy == "random":
            return RandomPolicy(env.action_size)
        raise SedinoError(f"unknown policy {policy!r}; expected one of {', '.join(POLICIES)} or a Policy")
    if not (callable(getattr(policy, "init", None)) and callable(getattr(policy, "act", None))):
        raise SedinoError(
            f"policy {policy!r} has no init/act; expected a sim.policy.Policy or one of {', '.join(POLICIES)}"
        )
    return policy


def episode_fn(
    env: TabletopEnv,
    policy: Policy | str,
    num_steps: int,
    record: int = 0,
    record_every: int = 2,
    record_size: tuple[int, int] = (96, 96),
    demos: bool = False,
    cameras: Sequence[str] = (),
    image_size: tuple[int, int] = (224, 224),
    max_steps: int | None = None,
) -> Callable:
    """A jittable fn(rngs (N, 2), task_ids (N,), params=None, instruction_features=None (N, P)) -> dict:
    success (N,), length (N,), tcp (T + 1, N, 3); with `record`, frames (T', record, H, W, 3) of the first
    worlds (agentview); with `demos`, per step (T, N, ...): proprio, action and `image_<camera>` for each of
    `cameras`, rendered in the scan from the state the action was taken in."""
    policy = resolve_policy(env, policy)
    privileged = is_privileged(policy)
    obs_spec = env.observation_spec
    limits = env.tables.max_steps  # (num_tasks,)
    if max_steps is not None:
        limits = jnp.minimum(limits, max_steps)
    camera_ids = {cam: env.mj_model.camera(cam).id for cam in cameras}
    # the tabletop suites' privileged state (sim.privileged.state_tokens); other scenes record none
    has_state = all(hasattr(env, a) for a in ("slot_state", "receptacle_xy", "drawer_opening", "handle_geom"))

    def one_world(rng, task_id):
        k_reset, k_init, k_act = jax.random.split(rng, 3)
        state = env.reset(k_reset, task_id)
        return state, policy.init(k_init, obs_spec), k_act

    def draw(states, camera_id, size):
        return jax.vmap(lambda d, c: render.render(env, d, camera_id, size, c, env.config.ray_caster)["rgb"])(
            states.data, states.info["geom_rgb"]
        )

    def run(rngs, task_ids, params=None, instruction_features=None):
        n = task_ids.shape[0]
        if instruction_features is None:
            instruction_features = jnp.zeros((n, 1), jnp.float32)  # (N, 1)
        states, pstates, keys = jax.vmap(one_world)(rngs, task_ids)
        act = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0))
        camera = env.mj_model.camera("agentview").id

        def body(carry, t):
            states, pstates, keys, finished, success, length = carry
            keys, k_act = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
            obs = states.obs
            if privileged:
                obs = dict(obs, **{PRIVILEGED: states.replace(obs={})})
            actions, pstates = act(params, pstates, obs, instruction_features, k_act)
            actions = jnp.asarray(actions, jnp.float32)  # (N, 5)
            out = {}
            if demos:
                out.update(proprio=states.obs["proprio"], action=actions)
                if has_state:
                    out["state"] = jax.vmap(lambda st: state_tokens(env, st))(states)  # (N, 10, 6) privileged
                for cam, cid in camera_ids.items():
                    out[f"image_{cam}"] = draw(states, cid, image_size)  # (N, S, S, 3) uint8
            states = jax.vmap(env.step)(states, actions)
            success = success | (~finished & states.info["success"])
            length = jnp.where(finished, length, t + 1)
            finished = finished | states.info["success"] | (t + 1 >= limits[task_ids])
            out["tcp"] = states.obs["proprio"][:, :3]
            if record:
                sub = jax.tree.map(lambda x: x[:record], states)
                out["frames"] = jax.lax.cond(
                    t % record_every == 0,
                    lambda: draw(sub, camera, record_size),
                    lambda: jnp.zeros((record, *record_size, 3), jnp.uint8),
                )
            return (states, pstates, keys, finished, success, length), out

        tcp0 = states.obs["proprio"][:, :3]  # (N, 3)
        init_carry = (states, pstates, keys, jnp.zeros(n, bool), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
        (last, _, _, _, success, length), out = jax.lax.scan(body, init_carry, jnp.arange(num_steps))
        if has_state:  # the privileged state at reset and after the last step (a failed episode's end)
            out["initial_state"] = jax.vmap(lambda st: state_tokens(env, st))(states)  # (N, 10, 6)
            out["final_state"] = jax.vmap(lambda st: state_tokens(env, st))(last)
        out["tcp"] = jnp.concatenate([tcp0[None], out["tcp"]])  # (T + 1, N, 3)
        if record:
            out["frames"] = out["frames"][::record_every]
        return dict(out, success=success, length=length)

    return run
