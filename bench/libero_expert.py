"""Success of the scripted expert on LIBERO's tasks, with random actions as the baseline in the same program.

One jitted program (vmap(reset) then lax.scan of vmap(step) over the suite's step limit) runs `--worlds`
worlds per round: per task, `--per-task` expert worlds and one random-action world. Rounds draw fresh
layouts from `--seed` on (held-out: the tests use other seeds). Each failure gets a reason: `grasp` (stuck
on a placement whose object never rose 3 cm; not for a pushed object), `finished` (the expert went through
its whole plan and a goal does not hold), or `<step kind> phase <p>` (the step limit came in that phase of
that plan step). Prints one JSON line per round and the table at the end.

    python bench/libero_expert.py --suite libero_spatial --rounds 5 --per-task 2
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--per-task", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--tasks", default="", help="comma-separated task ids (default: all)")
    ap.add_argument("--json", default="", help="write the table to this JSON file")
    args = ap.parse_args()

    from sedino_jax.sim import goals, libero_expert, libero_grasp, xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite=args.suite))
    tasks = [int(t) for t in args.tasks.split(",")] if args.tasks else list(range(env.num_tasks))
    task_ids = np.array([t for t in tasks for _ in range(args.per_task + 1)], np.int32)  # (W,)
    is_random = np.array([k == args.per_task for t in tasks for k in range(args.per_task + 1)])
    steps = int(env.tables.max_steps[0])
    n_steps = np.asarray(jnp.sum(env.tables.plan_kind != 0, axis=1))  # the expert's plan length per task
    plan_kind = np.asarray(env.tables.plan_kind)
    kind_name = {v: k for k, v in goals.KINDS.items()}
    # tasks whose first step pushes its object (wider than the fingers): it is never lifted
    pushed = np.asarray(libero_grasp.is_pushed(env.obj_half))[np.asarray(env.tables.plan_obj)[:, 0]]

    def episode(rng):
        keys = jax.random.split(rng, len(task_ids) + 1)
        states = jax.vmap(env.reset)(keys[1:], jnp.asarray(task_ids))
        es = jax.vmap(libero_expert.init)(states)
        obj = env.tables.plan_obj[jnp.asarray(task_ids), 0]
        z0 = jax.vmap(lambda s, o: s.data.xpos[jnp.asarray(env.obj_bodies)[o], 2])(states, obj)

        def body(carry, key):
            states, es, ever, lift = carry
            act, es2 = jax.vmap(lambda s, e: libero_expert.act(env, s, e))(states, es)
            rand = jax.random.uniform(key, act.shape, minval=-1.0, maxval=1.0)
            act = jnp.where(jnp.asarray(is_random)[:, None], rand, act)
            states = jax.vmap(env.step)(states, act)
            z = jax.vmap(lambda s, o: s.data.xpos[jnp.asarray(env.obj_bodies)[o], 2])(states, obj)
            return (states, es2, ever | states.info["success"], jnp.maximum(lift, z - z0)), None

        init = (states, es, jnp.zeros(len(task_ids), bool), jnp.zeros(len(task_ids)))
        (states, es, ever, lift), _ = jax.lax.scan(body, init, jax.random.split(keys[0], steps))
        return ever, lift, es.goal, es.phase

    run = xla.jit(episode)
    table = {t: {"expert": [0, 0], "random": [0, 0], "reasons": {}} for t in tasks}
    t0 = time.time()
    for r in range(args.rounds):
        ever, lift, step, phase = jax.device_get(run(jax.random.PRNGKey(args.seed + r)))
        for w, t in enumerate(task_ids):
            row = table[int(t)]["random" if is_random[w] else "expert"]
            row[0] += int(ever[w])
            row[1] += 1
            if not is_random[w] and not ever[w]:
                k = min(int(step[w]), plan_kind.shape[1] - 1)
                kind = kind_name.get(int(plan_kind[t, k]), "none")
                if step[w] >= n_steps[t]:
                    why = "finished"
                elif k == 0 and kind in ("on", "in") and lift[w] < 0.03 and not pushed[t]:
                    why = "grasp"
                else:
                    why = f"{kind} phase {int(phase[w])}"
                reasons = table[int(t)]["reasons"]
                reasons[why] = reasons.get(why, 0) + 1
        print(json.dumps({"round": r, "seconds": round(time.time() - t0, 1), "table": table}), flush=True)
    print(f"suite {args.suite}: expert / random successes per task (worlds: {args.per_task} expert + 1 "
          f"random per task per round, {args.rounds} rounds from seed {args.seed})")
    for t in tasks:
        row = table[t]
        print(t, f"{row['expert'][0]}/{row['expert'][1]}", f"{row['random'][0]}/{row['random'][1]}",
              row["reasons"], env.instructions[t])
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"suite": args.suite, "table": table, "instructions": list(env.instructions)}, f)


if __name__ == "__main__":
    main()
