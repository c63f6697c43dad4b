"""Stage 4 of the demo: the scripted expert collects demonstrations, a SeDINO policy and a `state` policy
(PRIVILEGED: it reads the simulator's object poses) are cloned from them, and the expert, both cloned policies
and uniform random actions run the same held-out episodes of every task, all through one compiled rollout
program (`SwitchPolicy`). The state policy shows that the chain learns where random-weight towers cannot
see."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from sedino_jax.demo.inputs import HELD_OUT_EPISODE_SEED, Settings


class SwitchPolicy:
    """The scripted expert (params["mode"] 0), the cloned SeDINO policy (1), uniform random actions (2) or
    the cloned state policy (3), so one compiled rollout program collects the demonstrations and evaluates
    all four. The branches are `ExpertPolicy`'s, `LearnedPolicy`'s and `RandomPolicy`'s acts; a learned
    branch runs with params["policy"] (params["state"]), a `PolicyModel`'s rollout_params (its head, towers
    and normalisation), so the branch compiled with an untrained model runs the cloned one. The SeDINO
    policy sees only the camera and proprioception; the state policy also the env State."""

    name = "switch"
    privileged = True

    def __init__(self, env, learned, state_policy):
        from sedino_jax.sim.policy import ExpertPolicy, RandomPolicy

        self.expert, self.random, self.learned = ExpertPolicy(env), RandomPolicy(env.action_size), learned
        self.state_policy = state_policy

    def init(self, rng, obs_spec):
        return (
            self.expert.init(rng, obs_spec),
            self.learned.init(rng, obs_spec),
            self.random.init(rng, obs_spec),
            self.state_policy.init(rng, obs_spec),
        )

    def act(self, params, state, obs, features, rng):
        import jax

        expert_state, learned_state, random_state, state_state = state

        def expert(_):
            action, s = self.expert.act(None, expert_state, obs, features, rng)
            return action, (s, learned_state, random_state, state_state)

        def learned(_):
            seen = {k: v for k, v in obs.items() if k in ("rgb", "proprio")}
            action, s = self.learned.act(params["policy"], learned_state, seen, features, rng)
            return action, (expert_state, s, random_state, state_state)

        def random(_):
            action, s = self.random.act(None, random_state, obs, features, rng)
            return action, (expert_state, learned_state, s, state_state)

        def privileged(_):
            action, s = self.state_policy.act(params["state"], state_state, obs, features, rng)
            return action, (expert_state, learned_state, random_state, s)

        return jax.lax.switch(params["mode"], [expert, learned, random, privileged], None)


MODES = {"expert": 0, "cloned": 1, "random": 2, "state": 3}
POLICIES = ("expert", "cloned", "state", "random")  # the order of the summary, tables and figures
# the state policy's head: attention over the 10 object tokens, 8-step chunks run as ACT's temporal ensemble
# (bench/policy_learning.py's)
STATE_HEAD = dict(encoder="state", horizon=8, width=128, mlp_dim=256, pool="attention", execution="ensemble")


def run_episodes(program, env, params, table, episodes, seed: int, worlds: int) -> dict:
    """Episodes e (task e % tasks, PRNGKey(seed + e), as rollout.evaluate numbers them) in rounds of
    `worlds` through the compiled program; the last round is padded with copies. Per-episode numpy arrays."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    parts: list[dict] = []
    for r in range(0, len(episodes), worlds):
        ep = np.asarray(episodes[r : r + worlds])
        n = len(ep)
        padded = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + padded, jnp.int32))
        task_ids = jnp.asarray(padded % env.num_tasks, jnp.int32)
        out = jax.device_get(program(rngs, task_ids, params, jnp.asarray(table)[task_ids]))
        parts.append(
            {
                "episode": ep,
                "task_id": np.asarray(task_ids)[:n],
                "seed": (seed + ep).astype(np.int64),
                "success": np.asarray(out["success"])[:n].astype(bool),
                "length": np.asarray(out["length"])[:n],
                "tcp": np.swapaxes(out["tcp"], 0, 1)[:n],
                "proprio": np.swapaxes(out["proprio"], 0, 1)[:n],
                "action": np.swapaxes(out["action"], 0, 1)[:n],
                "image": np.swapaxes(out["image_agentview"], 0, 1)[:n],
                "state": np.swapaxes(out["state"], 0, 1)[:n],
            }
        )
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def worlds_per_round(num_envs: int, backend: str) -> int:
    """Worlds per compiled round: at most --num-envs (and rollout.CPU_MAX_WORLDS on the CPU), and a divisor
    of 10 where possible, so that rounds of every task's episodes are not padded."""
    from sedino_jax.sim.rollout import CPU_MAX_WORLDS

    cap = min(num_envs, CPU_MAX_WORLDS) if backend == "cpu" else num_envs
    if cap >= 10:
        return cap - cap % 10
    return max(d for d in (1, 2, 5) if d <= cap)


@dataclasses.dataclass
class _Rollouts:
    """The compiled rollout program of the three policies and what it runs on."""

    env: Any  # TabletopEnv, agentview at `size`
    towers: Any  # policies.features.Towers (frozen, SeDINO)
    head: dict  # the policy head's settings, shared by the model and the trainer
    untrained: Any  # PolicyModel with the seed's initial head
    state_towers: Any  # text-only towers of the state policy (the same CLIP and instruction rows)
    untrained_state: Any  # the state PolicyModel before training
    program: Any  # jitted (rngs, task_ids, params, instruction features) -> episode arrays
    table: Any  # (tasks, F) instruction features
    num_steps: int
    worlds: int  # per compiled round
    size: int


def stage_policies(
    args, settings: Settings, out: Path, dino, clip, phi, summary: dict, figures: dict, random_label: bool
) -> None:
    """Expert demonstrations -> behaviour cloning of a SeDINO policy -> expert, cloned and random on the same
    held-out episodes of every task, all through one compiled rollout program."""
    rollouts = _rollout_program(args, settings, dino, clip, phi)
    demonstrations, demos = _collect(args, settings, out, rollouts)
    bc, trained = _clone_policy("SeDINO policy", "policy", rollouts.head, rollouts.towers,
                                steps=settings.bc_steps, batch_size=64, warmup=20, seed=args.seed, out=out)
    state_bc, state_trained = _clone_policy("state policy (privileged)", "policy_state", STATE_HEAD,
                                            rollouts.state_towers, steps=settings.state_steps, batch_size=128,
                                            warmup=50, seed=args.seed, out=out)
    results, runs = _evaluate(args, settings, rollouts, trained, state_trained)
    summary["policy"] = {
        **results,
        "demonstrations": demonstrations,
        "training": {
            k: bc[k]
            for k in ("steps", "first_loss", "final_loss", "seconds", "demo_steps", "episodes", "checkpoint")
        },
        "state_training": {
            k: state_bc[k] for k in ("steps", "first_loss", "final_loss", "seconds", "episodes", "checkpoint")
        },
        "encoder": "sedino",
        "image_size": rollouts.size,
        "episode_steps": rollouts.num_steps,
        "worlds_per_round": rollouts.worlds,
        "held_out_seed": HELD_OUT_EPISODE_SEED,
        "episodes_per_task": settings.eval_per_task,
        "max_steps": settings.max_steps,
    }
    from sedino_jax.demo import figures as figs

    figures["success"] = figs.success_bars(results, random_label)
    figures["bc_loss"] = figs.bc_curve(out / "policy" / "losses.jsonl", random_label)
    gif = figs.rollout_gif({name: runs[name] for name in POLICIES}, random_label)
    (out / "rollout.gif").write_bytes(gif)
    figures["rollout_gif"] = gif


def _rollout_program(args, settings: Settings, dino, clip, phi) -> _Rollouts:
    """The agentview env, the frozen SeDINO towers, an untrained policy and one compiled rollout program
    that runs the expert, a policy head or random actions (collecting demonstrations on the way)."""
    import jax
    import numpy as np

    from sedino_jax.policies.features import Towers
    from sedino_jax.policies.head import init_head_params, init_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig
    from sedino_jax.sim import xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.episode import episode_fn

    s = settings.policy_image
    env = TabletopEnv(EnvConfig(suite=args.suite, camera="agentview", image_size=(s, s)))
    towers = Towers("sedino", clip=clip, dinov2=dino, aligner=phi, tower_size=s, grid=2)
    head = dict(
        encoder="sedino", horizon=4, width=64, mlp_dim=128, grid=2, tower_size=s, execution="ensemble"
    )
    config = PolicyConfig(
        **head, image_size=s, max_tags=towers.max_tags, dim=towers.dim, text_dim=towers.text_dim
    )
    untrained = PolicyModel(config, init_head_params(config, args.seed), towers)
    state_towers = Towers("none", clip=clip, max_tags=towers.max_tags)  # the same packed instruction rows
    # as many state tokens as the env's scene has (10 on the hand-written suites; a LIBERO scene's own
    # count), so that the cloned state policy's params fit the compiled program
    from sedino_jax.sim.privileged import STATE_FIELDS, state_tokens

    tokens = jax.eval_shape(lambda: state_tokens(env, env.reset(jax.random.PRNGKey(0), 0))).shape[0]
    state_config = PolicyConfig(**STATE_HEAD, text_dim=towers.text_dim, max_tags=towers.max_tags,
                                state_mean=(0.0,) * (tokens * STATE_FIELDS),
                                state_std=(1.0,) * (tokens * STATE_FIELDS))
    untrained_state = PolicyModel(state_config, init_params(state_config, args.seed), state_towers)
    limits = np.asarray(env.tables.max_steps)
    num_steps = int(limits.max() if settings.max_steps is None else min(limits.max(), settings.max_steps))
    worlds = worlds_per_round(args.num_envs, jax.default_backend())
    program = xla.jit(
        episode_fn(
            env,
            SwitchPolicy(env, untrained.policy(env), untrained_state.policy(env)),
            num_steps,
            demos=True,
            cameras=("agentview",),
            image_size=(s, s),
            max_steps=settings.max_steps,
        )
    )
    table = towers.instruction_table(env.instructions)  # (tasks, F)
    return _Rollouts(
        env, towers, head, untrained, state_towers, untrained_state, program, table, num_steps, worlds, s
    )


def _collect(args, settings: Settings, out: Path, r: _Rollouts) -> tuple[dict, dict]:
    """The expert's demonstrations (episode e of the seed, as sedino collect numbers them); the successful
    ones written to OUT/demos. Returns the summary's block and the episodes."""
    import jax.numpy as jnp
    import numpy as np

    from sedino_jax.policies.data import EpisodeWriter

    env, s = r.env, r.size
    demo_ids = np.arange(settings.demos_per_task * env.num_tasks)
    print(
        f"[4/4] policies: the expert collects {len(demo_ids)} demonstrations ({settings.demos_per_task} per "
        f"task, {r.num_steps}-step budget, {r.worlds} worlds per round, agentview {s}x{s}); compiling the "
        "rollout program"
    )
    t0 = time.perf_counter()
    params = {
        "mode": jnp.int32(MODES["expert"]),
        "policy": r.untrained.rollout_params,
        "state": r.untrained_state.rollout_params,
    }
    demos = run_episodes(r.program, env, params, r.table, demo_ids, args.seed, r.worlds)
    collect_seconds = time.perf_counter() - t0
    writer = EpisodeWriter(out / "demos", ["agentview"], s, env.config.ctrl_dt, shard_steps=2000)
    for i in np.flatnonzero(demos["success"]):
        n = int(demos["length"][i])
        t = int(demos["task_id"][i])
        writer.add(
            {
                "proprio": demos["proprio"][i, :n],
                "action": demos["action"][i, :n],
                "image_agentview": demos["image"][i, :n],
                "state": demos["state"][i, :n],
            },
            suite=args.suite,
            task_id=t,
            instruction=env.instructions[t],
            seed=int(demos["seed"][i]),
            success=True,
        )
    kept = int(demos["success"].sum())
    writer.close(
        suite=args.suite, collected=len(demo_ids), kept=kept, failed=len(demo_ids) - kept, seed=args.seed
    )
    print(
        f"      kept {kept} of {len(demo_ids)} expert runs ({time.perf_counter() - t0:.0f} s incl. compile)"
    )
    if kept == 0:
        from sedino_jax.errors import SedinoError

        raise SedinoError("the expert solved none of the demonstration episodes; nothing to clone")
    block = {
        "collected": len(demo_ids),
        "kept": kept,
        "per_task": settings.demos_per_task,
        "seed": args.seed,
        "seconds": round(collect_seconds, 1),
        "folder": "demos",
        "steps": int(sum(int(demos["length"][i]) for i in np.flatnonzero(demos["success"]))),
    }
    return block, demos


def _clone_policy(label: str, run: str, head: dict, towers: Any, *, steps: int, batch_size: int, warmup: int,
                  seed: int, out: Path) -> tuple[dict, Any]:
    """Behaviour cloning (train.policy.train_policy) on the demonstrations in out/demos into out/<run>;
    its report and the trained model."""
    from sedino_jax.policies.model import PolicyModel
    from train.policy import PolicyTrainConfig, train_policy

    t0 = time.perf_counter()
    bc = train_policy(
        PolicyTrainConfig(demos=str(out / "demos"), out=str(out / run), steps=steps, batch_size=batch_size,
                          lr=1e-3, warmup=warmup, save_every=steps, seed=seed, **head),
        towers=towers,
        progress=True,
    )
    trained = PolicyModel.load(out / run, towers=towers)
    print(
        f"      cloned a {label}: BC loss {bc['first_loss']:.4f} -> {bc['final_loss']:.4f} in "
        f"{bc['steps']} steps ({time.perf_counter() - t0:.0f} s)"
    )
    return bc, trained


def _evaluate(
    args, settings: Settings, r: _Rollouts, trained, state_trained
) -> tuple[dict[str, dict], dict[str, dict]]:
    """The same held-out episodes for the expert, the cloned policies and random actions: per policy the
    summary's block (success, Wilson interval, per task, per episode) and the episodes' arrays."""
    import jax.numpy as jnp
    import numpy as np

    from sedino_jax.policies import metrics

    env = r.env
    eval_ids = np.arange(settings.eval_per_task * env.num_tasks)
    cloned_params = {
        "mode": jnp.int32(MODES["cloned"]),
        "policy": trained.rollout_params,
        "state": state_trained.rollout_params,
    }
    results: dict[str, dict] = {}
    runs: dict[str, dict] = {}
    for name in POLICIES:
        t0 = time.perf_counter()
        p = dict(cloned_params, mode=jnp.int32(MODES[name]))
        run = run_episodes(r.program, env, p, r.table, eval_ids, HELD_OUT_EPISODE_SEED, r.worlds)
        records = metrics.episode_records(
            args.suite,
            run["task_id"],
            run["seed"],
            run["success"],
            run["length"],
            run["tcp"],
            env.instructions,
            env.config.ctrl_dt,
        )
        block = metrics.summarise(records)[args.suite]
        block["seconds"] = round(time.perf_counter() - t0, 1)
        block["privileged"] = name in ("expert", "state")  # they read the simulator's state
        block["episode_results"] = [
            {k: rec[k] for k in ("task_id", "seed", "success", "length")} for rec in records
        ]
        results[name], runs[name] = block, run
        lo, hi = block["ci95"]
        print(
            f"      {name:7s} success {block['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] over "
            f"{block['episodes']} held-out episodes ({block['seconds']:.0f} s)"
        )
    return results, runs
