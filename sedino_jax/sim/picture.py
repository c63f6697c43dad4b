"""A grid of rendered worlds for a look at a suite (`sedino env picture`): per world, agent-view RGB, wrist
RGB, segmentation and depth side by side, two worlds a row."""

from __future__ import annotations

import numpy as np


def world_grid(suite: str, worlds: int, size: int, seed: int) -> tuple[np.ndarray, list[str]]:
    """`worlds` worlds of `suite` (tasks spread over the suite), reset from PRNGKey(seed), rendered at
    `size` pixels: the (rows·size, 2·4·size, 3) uint8 grid, and one 'world i: task t: instruction' line
    per world."""
    import jax
    import jax.numpy as jnp

    from sedino_jax.sim import render, scene, xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite=suite))
    n, shape = worlds, (size, size)
    task_ids = (jnp.arange(n) * max(1, env.num_tasks // n)) % env.num_tasks
    states = xla.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n), task_ids)
    agent, wrist = env.mj_model.camera("agentview").id, env.mj_model.camera("wrist").id
    view = lambda d, c, camera: render.render(env, d, camera, shape, c)  # noqa: E731
    draw = xla.jit(jax.vmap(lambda d, c: (view(d, c, agent), view(d, c, wrist))))
    views, wrists = jax.device_get(draw(states.data, states.info["geom_rgb"]))
    palette = (np.random.default_rng(0).uniform(0.2, 1.0, (len(scene.OBJECT_NAMES), 3)) * 255).astype(
        np.uint8
    )
    palette[0] = 0
    rows = []
    for i in range(n):
        depth = views["depth"][i]  # near = bright, over the table's range of depths
        depth = np.where(depth > 0, 1.0 - np.clip((depth - 0.5) / 0.8, 0.0, 1.0), 0.0)
        rows.append(
            np.concatenate(
                [
                    views["rgb"][i],
                    wrists["rgb"][i],
                    palette[views["segmentation"][i]],
                    np.repeat((depth[..., None] * 255).astype(np.uint8), 3, -1),
                ],
                axis=1,
            )
        )  # (size, 4·size, 3)
    cols = 2
    rows += [np.zeros_like(rows[0])] * (-len(rows) % cols)
    grid = np.concatenate(
        [np.concatenate(rows[r : r + cols], axis=1) for r in range(0, len(rows), cols)], axis=0
    )
    lines = [f"world {i}: task {t}: {env.instructions[t]}" for i, t in enumerate(np.asarray(task_ids))]
    return grid, lines
