"""Environment throughput: MJX env steps/s (state only, 64x64, 224x224 RGB) at 1,024 and 4,096 worlds, against
CPU MuJoCo stepping the same scene on all cores (mujoco.rollout, open loop), measured in the same run.

    PYTHONPATH=. python3 bench/env.py              # on the GPU machine
    PYTHONPATH=. python3 bench/env.py --smoke      # tiny CPU check
    PYTHONPATH=. python3 bench/env.py --suite libero_goal --variants "state only,64x64 RGB,128x128 RGB"

One env step = ctrl_dt / timestep physics steps (5 by default) plus the IK controller, success check and, when
asked, the image. With --expert it also measures the scripted expert's success over --seeds seeds per task on
all 40 tasks in one batched run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def time_env(
    env_config, num_envs: int, steps: int, repeats: int, profile_dir: str | None = None
) -> tuple[float, float]:
    """(env steps/s, compile s) of jit(vmap(step)) under lax.scan with random actions."""
    from sedino_jax.sim.env import TabletopEnv

    env = TabletopEnv(env_config)
    rngs = jax.random.split(jax.random.PRNGKey(0), num_envs)
    states = jax.jit(jax.vmap(env.reset))(rngs, jnp.arange(num_envs) % env.num_tasks)

    @jax.jit
    def run(states, key):
        def body(states, k):
            actions = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            states = jax.vmap(env.step)(states, actions)
            return states, states.obs["rgb"][:, 0, 0, 0] if "rgb" in states.obs else states.reward

        return jax.lax.scan(body, states, jax.random.split(key, steps))

    t0 = time.perf_counter()
    compiled = run.lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(states, jax.random.PRNGKey(1)))  # warm-up
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(states, jax.random.PRNGKey(2 + r)))
        times.append(time.perf_counter() - t0)
    if profile_dir:
        from benchutil import gpu_kernel_table

        gpu_kernel_table(
            lambda: jax.block_until_ready(compiled(states, jax.random.PRNGKey(1))), profile_dir, 1, 15
        )
    return num_envs * steps / statistics.median(times), compile_s


def time_cpu_mujoco(num_envs: int, steps: int, n_substeps: int, suite: str = "spatial") -> tuple[float, int]:
    """(env steps/s, threads) of CPU MuJoCo: mujoco.rollout on all cores, servos holding the home pose."""
    import copy

    import mujoco
    from mujoco import rollout

    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite=suite))
    st = jax.jit(env.reset)(jax.random.PRNGKey(0), 0)
    m = env.mj_model
    if "body_pos" in st.info:  # a LIBERO suite: task 0's fixture poses
        m = copy.deepcopy(m)
        m.body_pos[:] = np.asarray(st.info["body_pos"])
        m.body_quat[:] = np.asarray(st.info["body_quat"])
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(st.data.qpos)
    d.mocap_pos[:] = np.asarray(st.data.mocap_pos)
    d.ctrl[:] = np.asarray(st.data.ctrl)
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    nthread = os.cpu_count() or 1
    initial = np.tile(state, (num_envs, 1))
    control = np.tile(np.asarray(d.ctrl), (num_envs, steps * n_substeps, 1))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as runner:
        runner.rollout(m, datas, initial, control[:, :2])  # warm-up
        t0 = time.perf_counter()
        runner.rollout(m, datas, initial, control)
        elapsed = time.perf_counter() - t0
    return num_envs * steps / elapsed, nthread


def expert_success(seeds: int) -> dict:
    """The scripted expert on all 40 tasks x `seeds` seeds in one batched run."""
    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.tasks import SUITES

    env = TabletopEnv(EnvConfig(suite="all"))
    n = env.num_tasks * seeds
    t0 = time.perf_counter()
    result = rollout.evaluate(env, "expert", num_envs=n, episodes=n, seed=0, progress=False).summary()
    result["wall_s"] = time.perf_counter() - t0
    per_suite = {}
    for k, suite in enumerate(SUITES):
        rows = [result["per_task"][str(10 * k + i)] for i in range(10)]
        per_suite[suite] = {
            "success_rate": float(np.mean([r["success_rate"] for r in rows])),
            "per_task": [r["success_rate"] for r in rows],
            "mean_length": [round(r["mean_length"], 1) for r in rows],
        }
    result["per_suite"] = per_suite
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    parser.add_argument("--worlds", default="1024,4096")
    parser.add_argument("--steps", type=int, default=20, help="env steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--expert", type=int, default=0, metavar="SEEDS", help="also measure expert success")
    parser.add_argument("--skip-224-at", type=int, default=0, help="skip 224x224 at this many worlds or more")
    parser.add_argument("--expert-after", type=int, default=2, help="run the expert after this many timings")
    parser.add_argument("--fast", action="store_true", help="also time 2 physics steps of 25 ms per env step")
    parser.add_argument("--variants", default=None, help='comma list of names to time, e.g. "64x64 RGB"')
    parser.add_argument("--profile", default=None, metavar="DIR", help="GPU kernel table of each timing")
    parser.add_argument("--cpu-worlds", default="1024", help="CPU MuJoCo baseline sizes ('' to skip)")
    parser.add_argument("--suite", default="spatial", help="the suite stepped (e.g. libero_goal, libero_10)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from sedino_jax.sim.env import EnvConfig

    worlds = [4] if args.smoke else [int(w) for w in args.worlds.split(",")]
    steps, repeats = (2, 1) if args.smoke else (args.steps, args.repeats)
    # name -> camera, image size, physics timestep, ray caster (render.RAY_CASTERS)
    variants = [
        ("state only", None, (64, 64), 0.01, "fused"),
        ("64x64 RGB", "agentview", (64, 64), 0.01, "fused"),
        ("128x128 RGB", "agentview", (128, 128), 0.01, "fused"),
        ("224x224 RGB", "agentview", (224, 224), 0.01, "fused"),
        ("64x64 RGB (mjx.ray)", "agentview", (64, 64), 0.01, "mjx"),
        ("224x224 RGB (mjx.ray)", "agentview", (224, 224), 0.01, "mjx"),
    ]
    if args.fast:  # 2 physics steps of 25 ms per control step
        variants += [
            ("state only, 2 x 25 ms", None, (64, 64), 0.025, "fused"),
            ("64x64 RGB, 2 x 25 ms", "agentview", (64, 64), 0.025, "fused"),
        ]
    if args.smoke:
        variants = [
            ("state only", None, (64, 64), 0.01, "fused"),
            ("32x32 RGB", "agentview", (32, 32), 0.01, "fused"),
            ("32x32 RGB (mjx.ray)", "agentview", (32, 32), 0.01, "mjx"),
        ]
    if args.variants:  # in the order given, so a run cut short has timed the first ones
        by_name = {v[0]: v for v in variants}
        unknown = [n for n in args.variants.split(",") if n.strip() not in by_name]
        if unknown:
            parser.error(f"unknown --variants {unknown}; expected some of {list(by_name)}")
        variants = [by_name[name.strip()] for name in args.variants.split(",")]
    print(f"devices: {jax.devices()}", flush=True)
    out = {"rows": [], "n_substeps": EnvConfig().n_substeps, "device": str(jax.devices()[0])}
    out["suite"] = args.suite

    def save():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=2)

    def run_expert():
        res = expert_success(args.expert)
        out["expert"] = {
            k: v
            for k, v in res.items()
            if k in ("success_rate", "per_suite", "steps_per_second", "wall_s", "episodes")
        }
        print(json.dumps(out["expert"]["per_suite"]), flush=True)
        worst = min(min(v["per_task"]) for v in res["per_suite"].values())
        print(f"expert: lowest per-task success {worst:.2f}", flush=True)
        print(
            f"expert: {res['success_rate']:.4f} over {res['episodes']} episodes, "
            f"{res['steps_per_second']:.0f} env steps/s, {res['wall_s']:.0f} s",
            flush=True,
        )
        save()

    n_substeps = EnvConfig().n_substeps
    rows = out["rows"]
    for cpu_worlds in [64] if args.smoke else [int(w) for w in args.cpu_worlds.split(",") if w]:
        cpu_sps, nthread = time_cpu_mujoco(cpu_worlds, 2 if args.smoke else 20, n_substeps, args.suite)
        rows.append(
            {
                "variant": f"CPU MuJoCo rollout, {nthread} threads, state only",
                "worlds": cpu_worlds,
                "env_steps_per_s": cpu_sps,
            }
        )
        print(
            f"CPU MuJoCo ({nthread} threads) {cpu_worlds} worlds: {cpu_sps:10.0f} env steps/s "
            f"({n_substeps} physics steps each)",
            flush=True,
        )
        save()
    # the headline pair first (64x64 RGB and state only at the smallest size), 224x224 last
    jobs = sorted(((n, v) for n in worlds for v in variants), key=lambda j: (j[1][2] == (224, 224), j[0]))
    for k, (n, (name, camera, size, timestep, caster)) in enumerate(jobs):
        if args.expert and k == args.expert_after:
            run_expert()
        if args.skip_224_at and n >= args.skip_224_at and size == (224, 224):
            continue
        config = EnvConfig(
            suite=args.suite, camera=camera, image_size=size, timestep=timestep, ray_caster=caster
        )
        profile = args.profile and f"{args.profile}/{k}"
        sps, compile_s = time_env(config, n, steps, repeats, profile)
        rows.append(
            {
                "variant": name,
                "worlds": n,
                "env_steps_per_s": sps,
                "compile_s": compile_s,
                "physics_steps_per_env_step": config.n_substeps,
            }
        )
        print(f"MJX {name:28s} {n:5d} worlds: {sps:10.0f} env steps/s (compile {compile_s:.0f} s)")
        save()
    if args.expert and len(jobs) <= args.expert_after:
        run_expert()
    print("\n| variant | worlds | env steps/s |\n|---|---:|---:|")
    for r in rows:
        print(f"| {r['variant']} | {r['worlds']} | {r['env_steps_per_s']:,.0f} |")


if __name__ == "__main__":
    main()
