"""MJX on XLA:CPU: env steps/s and compile time of the same programs with `sim.xla.CPU_COMPILER_OPTIONS`
(LLVM -O1, what every simulating command uses on the CPU) and with XLA's default options (the baseline),
in the same run. Two programs: `jit(scan(vmap(env.step)))` with random actions, and a whole expert episode
with 56x56 agentview images (`episode.episode_fn`, what the demo and `sedino collect` compile).

    PYTHONPATH=. python3 bench/cpu_physics.py                # on a CPU machine (JAX_PLATFORMS=cpu)
    PYTHONPATH=. python3 bench/cpu_physics.py --worlds 5,8 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from benchutil import median_seconds  # noqa: E402


def timed(fn, args, repeats: int) -> tuple[float, float, object]:
    """(compile s, median run s, output) of jitted fn on args."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up, and the output to compare
    run_s = median_seconds(lambda: jax.block_until_ready(compiled(*args)), repeats, warmup=0)
    return compile_s, run_s, jax.device_get(out)


def main() -> None:
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.episode import episode_fn
    from sedino_jax.sim.xla import CPU_COMPILER_OPTIONS

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--worlds", default="5,8", help="comma list of world counts")
    parser.add_argument("--steps", type=int, default=20, help="env steps per timed step scan")
    parser.add_argument("--episode-steps", type=int, default=90, help="steps of the expert episode")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    size = 56
    env = TabletopEnv(EnvConfig(suite="goal", camera="agentview", image_size=(size, size)))
    options = {"default -O2 (baseline)": None, "sim.xla (-O1)": CPU_COMPILER_OPTIONS}
    rows = []
    print(f"devices: {jax.devices()}; {os.cpu_count()} CPUs; jax {jax.__version__}", flush=True)
    for worlds in [int(w) for w in args.worlds.split(",")]:
        keys = jax.random.split(jax.random.PRNGKey(0), worlds)
        task_ids = jnp.arange(worlds) % env.num_tasks
        states = jax.jit(jax.vmap(env.reset))(keys, task_ids)
        actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, worlds, env.action_size), minval=-1)

        def steps(states, actions):
            return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, actions)[0].data.qpos

        episode = episode_fn(
            env, "expert", args.episode_steps, demos=True, cameras=("agentview",), image_size=(size, size)
        )
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.arange(worlds))
        outputs = {}
        for name, opts in options.items():
            for program, fn, fn_args, n in (
                ("env.step scan, random actions", steps, (states, actions), args.steps),
                ("expert episode + 56x56 images", episode, (rngs, task_ids), args.episode_steps),
            ):
                compile_s, run_s, out = timed(jax.jit(fn, compiler_options=opts), fn_args, args.repeats)
                outputs[(program, name)] = out
                row = {
                    "program": program,
                    "options": name,
                    "worlds": worlds,
                    "env_steps_per_s": worlds * n / run_s,
                    "ms_per_world_step": 1e3 * run_s / (worlds * n),
                    "compile_s": compile_s,
                }
                rows.append(row)
                print(
                    f"{worlds:3d} worlds  {program:32s} {name:24s} {row['env_steps_per_s']:8.0f} env steps/s "
                    f"({row['ms_per_world_step']:.1f} ms per world-step), compile {compile_s:.1f} s",
                    flush=True,
                )
        base, fast = (outputs[("expert episode + 56x56 images", n)] for n in options)
        same = bool(
            np.array_equal(base["success"], fast["success"])
            and np.array_equal(base["length"], fast["length"])
        )
        tcp = float(np.abs(np.asarray(base["tcp"]) - np.asarray(fast["tcp"])).max())
        print(
            f"{worlds:3d} worlds  expert episodes: same success and length {same}; "
            f"max |TCP difference| {tcp:.2e} m"
        )
        rows.append({"worlds": worlds, "same_success_and_length": same, "max_tcp_difference_m": tcp})
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "jax": jax.__version__, "cpus": os.cpu_count()}, f, indent=2)


if __name__ == "__main__":
    main()
