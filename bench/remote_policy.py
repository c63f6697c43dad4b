"""A policy over openpi's websocket protocol against the same policy in process: round-trip ms per step
and env steps/s of N worlds in lockstep (jitted vmapped env step + render, host loop), for N = 1, 8, 64.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/remote_policy.py --json /tmp/remote_policy.json   # GPU
    PYTHONPATH=. python3 bench/remote_policy.py --smoke                                             # CPU

Random weights (timing does not depend on them): a "dino" policy (DINOv2-B/14-reg + CLIP B/16 text; tiny
towers with --smoke) reading agentview at --size. Per N, each after an untimed warm-up of the same shapes:
  in-process   `eval.policy.evaluate_host` with the jitted `PolicyModel.sample_actions` called on the host
               loop's observations (the chunk's first action: what the server computes, without the wire)
  remote       `eval.remote.evaluate_remote` against `sedino serve policy`'s server on 127.0.0.1 in this
               process (a thread): one batched request per step
  remote-each  the same, one request per world over N concurrent connections (`--remote-batch 1`)
Round trip = the client's wall time per step from sending the requests to holding the decoded replies
(packing, loopback, the server's decode + jitted call + encode). On the CPU the env runs at most 8 worlds
at once (`sim.rollout.CPU_MAX_WORLDS`), so N = 64 is 8 rounds of 8.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny towers, 28x28, few steps (CPU)")
    parser.add_argument("--worlds", default="1,8,64", help="comma-separated world counts (default 1,8,64)")
    parser.add_argument("--steps", type=int, default=20, help="steps per episode (default 20)")
    parser.add_argument("--size", type=int, default=224, help="rendered and encoder image side")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)

    import jax
    import numpy as np

    from eval.policy import evaluate_host
    from eval.remote import evaluate_remote
    from sedino_jax.policies.features import Towers
    from sedino_jax.policies.head import init_head_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig
    from sedino_jax.policies.server import PolicyServer, ServedPolicy, warm_up
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.towers.clip import ClipModel, init_params
    from sedino_jax.towers.dinov2 import Dinov2Model

    if args.smoke:
        args.size, args.steps = 28, min(args.steps, 6)
    from benchutil import tower_configs

    dino_config, clip_config = tower_configs(args.smoke, width=32)
    device = jax.devices()[0]
    dinov2 = Dinov2Model.random(dino_config, seed=0)
    clip = ClipModel(config=clip_config, params=init_params(clip_config, 1))
    size = args.size
    towers = Towers("dino", clip=clip, dinov2=dinov2, tower_size=size, grid=4)
    config = PolicyConfig(encoder="dino", image_size=size, tower_size=size, grid=4, dim=towers.dim,
                          text_dim=towers.text_dim)
    model = PolicyModel(config, init_head_params(config, 0), towers)
    env = TabletopEnv(EnvConfig(suite="goal", camera="agentview", image_size=(size, size)))
    served = ServedPolicy(model, "policy-dino")
    server = PolicyServer(served, "127.0.0.1", 0).start()
    worlds = [int(w) for w in args.worlds.split(",") if w.strip()]
    results: dict = {"device": device.device_kind, "platform": device.platform, "size": size,
                     "steps": args.steps, "smoke": args.smoke, "rows": []}
    print(f"device: {device.device_kind} ({device.platform}); dino policy, {size}x{size}, {args.steps} steps")
    try:
        for n in worlds:
            ids = list(range(n))
            common = dict(env=env, episode_ids=ids, num_envs=n, seed=0, max_steps=args.steps, progress=False)
            warm_up(served, tuple(sorted({1, min(n, 8) if device.platform == "cpu" else n})))
            row = {"worlds": n}
            def in_process(obs: dict, instructions: list) -> np.ndarray:
                chunks = model.sample_actions({"rgb": obs["rgb"], "proprio": obs["proprio"]}, instructions)
                return np.asarray(chunks)[:, 0]  # (N, 5)

            def run(name: str, kw: dict) -> dict:
                if name == "in-process":
                    return evaluate_host(in_process, **kw)
                return evaluate_remote(server.uri, remote_batch=int(name == "remote-each"), **kw)

            for name in ("in-process", "remote", "remote-each"):
                run(name, dict(common, max_steps=2))  # warm-up: compiles and connections
                t0 = time.perf_counter()
                out = run(name, common)
                wall = time.perf_counter() - t0
                row[name] = {"steps_per_second": out["steps_per_second"], "wall_s": wall,
                             "round_trip_ms_per_step": out.get("round_trip_ms_per_step")}
                rt = out.get("round_trip_ms_per_step")
                print(f"{n:3d} worlds  {name:12s} {out['steps_per_second']:9.1f} env steps/s"
                      + (f"   round trip {rt:7.2f} ms/step" if rt is not None else ""), flush=True)
            results["rows"].append(row)
    finally:
        server.stop()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
