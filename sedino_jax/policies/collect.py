"""Expert demonstrations in parallel worlds -> the episode format of `data.py` (`sedino collect`).

Per suite, episode e runs task e % 10 from PRNGKey(seed + e), as `sim.rollout.evaluate` numbers them, in
rounds of `num_envs` worlds through one compiled `episode.episode_fn` (the scripted expert, with per-step
camera images rendered inside the scan). Successful episodes are written; failures are only counted.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.log import get_logger
from sedino_jax.policies.data import EpisodeWriter, claim_demos_dir
from sedino_jax.sim import libero, tasks

log = get_logger(__name__)

# LIBERO suites whose tasks the scripted expert solves (sim/libero_expert.py; bench/RESULTS.md has its table)
LIBERO_EXPERT_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
# BDDL goal predicates the LIBERO expert scripts: a task whose goals are all of these kinds is covered,
# except an Open of a door (the microwave), which it does not script
SCRIPTED_GOAL_KINDS = ("on", "in", "open", "close", "turnon", "turnoff")
UNSCRIPTED_OPEN = ("microwave",)  # fixture categories whose Open the expert does not script
# every suite a command's --suite takes; those the expert runs on are `EXPERT_SUITES` (`check_expert`)
SUITE_CHOICES = (*tasks.SUITES, *libero.LIBERO_SUITES, "all")
EXPERT_SUITES = (*tasks.SUITES, *LIBERO_EXPERT_SUITES)


def suites_of(suite: str) -> tuple[str, ...]:
    """The suites `suite` names: itself, or the hand-written four for "all"."""
    if suite == "all":
        return tasks.SUITES
    if suite not in tasks.SUITES + libero.LIBERO_SUITES:
        raise SedinoError(f"unknown suite {suite!r}; expected one of {', '.join(SUITE_CHOICES)}")
    return (suite,)


def check_expert(suite: str) -> tuple[str, ...]:
    """`suites_of(suite)`, refused with the suites the scripted expert covers when it names another."""
    names = suites_of(suite)
    for name in names:
        if name not in EXPERT_SUITES:
            raise SedinoError(
                f"the scripted expert does not cover {name!r}; it covers {', '.join(EXPERT_SUITES)} "
                f"(`sedino env coverage --suite {name}` lists which of its tasks it scripts)"
            )
    return names


def expert_coverage(suite: str) -> list[dict]:
    """Per task of a LIBERO suite: its instruction, its goals' predicate kinds, and whether the expert
    scripts every one of them ("scripted", by SCRIPTED_GOAL_KINDS and UNSCRIPTED_OPEN)."""
    rows = []
    for i, (task, text) in enumerate(zip(libero.suite_tasks(suite), libero.instructions(suite), strict=True)):
        kinds = sorted({p.name for p in task.goal})
        door = any(p.name == "open" and task.fixtures.get(p.args[0]) in UNSCRIPTED_OPEN for p in task.goal)
        scripted = all(k in SCRIPTED_GOAL_KINDS for k in kinds) and not door
        rows.append({"task": i, "instruction": text, "goal_kinds": kinds, "scripted": scripted})
    return rows


def collect(
    out: str | os.PathLike,
    *,
    suite: str = "spatial",
    episodes_per_task: int = 10,
    cameras: Sequence[str] = ("agentview", "wrist"),
    image_size: int = 224,
    num_envs: int = 32,
    seed: int = 0,
    max_steps: int | None = None,
    tasks_subset: Sequence[int] | None = None,
    shard_steps: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Collect and write demonstrations; returns the summary also stored in index.json (counts per suite
    and task, steps/s). `tasks_subset` keeps only those task ids of each suite (e.g. one easy task)."""
    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    if episodes_per_task < 1:
        raise SedinoError(f"--episodes-per-task must be >= 1, got {episodes_per_task}")
    if num_envs < 1:
        raise SedinoError(f"--num-envs must be >= 1, got {num_envs}")
    names = check_expert(suite)  # a suite the expert cannot solve is refused before DIR is touched
    # the folder is claimed before any work: a user's folder is refused with nothing deleted
    claim_demos_dir(out, overwrite=overwrite)
    # no camera at all is allowed: the privileged state (for `--encoder state`) is always stored
    cameras, image_size = rollout.check_cameras(cameras, image_size)
    writer = None
    counts: dict[str, dict] = {}
    total_steps, elapsed = 0, 0.0
    for name in names:
        env = TabletopEnv(EnvConfig(suite=name))
        chosen = list(range(env.num_tasks)) if tasks_subset is None else sorted(set(tasks_subset))
        if any(t < 0 or t >= env.num_tasks for t in chosen):
            raise SedinoError(f"task ids {chosen} out of range for suite {name!r} (0..{env.num_tasks - 1})")
        # episode e runs task e % num_tasks; keep the episodes of the chosen tasks, K of each
        wanted = [t + env.num_tasks * k for k in range(episodes_per_task) for t in chosen]
        wanted = np.sort(np.asarray(wanted))
        plan = _plan(env, len(wanted), num_envs, cameras, image_size, max_steps)
        if writer is None:
            # ours now (claimed above): the writer empties what this run replaces
            writer = EpisodeWriter(out, cameras, image_size, env.config.ctrl_dt, shard_steps, overwrite=True)
        per_task = {
            str(t): {"instruction": env.instructions[t], "collected": 0, "kept": 0, "failed": 0}
            for t in chosen
        }
        steps, seconds = _collect_suite(writer, env, plan, wanted, per_task, seed, cameras, progress)
        total_steps += steps
        elapsed += seconds
        counts[name] = per_task
    collected = sum(v["collected"] for s in counts.values() for v in s.values())
    kept = sum(v["kept"] for s in counts.values() for v in s.values())
    summary = {
        "suite": suite,
        "episodes_per_task": episodes_per_task,
        "seed": seed,
        "collected": collected,
        "kept": kept,
        "failed": collected - kept,
        "per_suite": counts,
        "steps_per_second": total_steps / elapsed if elapsed else 0.0,
        "device": jax.devices()[0].platform,
    }
    writer.close(**summary)
    return summary


class _Plan(NamedTuple):
    """One suite's collection: rounds of `worlds` worlds, each the jitted expert episode `run` of
    `num_steps` steps."""

    worlds: int
    rounds: int
    num_steps: int
    run: Callable


def _plan(env, episodes: int, num_envs: int, cameras: tuple[str, ...], image_size: int,
          max_steps: int | None) -> _Plan:
    from sedino_jax.sim import rollout, xla
    from sedino_jax.sim.episode import episode_fn

    worlds, rounds, note = rollout.plan_rounds(num_envs, episodes, jax.default_backend())
    if note:
        log.info(note)
    limits = np.asarray(env.tables.max_steps)
    num_steps = int(limits.max() if max_steps is None else min(limits.max(), max_steps))
    run = xla.jit(
        episode_fn(
            env,
            "expert",
            num_steps,
            demos=True,
            cameras=cameras,
            image_size=(image_size, image_size),
            max_steps=max_steps,
        )
    )
    return _Plan(worlds, rounds, num_steps, run)


def _collect_suite(writer: EpisodeWriter, env, plan: _Plan, wanted: np.ndarray, per_task: dict, seed: int,
                   cameras: tuple[str, ...], progress: bool) -> tuple[int, float]:
    """Episodes `wanted` of the suite's env in rounds through the compiled expert episode (the last round
    padded with copies), their successes written and every episode counted in `per_task`; returns
    (world-steps run, seconds spent in the compiled rounds)."""
    from tqdm import tqdm

    worlds, num_steps = plan.worlds, plan.num_steps
    compiled = None
    total_steps, elapsed = 0, 0.0
    bar = tqdm(range(plan.rounds), desc=f"collect {env.config.suite}", unit="round", disable=not progress)
    for r in bar:
        ep = wanted[r * worlds : (r + 1) * worlds]
        n = len(ep)
        ep_padded = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])  # last round: pad with copies
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + ep_padded, jnp.int32))
        task_ids = jnp.asarray(ep_padded % env.num_tasks, jnp.int32)
        if compiled is None:
            t0 = time.perf_counter()
            compiled = plan.run.lower(rngs, task_ids).compile()
            bar.write(
                f"compiled the {worlds}-world expert episode ({num_steps} steps) "
                f"in {time.perf_counter() - t0:.1f} s"
            )
        t0 = time.perf_counter()
        res = jax.device_get(jax.block_until_ready(compiled(rngs, task_ids)))
        elapsed += time.perf_counter() - t0
        total_steps += worlds * num_steps
        _write_round(writer, env, res, ep, per_task, seed, cameras)
        kept = sum(v["kept"] for v in per_task.values())
        done = sum(v["collected"] for v in per_task.values())
        bar.set_postfix(kept=f"{kept}/{done}")
    return total_steps, elapsed


def _write_round(writer: EpisodeWriter, env, res: dict, ep: np.ndarray, per_task: dict, seed: int,
                 cameras: tuple[str, ...]) -> None:
    """One round's episodes `ep` (the first len(ep) worlds of `res`): counted, and written if successful."""
    for i in range(len(ep)):
        t, length, ok = int(ep[i] % env.num_tasks), int(res["length"][i]), bool(res["success"][i])
        row = per_task[str(t)]
        row["collected"] += 1
        if not ok:
            row["failed"] += 1
            continue
        row["kept"] += 1
        steps = {
            "proprio": res["proprio"][:length, i].astype(np.float32),
            "action": res["action"][:length, i].astype(np.float32),
        }
        if "state" in res:  # the privileged state (tabletop suites)
            steps["state"] = res["state"][:length, i].astype(np.float32)
        for cam in cameras:
            steps[f"image_{cam}"] = res[f"image_{cam}"][:length, i]
        writer.add(
            steps,
            suite=env.config.suite,
            task_id=t,
            instruction=env.instructions[t],
            seed=int(seed + ep[i]),
            success=True,
        )
