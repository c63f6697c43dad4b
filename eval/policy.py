"""Closed-loop evaluation of policies in parallel MJX worlds (`sedino eval policy`).

Per suite, K episodes of each of its tasks (episode e: task e % 10, PRNGKey(seed + e)) run through
`sim.rollout.evaluate`: one jitted `lax.scan` over the episode in which every step renders the policy's
camera, preprocesses the frame on the device, runs the frozen encoder and the policy head, and steps the
physics, for all worlds at once. Results per task and suite (`policies.metrics`): success rate with a 95%
Wilson interval, mean episode length, mean squared jerk and path length of the TCP path.

A host-side policy (any Python callable (obs dict of (N, ...) numpy arrays, instructions) -> (N, 5)
actions, e.g. a client of a VLA served elsewhere) runs the same episodes through `evaluate_host`, a host
loop over the batched env with the same seeds, episode ends and metrics (eval/policy_host.py). The suites,
the default seed, the failure modes and the results dict are eval/policy_results.py's.

Outputs: the JSON (`{"suites": {suite: {"success_rate", "ci95", "per_task", "mean_length", "jerk",
"path_length", ...}}, "episodes", "steps_per_second", "device", ...}`), the per-episode rows beside it
(OUT.episodes.jsonl, from which `recompute` rebuilds "suites"), a Markdown table, PNGs of success per suite
per policy (with 95% CI whiskers) and of mean TCP paths per policy, and rollout GIFs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

# the README documents ModelClient, evaluate_host and failure_modes as eval.policy's: importable from here
from eval.policy_host import ModelClient, evaluate_host  # noqa: F401
from eval.policy_results import (
    DEFAULT_SEED,
    SUITE_CHOICES,
    failure_modes,
    finish_results,
    mean_paths,
    policy_name,
    suites_of,
)
from sedino_jax.errors import SedinoError
from sedino_jax.policies import metrics


def resolve(policy: Any) -> tuple[str, Any]:
    """(name, kind) for "expert" / "random" / a PolicyModel / a checkpoint path."""
    from sedino_jax.policies.model import PolicyModel

    if isinstance(policy, PolicyModel):
        return f"policy-{policy.config.encoder}", policy
    if policy in ("expert", "random"):
        return policy, policy
    return "policy", PolicyModel.load(policy)


def evaluate_policy(
    policy: Any,
    suite: str = "spatial",
    *,
    episodes: int = 10,
    num_envs: int = 64,
    seed: int = DEFAULT_SEED,
    max_steps: int | None = None,
    record: int = 0,
    progress: bool = True,
) -> dict:
    """Evaluate "expert", "random", a PolicyModel or a policy checkpoint on `suite` ("all" = the four), with
    `episodes` episodes per task. Returns the results dict (see the module docstring); with `record`,
    agentview frames of the first worlds per suite under "_frames" {suite: (F, n, H, W, 3)}."""
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    if episodes < 1:
        raise SedinoError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    name, kind = resolve(policy)
    if kind == "expert":  # the scripted expert runs on the suites it covers, any other policy on every suite
        from sedino_jax.policies.collect import check_expert

        check_expert(suite)
    records, paths, frames = [], {}, {}
    steps, seconds = 0, 0.0
    for s in suites_of(suite):
        if isinstance(kind, PolicyModel):
            env = TabletopEnv(EnvConfig(suite=s, **kind.env_config_kwargs()))
            pol, params = kind.policy(env), kind.rollout_params
            features = kind.instruction_table(env.instructions)
        else:
            env = TabletopEnv(EnvConfig(suite=s))
            pol, params, features = kind, None, None
        result = rollout.evaluate(
            env,
            pol,
            params,
            instruction_features=features,
            num_envs=num_envs,
            episodes=episodes * env.num_tasks,
            seed=seed,
            record=record,
            progress=progress,
            max_steps=max_steps,
        )
        records += metrics.episode_records(
            s,
            result.task_id,
            result.seed,
            result.success,
            result.length,
            result.tcp_path,
            env.instructions,
            env.config.ctrl_dt,
        )
        # failure modes read the hand-written suites' goal tables (LIBERO's goals are BDDL predicates)
        if result.final_state is not None and hasattr(getattr(env, "tables", None), "goal_ref"):
            ends = (result.initial_state, result.final_state)
            modes = failure_modes(env, result.task_id, result.success, *ends)
            for row, mode in zip(records[-len(modes) :], modes, strict=True):
                row["failure"] = mode
        paths[s] = mean_paths(result.task_id, result.tcp_path, result.length)
        run_steps = math.ceil(len(result.success) / result.num_envs) * result.num_envs * result.episode_steps
        steps += run_steps
        seconds += run_steps / result.steps_per_second
        if result.frames is not None:
            frames[s] = result.frames
    out = finish_results(
        records,
        paths,
        steps,
        seconds,
        name,
        {"episodes_per_task": episodes, "seed": seed, "num_envs": num_envs, "max_steps": max_steps},
        kind if isinstance(kind, PolicyModel) else None,
    )
    if frames:
        out["_frames"] = frames
    return out


# ------------------------------------------------------------------------------------------------ outputs
def recompute(episodes_file: str | Path) -> dict:
    """The "suites" block of a results JSON rebuilt from its per-episode rows (OUT.episodes.jsonl)."""
    rows = [json.loads(line) for line in Path(episodes_file).read_text().splitlines() if line.strip()]
    return metrics.summarise(rows)


def display_name(name: str, result: dict) -> str:
    """`name`, marked "(privileged)" when the policy reads the simulator's state (tables and plots)."""
    info = result.get("policy")
    privileged = isinstance(info, dict) and info.get("privileged")
    return f"{name} (privileged)" if privileged and "privileged" not in name else name


def policy_table(results: dict[str, dict]) -> str:
    """Markdown: one row per policy and suite, then one per policy, suite and task; policies that read the
    simulator's state are marked (privileged)."""
    from eval.tables import fmt, markdown

    results = {display_name(k, v): v for k, v in results.items()}

    suite_rows, task_rows = [], []
    for name, res in results.items():
        for suite, b in res["suites"].items():
            lo, hi = b["ci95"]
            suite_rows.append([name, suite, fmt(b["success_rate"]), f"[{lo:.3f}, {hi:.3f}]", b["episodes"],
                               fmt(b["mean_length"], ".1f"), fmt(b["jerk"], ".1f"), fmt(b["path_length"])])
            for t, row in b["per_task"].items():
                lo, hi = row["ci95"]
                task_rows.append([name, suite, t, row["instruction"], fmt(row["success_rate"]),
                                  f"[{lo:.3f}, {hi:.3f}]", fmt(row["mean_length"], ".1f"),
                                  fmt(row["jerk"], ".1f"), fmt(row["path_length"])])
    return "\n\n".join([
        markdown(["policy", "suite", "success", "95% CI", "episodes", "mean length", "jerk (m²/s⁶)",
                  "path length (m)"], suite_rows),
        markdown(["policy", "suite", "task", "instruction", "success", "95% CI", "mean length", "jerk",
                  "path length"], task_rows),
    ]) + "\n"


def _suites_in(results: dict[str, dict]) -> list[str]:
    """The suites any of the results has, in SUITE_CHOICES' order (the hand-written four, then LIBERO's)."""
    return [s for s in SUITE_CHOICES[:-1] if any(s in r["suites"] for r in results.values())]


def plot_success(results: dict[str, dict], path: str | Path) -> None:
    """Grouped bars: success per suite, one bar per policy, whiskers = 95% Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = {display_name(k, v): v for k, v in results.items()}
    suites = _suites_in(results)
    names = list(results)
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(suites), 3.6))
    for i, name in enumerate(names):
        xs, ys, lo, hi = [], [], [], []
        for j, s in enumerate(suites):
            if s in results[name]["suites"]:
                b = results[name]["suites"][s]
                xs.append(j + (i - (len(names) - 1) / 2) * width)
                ys.append(b["success_rate"])
                lo.append(b["success_rate"] - b["ci95"][0])
                hi.append(b["ci95"][1] - b["success_rate"])
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=name)
    ax.set_xticks(range(len(suites)), suites)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.legend(fontsize=8)
    ax.set_title("closed-loop success per suite")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_paths(results: dict[str, dict], path: str | Path) -> None:
    """Top-down (x, y) mean TCP path of every task, one colour per policy, one panel per suite."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = _suites_in(results)
    fig, axes = plt.subplots(1, len(suites), figsize=(max(4.8, 3.4 * len(suites)), 3.8), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, s in enumerate(suites):
        ax = axes[0, j]
        for i, (name, res) in enumerate(results.items()):
            for k, row in enumerate(res["suites"].get(s, {}).get("per_task", {}).values()):
                if row.get("mean_tcp_path"):
                    p = np.asarray(row["mean_tcp_path"])
                    ax.plot(
                        p[:, 1],
                        p[:, 0],
                        color=colours[i % len(colours)],
                        lw=1,
                        alpha=0.8,
                        label=name if k == 0 else None,
                    )
                    ax.plot(p[-1, 1], p[-1, 0], "o", color=colours[i % len(colours)], ms=2)
        ax.set_title(s)
        ax.set_xlabel("y (m, robot's left +)")
        ax.invert_xaxis()
        ax.set_aspect("equal", adjustable="datalim")
        if j == 0:
            ax.set_ylabel("x (m, away from the robot)")
            ax.legend(fontsize=7)
    fig.suptitle("mean end-effector path per task (time-normalised)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_video(frames: dict[str, np.ndarray], path: str | Path) -> None:
    """Frames per suite (F, n, H, W, 3) -> one GIF, a row of worlds per suite (short ones hold their end)."""
    from sedino_jax.sim.rollout import save_gif

    arrays = list(frames.values())
    longest = max(a.shape[0] for a in arrays)
    padded = [np.concatenate([a, np.repeat(a[-1:], longest - a.shape[0], 0)]) for a in arrays]
    save_gif(np.concatenate(padded, axis=1), str(path))


def write_outputs(
    result: dict,
    json_path: str | Path | None,
    *,
    compare: Sequence[str] = (),
    plots: str | Path | None = None,
    label: str | None = None,
) -> dict[str, dict]:
    """Write the JSON (without episode rows) and OUT.episodes.jsonl; the Markdown table and PNGs under
    `plots` for this result and the earlier results in `compare`. Returns the results by name."""
    rows = result.get("episode_results", [])
    public = {k: v for k, v in result.items() if not k.startswith("_") and k != "episode_results"}
    if json_path:
        json_path = Path(json_path)
        episodes_file = json_path.with_suffix(".episodes.jsonl")
        public["episode_file"] = episodes_file.name
        json_path.write_text(json.dumps(public, indent=2) + "\n")
        episodes_file.write_text("".join(json.dumps(r) + "\n" for r in rows))
    results = {label or policy_name(result): public}
    for other in compare:
        data = json.loads(Path(other).read_text())
        key = policy_name(data) if data.get("policy") else Path(other).stem
        results[Path(other).stem if key in results else key] = data
    if plots:
        plots = Path(plots)
        plots.mkdir(parents=True, exist_ok=True)
        (plots / "results.md").write_text(policy_table(results))
        plot_success(results, plots / "success.png")
        plot_paths(results, plots / "trajectories.png")
    return results
