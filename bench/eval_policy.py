"""Closed-loop policy evaluation throughput: env steps/s of a SeDINO-B/14 policy at 224x224 in N parallel
worlds (render + on-device preprocessing + encoder + policy head + physics in one jitted scan), each part
timed alone, and the projected wall time of a full LIBERO-sized evaluation.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/eval_policy.py --json /tmp/eval_policy.json   # GPU
    PYTHONPATH=. python3 bench/eval_policy.py --smoke                                           # CPU check

Random weights (timing does not depend on them): DINOv2-B/14 with 4 registers, CLIP B/16, a 512->768 φ, the
policy head; towers in bf16 (--dtype float32 for fp32). Parts, each at the same N worlds:
  full      `rollout.evaluate` with the policy, env camera agentview at --size (`sedino eval policy`)
  physics   the same rollout with random actions and no camera (MJX step + IK + success check)
  render    jit(vmap(render)) of the agentview camera at --size alone, from reset states
  encoder   preprocessing + SeDINO ṽ + pooling + head on N frames alone (`PolicyModel.apply`)
Projection: 4 suites x 10 tasks x 50 episodes with LIBERO's episode limits (spatial 220, object 280, goal 300,
long 520 steps); every world runs its suite's limit (the scan does), in rounds of N worlds;
projected seconds = sum over suites of rounds x limit x N / (full env steps/s), plus the compile measured
here once per suite.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

LIBERO_LIMITS = {"spatial": 220, "object": 280, "goal": 300, "long": 520}
TASKS, EPISODES = 10, 50


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny towers, 2 worlds, 3 steps, 28x28 (CPU)")
    parser.add_argument("--num-envs", type=int, default=500, help="worlds per round (default 500: a suite)")
    parser.add_argument("--steps", type=int, default=40, help="steps of each timed episode")
    parser.add_argument("--size", type=int, default=224, help="rendered and encoder image side")
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls of the render and encoder parts")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.policies.features import Towers
    from sedino_jax.policies.head import init_head_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig
    from sedino_jax.sim import render, rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.towers.clip import ClipModel, init_params
    from sedino_jax.towers.dinov2 import Dinov2Model

    t_start = time.time()
    stamp = lambda: f"[{time.time() - t_start:6.0f} s]"  # noqa: E731
    device = jax.devices()[0]
    dtype = jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32
    if args.smoke:
        args.num_envs, args.steps, args.size, args.repeats = 2, 3, 28, 1
        name = "tiny SeDINO (smoke)"
    else:
        name = "SeDINO-B/14 (DINOv2-B/14-reg + CLIP B/16)"
    from benchutil import tower_configs

    dino_config, clip_config = tower_configs(args.smoke, width=32)
    n, size = args.num_envs, args.size
    print(
        f"device: {device.device_kind} ({device.platform}); {name} at {size}x{size}, {n} worlds, "
        f"{args.steps} steps, {args.dtype}"
    )

    dinov2 = Dinov2Model.random(dino_config, seed=0, dtype=dtype)
    clip = ClipModel(config=clip_config, params=init_params(clip_config, 1), dtype=dtype)
    aligner = Aligner.random(clip_config.projection_dim, dino_config.hidden_size, seed=2)
    towers = Towers("sedino", clip=clip, dinov2=dinov2, aligner=aligner, tower_size=size, grid=4)
    config = PolicyConfig(
        encoder="sedino", image_size=size, tower_size=size, grid=4, dim=towers.dim, text_dim=towers.text_dim
    )
    model = PolicyModel(config, init_head_params(config, 0), towers)
    results: dict = {
        "device": device.device_kind,
        "platform": device.platform,
        "encoder": name,
        "size": size,
        "num_envs": n,
        "steps": args.steps,
        "dtype": args.dtype,
        "smoke": args.smoke,
    }

    def timed_rollout(env, policy, params, features) -> tuple[float, float]:
        """(env steps/s of the compiled scan, compile s) of rollout.evaluate on one round of n worlds (one
        call: each call compiles its own program, and its steps/s already excludes the compile)."""
        t0 = time.perf_counter()
        res = rollout.evaluate(
            env,
            policy,
            params,
            instruction_features=features,
            num_envs=n,
            episodes=n,
            max_steps=args.steps,
            progress=False,
        )
        total = time.perf_counter() - t0
        return float(res.steps_per_second), total - n * args.steps / res.steps_per_second

    # full: everything in one scan
    env = TabletopEnv(EnvConfig(suite="spatial", camera="agentview", image_size=(size, size)))
    table = model.instruction_table(env.instructions)
    full_sps, compile_s = timed_rollout(env, model.policy(), model.rollout_params, table)
    print(f"{stamp()} full: {full_sps:,.0f} env steps/s (compile {compile_s:.1f} s)")

    # physics alone: random actions, no camera
    phys_env = TabletopEnv(EnvConfig(suite="spatial"))
    phys_sps, _ = timed_rollout(phys_env, "random", None, None)
    print(f"{stamp()} physics alone: {phys_sps:,.0f} env steps/s")

    # renderer alone
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n), jnp.arange(n) % 10)
    cam = env.mj_model.camera("agentview").id
    draw = jax.jit(
        jax.vmap(lambda d, c: render.render(env, d, cam, (size, size), c, env.config.ray_caster)["rgb"])
    )
    frames = jax.block_until_ready(draw(states.data, states.info["geom_rgb"]))
    render_s = _median(
        lambda: jax.block_until_ready(draw(states.data, states.info["geom_rgb"])), args.repeats
    )
    print(f"{stamp()} render alone: {n / render_s:,.0f} frames/s")

    # encoder + head alone
    rows = jnp.asarray(table[np.arange(n) % 10])
    proprio = states.obs["proprio"]
    apply = jax.jit(model.apply)
    params = model.rollout_params
    obs = {"images": {model.config.camera: frames}, "proprio": proprio}
    jax.block_until_ready(apply(params, obs, rows))
    enc_s = _median(lambda: jax.block_until_ready(apply(params, obs, rows)), args.repeats)
    print(f"{stamp()} encoder + head alone: {n / enc_s:,.0f} frames/s")

    step_full = n / full_sps
    step_phys = n / phys_sps
    results["steps_per_second"] = full_sps
    results["breakdown"] = {
        "ms_per_step": {
            "full": 1e3 * step_full,
            "physics": 1e3 * step_phys,
            "render": 1e3 * render_s,
            "encoder_and_head": 1e3 * enc_s,
        },
        "steps_per_second_alone": {
            "physics": phys_sps,
            "render": n / render_s,
            "encoder_and_head": n / enc_s,
        },
        "share_of_parts": {
            k: v / (step_phys + render_s + enc_s)
            for k, v in (("physics", step_phys), ("render", render_s), ("encoder_and_head", enc_s))
        },
    }
    bound = max(results["breakdown"]["share_of_parts"], key=results["breakdown"]["share_of_parts"].get)
    results["bound_by"] = bound
    rounds = math.ceil(TASKS * EPISODES / n)
    suite_s = {s: rounds * limit * n / full_sps for s, limit in LIBERO_LIMITS.items()}
    results["projection"] = {
        "suites": 4,
        "tasks_per_suite": TASKS,
        "episodes_per_task": EPISODES,
        "episode_limits": LIBERO_LIMITS,
        "worlds_per_round": n,
        "rounds_per_suite": rounds,
        "env_steps": int(sum(rounds * n * limit for limit in LIBERO_LIMITS.values())),
        "seconds_per_suite": suite_s,
        "run_seconds": sum(suite_s.values()),
        "compile_seconds_each": compile_s,
        "total_seconds": sum(suite_s.values()) + 4 * compile_s,
    }
    p = results["projection"]
    print(
        f"{stamp()} projected full evaluation ({p['env_steps']:,} env steps): "
        f"{p['run_seconds'] / 60:.1f} min "
        f"running + {4 * compile_s / 60:.1f} min compiling = {p['total_seconds'] / 60:.1f} min; "
        f"bound by {bound} ({100 * results['breakdown']['share_of_parts'][bound]:.0f}% of the parts' time)"
    )
    print(json.dumps(results, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


def _median(fn, repeats: int) -> float:
    samples = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


if __name__ == "__main__":
    raise SystemExit(main())
