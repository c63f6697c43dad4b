"""Batched evaluation and demonstration collection: one jitted `lax.scan` per episode for N worlds.

Episode e runs task e % num_tasks from seed `seed + e`; rounds of `num_envs` worlds run until `episodes`
episodes are done. A world's episode ends at its task's first success or after the task's step budget.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import expert as expert_lib
from sedino_jax.sim.env import TabletopEnv

POLICIES = ("expert", "random")
# On XLA:CPU (jaxlib 0.10.2, 2 cores) a vmapped step over 40 worlds never returned (all threads parked on a
# futex) while 10 worlds ran; until that is understood, CPU rollouts run rounds of at most this many worlds.
CPU_MAX_WORLDS = 8


def make_policy(env: TabletopEnv, name: str) -> tuple[Callable, Callable]:
    """(init(state) -> pstate, act(state, pstate, rng) -> (action, pstate)), both for one world."""
    if name == "expert":
        return expert_lib.init, lambda state, ps, rng: expert_lib.act(env, state, ps)
    if name == "random":
        return (
            lambda state: jnp.zeros(()),
            lambda state, ps, rng: (jax.random.uniform(rng, (5,), minval=-1.0, maxval=1.0), ps),
        )
    raise SedinoError(f"unknown policy {name!r}; expected one of {', '.join(POLICIES)}")


def episode_fn(
    env: TabletopEnv,
    policy: str,
    num_steps: int,
    record: int = 0,
    record_every: int = 2,
    record_size: tuple[int, int] = (96, 96),
    demos: bool = False,
) -> Callable:
    """A jittable fn(rngs (N, 2), task_ids (N,)) -> dict with success (N,), length (N,), and optionally
    frames (T', record, H, W, 3) of the first `record` worlds from the agentview camera and demonstrations."""
    init, act = make_policy(env, policy)
    limits = env.tables.max_steps

    def one_world(rng, task_id):
        k_reset, k_policy = jax.random.split(rng)
        state = env.reset(k_reset, task_id)
        return state, init(state), k_policy

    def run(rngs, task_ids):
        from sedino_jax.sim import render

        states, pstates, keys = jax.vmap(one_world)(rngs, task_ids)
        n = task_ids.shape[0]
        camera = env.mj_model.camera("agentview").id

        def body(carry, t):
            states, pstates, keys, finished, success, length = carry
            keys, k_act = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
            obs = states.obs
            actions, pstates = jax.vmap(act)(states, pstates, k_act)
            states = jax.vmap(env.step)(states, actions)
            newly = ~finished & states.info["success"]
            success = success | newly
            length = jnp.where(finished, length, t + 1)
            finished = finished | states.info["success"] | (t + 1 >= limits[task_ids])
            out = {}
            if record:
                sub = jax.tree.map(lambda x: x[:record], states)
                out["frames"] = jax.lax.cond(
                    t % record_every == 0,
                    lambda: jax.vmap(lambda d, c: render.render(env, d, camera, record_size, c)["rgb"])(
                        sub.data, sub.info["geom_rgb"]
                    ),
                    lambda: jnp.zeros((record, *record_size, 3), jnp.uint8),
                )
            if demos:
                out.update(proprio=obs["proprio"], action=actions, active=~finished | newly)
            return (states, pstates, keys, finished, success, length), out

        init_carry = (states, pstates, keys, jnp.zeros(n, bool), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
        (_, _, _, _, success, length), out = jax.lax.scan(body, init_carry, jnp.arange(num_steps))
        if record:
            out["frames"] = out["frames"][::record_every]
        return dict(out, success=success, length=length)

    return run


def evaluate(
    env: TabletopEnv,
    policy: str = "expert",
    num_envs: int = 16,
    episodes: int | None = None,
    seed: int = 0,
    record: int = 0,
    progress: bool = True,
    demos: bool = False,
) -> dict:
    """Success rate overall and per task, env steps per second (compile excluded), optional frames."""
    from tqdm import tqdm

    episodes = num_envs if episodes is None else episodes
    if num_envs < 1 or episodes < 1:
        raise SedinoError(f"--num-envs and --episodes must be >= 1 (got {num_envs}, {episodes})")
    if jax.default_backend() == "cpu" and num_envs > CPU_MAX_WORLDS:
        print(f"note: on CPU the worlds run in rounds of {CPU_MAX_WORLDS} (XLA:CPU hang, see rollout.py)")
        num_envs = CPU_MAX_WORLDS
    num_steps = int(np.max(np.asarray(env.tables.max_steps)))
    run = jax.jit(episode_fn(env, policy, num_steps, record=min(record, num_envs), demos=demos))
    rounds = math.ceil(episodes / num_envs)
    task_of, succ_of, len_of, frames, demo_rounds = [], [], [], None, []
    compiled, elapsed = None, 0.0
    bar = tqdm(range(rounds), desc=f"{env.config.suite}/{policy}", unit="round", disable=not progress)
    for r in bar:
        ep = np.arange(r * num_envs, (r + 1) * num_envs)
        rngs = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(seed), e))(jnp.asarray(ep))
        task_ids = jnp.asarray(ep % env.num_tasks, jnp.int32)
        if compiled is None:
            t0 = time.perf_counter()
            compiled = run.lower(rngs, task_ids).compile()
            bar.write(
                f"compiled the {num_envs}-world episode ({num_steps} steps) "
                f"in {time.perf_counter() - t0:.1f} s"
            )
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(rngs, task_ids))
        elapsed += time.perf_counter() - t0
        keep = ep < episodes
        task_of.append(np.asarray(task_ids)[keep])
        succ_of.append(np.asarray(out["success"])[keep])
        len_of.append(np.asarray(out["length"])[keep])
        if record and frames is None:
            frames = np.asarray(out["frames"])
        if demos:  # only the episodes asked for: (T, n, ...) per step, (n,) per episode
            steps = {k: np.asarray(out[k])[:, keep] for k in ("proprio", "action", "active")}
            demo_rounds.append(
                steps | {"task_id": np.asarray(task_ids)[keep], "success": np.asarray(out["success"])[keep]}
            )
        bar.set_postfix(success=f"{np.concatenate(succ_of).mean():.3f}")
    tasks_done, success, lengths = map(np.concatenate, (task_of, succ_of, len_of))
    per_task = {}
    for t in range(env.num_tasks):
        mask = tasks_done == t
        if mask.any():
            per_task[str(t)] = {
                "instruction": env.instructions[t],
                "episodes": int(mask.sum()),
                "success_rate": float(success[mask].mean()),
                "mean_length": float(lengths[mask].mean()),
            }
    result = {
        "suite": env.config.suite,
        "policy": policy,
        "num_envs": num_envs,
        "episodes": int(len(success)),
        "success_rate": float(success.mean()),
        "per_task": per_task,
        "steps_per_second": rounds * num_envs * num_steps / elapsed,
        "episode_steps": num_steps,
        "device": str(jax.devices()[0].platform),
    }
    if frames is not None:
        result["_frames"] = frames
    if demos:
        result["_demos"] = demo_rounds
    return result


def save_gif(frames: np.ndarray, path: str, fps: int = 10) -> None:
    """frames (T, n, H, W, 3) uint8 -> an animated GIF with the n worlds side by side (up to 4 per row)."""
    from PIL import Image

    t, n, h, w, _ = frames.shape
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    grid = np.zeros((t, rows * h, cols * w, 3), np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        grid[:, r * h : (r + 1) * h, c * w : (c + 1) * w] = frames[:, i]
    images = [Image.fromarray(f) for f in grid]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
