"""Policies that learn: success of expert, random and learned policies per suite, and a learning curve.

    PYTHONPATH=. python3 bench/policy_learning.py --setting cpu --json OUT.json [--plot OUT.png]
    PYTHONPATH=. python3 bench/policy_learning.py --setting gpu --suites spatial --json OUT.json

Per suite: the scripted expert collects `demos` demonstrations per task (seeds 0, 1, ...; successful
episodes kept, as `sedino collect`), a `state` policy (PRIVILEGED: it reads every object's pose from the
simulator) is trained on them with `train.policy.train_policy`, and the expert, uniform random actions and
the trained policy run `episodes` held-out episodes per task (seeds from 10,000, disjoint from the
demonstrations'). The curve: `state` policies trained on the first K demonstrations per task of the first
suite. With `--image-policies` (the GPU setting), `cnn`, `dino` and `sedino` policies are trained on 2-camera
demonstrations and evaluated through `eval.policy.evaluate_policy`; dino/sedino use the towers installed
under $SEDINO_HOME, else small random towers.

On the CPU the expert, random and state policies of a suite share ONE compiled rollout program (a switch on
params["mode"]; the learned branch runs any state checkpoint of the same shapes), since an MJX program takes
minutes to compile on 2 cores. Reported per suite and policy: success with its 95% Wilson interval, mean
length, mean squared jerk, path length, per-task success, and how failed episodes failed
(`eval.policy.failure_modes`: grasp, carry, placement, drawer). Progress lines go to stderr as they come.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SETTINGS = {
    # the protocol on the 2-core CPU: 50 demonstrations and 20 held-out episodes per task, a smaller
    # head, curve 5/10/20/50; 12,000 steps (at 4,000 the same head solved 0.31 of spatial, at 12,000 0.81)
    "cpu": dict(
        suites=("spatial", "object", "goal"), demos=50, episodes=20, curve=(5, 10, 20, 50), steps=12000,
        batch_size=128, width=128, mlp_dim=256, num_envs=8, image_policies=False, image_size=64,
    ),
    # the protocol: 50 demonstrations and 50 held-out episodes per task, curve 5/10/20/50
    "gpu": dict(
        suites=("spatial", "object", "goal"), demos=50, episodes=50, curve=(5, 10, 20, 50), steps=8000,
        batch_size=256, width=256, mlp_dim=512, num_envs=250, image_policies=True, image_size=128,
        image_encoders=("cnn", "dino", "sedino"), cnn_width=1.0,
    ),
    # a quick check that the script runs (not a measurement)
    "smoke": dict(
        suites=("goal",), demos=2, episodes=1, curve=(), steps=60, batch_size=32, width=32, mlp_dim=32,
        num_envs=8, image_policies=False, image_size=32,
    ),
}  # fmt: skip
EXPERT, RANDOM, LEARNED = 0, 1, 2
# ACT's temporal ensemble of the last 8 chunks: on spatial (20 demonstrations per task, 12,000 steps) the
# state policy solved 0.99 of 100 held-out episodes with it and 0.81 executing each chunk's first action
EXECUTION = "ensemble"
HELD_OUT_SEED = 10_000


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class Switch:
    """Expert (mode 0), random actions (1) or a learned policy (2), chosen by params["mode"]: one compiled
    program for all three (the branches are ExpertPolicy's, RandomPolicy's and LearnedPolicy's acts)."""

    name, privileged = "switch", True

    def __init__(self, env, learned):
        from sedino_jax.sim.policy import ExpertPolicy, RandomPolicy

        self.expert, self.random, self.learned = ExpertPolicy(env), RandomPolicy(env.action_size), learned

    def init(self, rng, spec):
        return self.expert.init(rng, spec), self.random.init(rng, spec), self.learned.init(rng, spec)

    def act(self, params, state, obs, features, rng):
        import jax

        e, r, lrn = state

        def expert(_):
            a, s = self.expert.act(None, e, obs, features, rng)
            return a, (s, r, lrn)

        def random(_):
            a, s = self.random.act(None, r, obs, features, rng)
            return a, (e, s, lrn)

        def learned(_):
            a, s = self.learned.act(params["policy"], lrn, obs, features, rng)
            return a, (e, r, s)

        return jax.lax.switch(params["mode"], [expert, random, learned], None)


def run_episodes(program, env, worlds: int, params: dict, table: np.ndarray, seed: int, episodes: np.ndarray):
    """Episodes e (task e % 10, PRNGKey(seed + e)) through the compiled program in rounds of `worlds`."""
    import jax
    import jax.numpy as jnp

    parts, steps, seconds = [], 0, 0.0
    for start in range(0, len(episodes), worlds):
        ep = episodes[start : start + worlds]
        n = len(ep)
        ep = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + ep, jnp.int32))
        task_ids = jnp.asarray(ep % env.num_tasks, jnp.int32)
        t0 = time.perf_counter()
        out = jax.device_get(program(rngs, task_ids, params, jnp.asarray(table)[task_ids]))
        seconds += time.perf_counter() - t0
        steps += worlds * out["proprio"].shape[0]
        sw = {k: np.swapaxes(out[k], 0, 1)[:n] for k in ("proprio", "action", "state", "tcp")}
        sw.update({k: np.asarray(out[k])[:n] for k in ("success", "length", "initial_state", "final_state")})
        sw["episode"], sw["task_id"] = ep[:n], np.asarray(task_ids)[:n]
        parts.append(sw)
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    cat["steps_per_second"] = steps / seconds if seconds else 0.0
    return cat


def summarise(env, res: dict, seed: int, name: str, model=None) -> dict:
    """The results dict of `sedino eval policy` for one suite from run_episodes' arrays."""
    from eval.policy_results import failure_modes, finish_results, mean_paths
    from sedino_jax.policies import metrics

    records = metrics.episode_records(
        env.config.suite, res["task_id"], seed + res["episode"], res["success"], res["length"], res["tcp"],
        env.instructions, env.config.ctrl_dt,
    )  # fmt: skip
    modes = failure_modes(env, res["task_id"], res["success"], res["initial_state"], res["final_state"])
    for row, mode in zip(records, modes, strict=True):
        row["failure"] = mode
    paths = {env.config.suite: mean_paths(res["task_id"], res["tcp"], res["length"])}
    out = finish_results(records, paths, 0, 0.0, name, {"steps_per_second": res["steps_per_second"]}, model)
    out.pop("episode_results")
    return out


def write_demos(path: Path, env, res: dict, per_task: int | None = None) -> int:
    """The successful episodes (at most `per_task` of each task, in episode order) as a demo folder."""
    from sedino_jax.policies.data import EpisodeWriter

    writer = EpisodeWriter(path, [], 0, env.config.ctrl_dt, overwrite=True)
    kept: dict[int, int] = {}
    for i in np.argsort(res["episode"]):
        t = int(res["task_id"][i])
        if not res["success"][i] or (per_task is not None and kept.get(t, 0) >= per_task):
            continue
        kept[t] = kept.get(t, 0) + 1
        n = int(res["length"][i])
        steps = {k: res[k][i, :n].astype(np.float32) for k in ("proprio", "action", "state")}
        writer.add(steps, suite=env.config.suite, task_id=t, instruction=env.instructions[t],
                   seed=int(res["episode"][i]), success=True)  # fmt: skip
    writer.close(collected=int(len(res["success"])), kept=int(sum(kept.values())))
    return int(sum(kept.values()))


def train_state(demos: Path, out: Path, clip: str, towers, s: dict, seed: int = 0):
    from sedino_jax.policies.model import PolicyModel
    from train.policy import PolicyTrainConfig, train_policy

    cfg = PolicyTrainConfig(
        demos=str(demos), out=str(out), encoder="state", clip=clip, steps=s["steps"],
        batch_size=s["batch_size"], lr=1e-3, width=s["width"], mlp_dim=s["mlp_dim"], horizon=8,
        execution=s.get("execution", EXECUTION), save_every=s["steps"], val_fraction=0.1, ema=0.999,
        seed=seed,
    )  # fmt: skip
    t0 = time.perf_counter()
    report = train_policy(cfg, towers=towers, progress=False)
    return PolicyModel.load(out, towers=towers), time.perf_counter() - t0, report


def suite_run(suite: str, s: dict, work: Path, clip: str, towers, curve: bool) -> dict:
    """Collect, train state, evaluate expert / random / state (and the curve) on one suite."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(work / "jax-cache"))
    from sedino_jax.policies.head import init_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig
    from sedino_jax.sim import rollout, xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.episode import episode_fn

    env = TabletopEnv(EnvConfig(suite=suite))
    config = PolicyConfig(encoder="state", horizon=8, width=s["width"], mlp_dim=s["mlp_dim"],
                          pool="attention", execution=s.get("execution", EXECUTION),
                          text_dim=towers.text_dim)  # fmt: skip
    untrained = PolicyModel(config, init_params(config, 0), towers)
    worlds, _, _ = rollout.plan_rounds(s["num_envs"], s["episodes"] * env.num_tasks, jax.default_backend())
    budget = int(np.asarray(env.tables.max_steps).max())
    program = xla.jit(episode_fn(env, Switch(env, untrained.policy(env)), budget, demos=True))
    table = untrained.instruction_table(env.instructions)
    out: dict = {"suite": suite, "timings": {}}

    def params(mode, model=untrained):
        return {"mode": np.int32(mode), "policy": model.rollout_params}

    t0 = time.perf_counter()
    demo_res = run_episodes(program, env, worlds, params(EXPERT), table, 0, np.arange(s["demos"] * 10))
    out["timings"]["collect_s (incl. compile)"] = time.perf_counter() - t0
    out["demos_kept"] = write_demos(work / f"{suite}-demos", env, demo_res)
    log(f"{suite}: {out['demos_kept']} of {s['demos'] * 10} expert demonstrations kept ({out['timings']})")
    held_out = np.arange(s["episodes"] * env.num_tasks)
    results = {}
    for name, mode in (("expert", EXPERT), ("random", RANDOM)):
        t0 = time.perf_counter()
        res = run_episodes(program, env, worlds, params(mode), table, HELD_OUT_SEED, held_out)
        results[name] = summarise(env, res, HELD_OUT_SEED, name)
        out["timings"][f"eval_{name}_s"] = time.perf_counter() - t0
        log(f"{suite}/{name}: {results[name]['suites'][suite]['success_rate']:.3f}")
    model, train_s, report = train_state(work / f"{suite}-demos", work / f"{suite}-state", clip, towers, s)
    out["timings"]["train_state_s"] = train_s
    out["train"] = {k: report[k] for k in ("steps", "final_loss", "best_val_loss", "demos_per_task")}
    t0 = time.perf_counter()
    res = run_episodes(program, env, worlds, params(LEARNED, model), table, HELD_OUT_SEED, held_out)
    results["state"] = summarise(env, res, HELD_OUT_SEED, "state", model)
    out["timings"]["eval_state_s"] = time.perf_counter() - t0
    log(f"{suite}/state: {results['state']['suites'][suite]['success_rate']:.3f} ({out['timings']})")
    out["results"] = results
    if curve:
        out["curve"] = {}
        for k in s["curve"]:
            if k >= s["demos"]:
                out["curve"][str(k)] = _point(results["state"], suite, model.config.demos_per_task)
                continue
            folder = work / f"{suite}-demos-{k}"
            write_demos(folder, env, demo_res, per_task=k)
            m, _, _ = train_state(folder, work / f"{suite}-state-{k}", clip, towers, s)
            res = run_episodes(program, env, worlds, params(LEARNED, m), table, HELD_OUT_SEED, held_out)
            out["curve"][str(k)] = _point(summarise(env, res, HELD_OUT_SEED, "state", m), suite,
                                          m.config.demos_per_task)  # fmt: skip
            log(f"{suite}/state curve {k}: {out['curve'][str(k)]}")
    return out


def _point(result: dict, suite: str, trained: int) -> dict:
    b = result["suites"][suite]
    return {"success_rate": b["success_rate"], "ci95": b["ci95"], "trained_demos_per_task": trained}


def image_policies(suite: str, s: dict, work: Path, weights: dict) -> dict:
    """cnn, dino and sedino policies (s["image_encoders"]) on 2-camera image demonstrations (the GPU
    setting); the cnn at s["cnn_width"] times ResNet-18's channels."""
    from eval.policy import evaluate_policy
    from sedino_jax.policies.collect import collect
    from sedino_jax.policies.model import PolicyModel
    from train.policy import PolicyTrainConfig, train_policy

    demos, steps = work / f"{suite}-images", s.get("image_steps", s["steps"])
    collect(demos, suite=suite, episodes_per_task=s["demos"], cameras=("agentview", "wrist"),
            image_size=s["image_size"], num_envs=s["num_envs"], overwrite=True, progress=False)  # fmt: skip
    out = {}
    for encoder in s.get("image_encoders", ("cnn", "dino", "sedino")):
        try:
            cfg = PolicyTrainConfig(
                demos=str(demos), out=str(work / f"{suite}-{encoder}"), encoder=encoder, clip=weights["clip"],
                dinov2=weights["dinov2"], aligner=weights.get("aligner"), steps=steps,
                batch_size=s["batch_size"], width=s["width"], mlp_dim=s["mlp_dim"], save_every=steps,
                val_fraction=0.1, execution=s.get("execution", EXECUTION), tower_size=112,
                cameras=("agentview", "wrist") if encoder == "cnn" else (),
                encoder_options={"width": s.get("cnn_width", 1.0)} if encoder == "cnn" else {},
            )  # fmt: skip
            train_policy(cfg, progress=False)
            model = PolicyModel.load(cfg.out)
            res = evaluate_policy(
                model, suite, episodes=s["episodes"], num_envs=s["num_envs"], progress=False
            )
            res.pop("episode_results", None)
            out[encoder] = res
            log(f"{suite}/{encoder}: {res['suites'][suite]['success_rate']:.3f}")
        except Exception as error:  # noqa: BLE001 (a policy that cannot run is a row saying why)
            out[encoder] = {"error": f"{type(error).__name__}: {error}"}
            log(f"{suite}/{encoder}: {out[encoder]['error']}")
    return out


def plot_curve(curve: dict, suite: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = sorted(curve, key=int)
    y = [curve[k]["success_rate"] for k in ks]
    lo = [curve[k]["success_rate"] - curve[k]["ci95"][0] for k in ks]
    hi = [curve[k]["ci95"][1] - curve[k]["success_rate"] for k in ks]
    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    ax.errorbar([int(k) for k in ks], y, yerr=[lo, hi], marker="o", capsize=3, label="state (privileged)")
    ax.set_xscale("log")
    ax.minorticks_off()  # the log axis' minor labels (3x10^1, ...) would overprint the demonstration counts
    ax.set_xticks([int(k) for k in ks], ks)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("demonstrations per task (collected)")
    ax.set_ylabel("success (95% Wilson CI)")
    ax.set_title(f"{suite}: success vs demonstrations")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--setting", choices=tuple(SETTINGS), default="cpu")
    p.add_argument("--gpu", action="store_const", const="gpu", dest="setting", help="= --setting gpu")
    p.add_argument("--smoke", action="store_const", const="smoke", dest="setting", help="= --setting smoke")
    p.add_argument("--suites", help="comma-separated (default: the setting's)")
    p.add_argument("--demos", type=int, help="demonstrations per task (default: the setting's)")
    p.add_argument("--episodes", type=int, help="held-out episodes per task (default: the setting's)")
    p.add_argument("--steps", type=int, help="training steps of the state policy")
    p.add_argument("--no-curve", action="store_true")
    p.add_argument("--execution", choices=("ensemble", "first"), help=f"how chunks run (default {EXECUTION})")
    p.add_argument("--image-steps", type=int, help="training steps of the image policies (default: --steps)")
    p.add_argument("--image-size", type=int, help="frame side of the image demonstrations")
    p.add_argument("--image-encoders", help="comma-separated, of cnn,dino,sedino (default: all three)")
    p.add_argument("--cnn-width", type=float, help="the cnn's channels as a multiple of ResNet-18's")
    p.add_argument("--images-only", action="store_true", help="only the image policies (cnn, dino, sedino)")
    p.add_argument("--image-policies", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--work", help="folder for demonstrations and runs (default: a temporary one)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--plot", help="the learning curve PNG")
    args = p.parse_args()
    s = dict(SETTINGS[args.setting])
    overrides = ("demos", "episodes", "steps", "image_policies", "image_size", "cnn_width", "image_steps")
    for key in (*overrides, "execution"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    if args.suites:
        s["suites"] = tuple(args.suites.split(","))
    if args.image_encoders:
        s["image_encoders"] = tuple(args.image_encoders.split(","))
    if args.episodes is not None and args.episodes < 20:
        log("note: fewer than 20 held-out episodes per task is below the protocol")

    from sedino_jax.home import default_checkpoint
    from sedino_jax.policies.features import load_towers

    dinov2, clip = default_checkpoint("dinov2"), default_checkpoint("clip")
    towers_kind = "installed"
    if not (dinov2 and clip):
        from sedino_jax.demo.inputs import random_towers

        dinov2, clip = random_towers()
        towers_kind = "random (tiny)"
    towers = load_towers("none", clip=clip)
    work = Path(args.work or tempfile.mkdtemp(prefix="policy-learning-"))
    work.mkdir(parents=True, exist_ok=True)
    import jax

    report = {"setting": args.setting, "config": s, "towers": towers_kind, "device": str(jax.devices()[0]),
              "date": time.strftime("%Y-%m-%d"), "suites": {}}  # fmt: skip
    t_all = time.perf_counter()
    for i, suite in enumerate(s["suites"]):
        if args.images_only:
            block = {"suite": suite, "results": {}}
        else:
            block = suite_run(suite, s, work, clip, towers, curve=(i == 0 and not args.no_curve))
        if s["image_policies"] or args.images_only:
            weights = {"clip": clip, "dinov2": dinov2, "aligner": default_checkpoint("aligner")}
            block["results"].update(image_policies(suite, s, work, weights))
        report["suites"][suite] = block
        if args.json:  # after every suite, so a run cut off by its time limit keeps what it finished
            report["seconds"] = time.perf_counter() - t_all
            Path(args.json).write_text(json.dumps(report, indent=1, default=float) + "\n")
    for suite, block in report["suites"].items():
        for name, res in block["results"].items():
            if "error" in res:
                print(f"{suite:8s} {name:7s} error: {res['error']}")
                continue
            b = res["suites"][suite]
            fails = {}
            for row in b["per_task"].values():
                for m, c in row.get("failures", {}).items():
                    fails[m] = fails.get(m, 0) + c
            print(f"{suite:8s} {name:7s} {b['success_rate']:.3f} [{b['ci95'][0]:.3f}, {b['ci95'][1]:.3f}] "
                  f"n={b['episodes']} len {b['mean_length']:.1f} jerk {b['jerk'] or math.nan:.1f} "
                  f"failures {fails}")  # fmt: skip
    first = s["suites"][0]
    if args.plot and "curve" in report["suites"][first]:
        plot_curve(report["suites"][first]["curve"], first, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
