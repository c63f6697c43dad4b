"""Closed-loop evaluation of policies in parallel MJX worlds (`sedino eval policy`).

Per suite, K episodes of each of its tasks (episode e: task e % 10, PRNGKey(seed + e)) run through
`sim.rollout.evaluate`: one jitted `lax.scan` over the episode in which every step renders the policy's
camera, preprocesses the frame on the device, runs the frozen encoder and the policy head, and steps the
physics, for all worlds at once. Results per task and suite (`policies.metrics`): success rate with a 95%
Wilson interval, mean episode length, mean squared jerk and path length of the TCP path.

A host-side policy (any Python callable (obs dict of (N, ...) numpy arrays, instructions) -> (N, 5)
actions, e.g. a client of a VLA served elsewhere) runs the same episodes through `evaluate_host`, a host
loop over the batched env with the same seeds, episode ends and metrics.

Outputs: the JSON (`{"suites": {suite: {"success_rate", "ci95", "per_task", "mean_length", "jerk",
"path_length", ...}}, "episodes", "steps_per_second", "device", ...}`), the per-episode rows beside it
(OUT.episodes.jsonl, from which `recompute` rebuilds "suites"), a Markdown table, PNGs of success per suite
per policy (with 95% CI whiskers) and of mean TCP paths per policy, and rollout GIFs.
"""

from __future__ import annotations

import json
import math
import time
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.log import get_logger
from sedino_jax.policies import metrics

log = get_logger(__name__)

SUITE_CHOICES = ("spatial", "object", "goal", "long", "libero_spatial", "libero_object", "all")  # = collect's
DEFAULT_SEED = 10_000  # held out from `sedino collect`'s default seeds 0, 1, ...
PATH_POINTS = 32  # mean TCP paths are resampled to this many points over each episode's own duration


def suites_of(suite: str) -> tuple[str, ...]:
    from sedino_jax.policies.collect import suites_of as _suites

    return _suites(suite)


def resample_path(path: np.ndarray, length: int, points: int = PATH_POINTS) -> np.ndarray:
    """The first length + 1 positions of path (T + 1, 3), linearly resampled to `points` over [0, 1]."""
    x = np.asarray(path, np.float64)[: int(length) + 1]
    if len(x) == 1:
        return np.repeat(x, points, 0)
    src = np.linspace(0.0, 1.0, len(x))
    dst = np.linspace(0.0, 1.0, points)
    return np.stack([np.interp(dst, src, x[:, k]) for k in range(x.shape[1])], -1)  # (points, 3)


def mean_paths(task_id: np.ndarray, tcp_path: np.ndarray, length: np.ndarray) -> dict[str, list]:
    """Per task the mean of its episodes' resampled TCP paths, (PATH_POINTS, 3) as nested lists."""
    out = {}
    for t in np.unique(task_id):
        rows = np.flatnonzero(task_id == t)
        mean = np.mean([resample_path(tcp_path[i], length[i]) for i in rows], 0)
        out[str(int(t))] = np.round(mean, 5).tolist()
    return out


FAILURES = ("grasp", "carry", "placement", "drawer")


def failure_modes(env: Any, task_id: np.ndarray, success: np.ndarray, initial: np.ndarray,
                  final: np.ndarray) -> list[str | None]:
    """How each failed episode failed, from the privileged state at reset and at the end (None when it
    succeeded), judged on its first goal that does not hold at the end:
    - "grasp": the object to place is still within 2 cm of where it started (never picked up);
    - "carry": it is held above the table at the end (picked up, not set down in time);
    - "placement": it was moved and set down outside its region, or lies in it but not at rest;
    - "drawer": an open/close goal whose drawer is not far enough."""
    from sedino_jax.sim import scene, tasks

    tb = env.tables
    kinds, objs, refs = np.asarray(tb.goal_kind), np.asarray(tb.goal_obj), np.asarray(tb.goal_ref)
    offsets, halves = np.asarray(tb.goal_offset), np.asarray(tb.goal_half)
    rest_z = np.asarray([h[2] for _, h, _ in scene.MOVABLE.values()])
    out: list[str | None] = []
    for i, t in enumerate(np.asarray(task_id)):
        if success[i]:
            out.append(None)
            continue
        mode = "placement"
        for g in range(tasks.MAX_GOALS):
            kind, obj = int(kinds[t, g]), int(objs[t, g])
            if kind in (tasks.OPEN, tasks.CLOSE):
                opening = final[i, 8, 5]
                if (kind == tasks.OPEN and opening <= tasks.DRAWER_OPEN) or (
                    kind == tasks.CLOSE and opening >= tasks.DRAWER_CLOSED
                ):
                    mode = "drawer"
                    break
            elif kind == tasks.PLACE:
                pos = final[i, obj, :3]
                centre = final[i, 5 + refs[t, g], :2] + offsets[t, g]  # receptacle tokens 5..7
                inside = np.all(np.abs(pos[:2] - centre) <= halves[t, g])
                resting = abs(pos[2] - rest_z[obj]) < tasks.REST_TOLERANCE
                if inside and resting:
                    continue  # this goal holds: judge the next one
                moved = np.linalg.norm(pos[:2] - initial[i, obj, :2]) > 0.02
                held = pos[2] > rest_z[obj] + 0.02
                if not moved:
                    mode = "grasp"
                    break
                mode = "carry" if held else "placement"
                break
        out.append(mode)
    return out


def _device() -> str:
    import jax

    d = jax.devices()[0]
    kind = str(getattr(d, "device_kind", "") or "")
    return d.platform if kind.lower() in ("", d.platform) else f"{d.platform}: {kind}"


def policy_info(name: str, model: Any = None) -> dict:
    """The results' "policy" block: its name, encoder, whether it reads the simulator's privileged state
    (the scripted expert and the "state" encoder do), and the demonstrations per task it learned from."""
    if model is not None:
        cfg = model.config
        return {"name": name, "encoder": cfg.encoder, "privileged": bool(model.privileged),
                "demos_per_task": int(cfg.demos_per_task)}
    return {"name": name, "encoder": None, "privileged": name == "expert", "demos_per_task": 0}


def policy_name(result: dict) -> str:
    """The name of a results dict's policy (its "policy" block, or the plain name of older files)."""
    p = result.get("policy")
    return p.get("name", "policy") if isinstance(p, dict) else (p or "policy")


def _finish(records: list[dict], paths: dict, steps: int, seconds: float, name: str, extra: dict,
            model: Any = None) -> dict:
    suites = metrics.summarise(records)
    for suite, block in suites.items():
        for t, row in block["per_task"].items():
            row["mean_tcp_path"] = paths.get(suite, {}).get(t)
            modes = [r.get("failure") for r in records if r["suite"] == suite and str(r["task_id"]) == t]
            if any(m is not None for m in modes):  # failed episodes by how they failed (failure_modes)
                row["failures"] = {m: modes.count(m) for m in FAILURES if m in modes}
    return {
        "policy": policy_info(name, model),
        "suites": suites,
        "episodes": len(records),
        "steps_per_second": steps / seconds if seconds > 0 else 0.0,
        "device": _device(),
        **extra,
        "episode_results": records,
    }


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
    out = _finish(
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


# ------------------------------------------------------------------------------------------------ host loop
HostPolicy = Callable[[dict, list], Any]
_HOST_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # env -> (vreset, vstep), compiled once


def _host_fns(env) -> tuple[Callable, Callable]:
    import jax

    from sedino_jax.sim import xla

    if env not in _HOST_FNS:

        def reset_one(rng, task_id):
            k_reset, _, _ = jax.random.split(rng, 3)  # the rollout's split: reset, policy init, policy steps
            return env.reset(k_reset, task_id)

        _HOST_FNS[env] = (xla.jit(jax.vmap(reset_one)), xla.jit(jax.vmap(env.step)))
    return _HOST_FNS[env]


class ModelClient:
    """A host-side policy made from a `PolicyModel` (a stand-in for a remote VLA client): numpy obs of N
    worlds and their instructions -> (N, 5) actions, keeping each world's ensemble state between calls.
    `reset(n)` starts n fresh worlds (`evaluate_host` calls it before each round)."""

    def __init__(self, model: Any, env: Any = None):
        import jax

        self.model = model
        self.policy = model.policy(env)  # env: for policies that read the env State (PolicyModel.policy)
        self.params = model.rollout_params
        self._act = jax.jit(jax.vmap(self.policy.act, in_axes=(None, 0, 0, 0, 0)))
        self._rows: dict[str, np.ndarray] = {}
        self.state = None

    def reset(self, n: int) -> None:
        import jax

        keys = jax.random.split(jax.random.PRNGKey(0), n)
        spec = {"proprio": None, "rgb": None} if self.model.config.encoder != "none" else {"proprio": None}
        self.state = jax.vmap(lambda k: self.policy.init(k, spec))(keys)

    def __call__(self, obs: dict, instructions: list[str]) -> np.ndarray:
        import jax
        import jax.numpy as jnp

        missing = [t for t in dict.fromkeys(instructions) if t not in self._rows]
        if missing:
            self._rows.update(zip(missing, self.model.instruction_table(missing), strict=True))
        rows = jnp.asarray(np.stack([self._rows[t] for t in instructions]))
        n = rows.shape[0]
        if self.state is None:
            self.reset(n)
        keys = jax.random.split(jax.random.PRNGKey(1), n)
        obs = {k: jnp.asarray(v) for k, v in obs.items() if k in ("proprio", "rgb")}
        actions, self.state = self._act(self.params, self.state, obs, rows, keys)
        return np.asarray(actions)


def evaluate_host(
    policy_fn: HostPolicy,
    suite: str = "spatial",
    *,
    env: Any = None,
    episodes: int = 10,
    episode_ids: Sequence[int] | None = None,
    num_envs: int = 64,
    seed: int = DEFAULT_SEED,
    max_steps: int | None = None,
    env_kwargs: dict | None = None,
    progress: bool = True,
    name: str = "host",
) -> dict:
    """The same evaluation with a host-side policy: `policy_fn(obs, instructions) -> actions (N, 5)`, where
    obs holds numpy arrays (N, ...) ("proprio", and "rgb"/"depth"/"segmentation" with a camera in
    `env_kwargs`) and instructions the N worlds' instruction strings; `policy_fn.reset(n)`, if it exists, is
    called before each round of n worlds. Episodes, seeds, step budgets and metrics are those of
    `evaluate_policy` (episode e: task e % num_tasks, PRNGKey(seed + e)). `env` replaces the suite's env (its
    compiled reset/step are reused across calls); `episode_ids` picks the episodes e to run instead of
    0 .. episodes * num_tasks - 1."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    if episodes < 1:
        raise SedinoError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    records, paths, tcp_paths = [], {}, {}
    steps, seconds = 0, 0.0
    envs = (
        [env]
        if env is not None
        else [TabletopEnv(EnvConfig(suite=s, **(env_kwargs or {}))) for s in suites_of(suite)]
    )
    for env_s in envs:
        s = env_s.config.suite
        ids = np.arange(episodes * env_s.num_tasks) if episode_ids is None else np.asarray(episode_ids)
        worlds, _ = rollout.check_counts(num_envs, len(ids), seed + int(ids.max()) - len(ids) + 1)
        worlds, rounds, note = rollout.plan_rounds(worlds, len(ids), jax.default_backend())
        if note:
            log.info(note)
        limits = np.asarray(env_s.tables.max_steps)
        if max_steps is not None:
            limits = np.minimum(limits, max_steps)
        num_steps = int(limits.max())
        vreset, vstep = _host_fns(env_s)
        parts: dict[str, list] = {k: [] for k in ("task_id", "seed", "success", "length", "tcp")}
        for r in tqdm(range(rounds), desc=f"{s}/{name} (host)", unit="round", disable=not progress):
            ep = ids[r * worlds : (r + 1) * worlds]
            n = len(ep)
            ep = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])  # the last round: pad with copies
            task_ids = (ep % env_s.num_tasks).astype(np.int32)
            states = vreset(
                jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + ep, jnp.int32)), jnp.asarray(task_ids)
            )
            instructions = [env_s.instructions[t] for t in task_ids]
            if hasattr(policy_fn, "reset"):
                policy_fn.reset(worlds)
            limit = limits[task_ids]
            finished, success = np.zeros(worlds, bool), np.zeros(worlds, bool)
            length = np.zeros(worlds, np.int32)
            tcp = [np.asarray(states.obs["proprio"][:, :3])]
            t0 = time.perf_counter()
            for t in range(num_steps):
                obs = {k: np.asarray(v) for k, v in states.obs.items()}
                actions = np.asarray(policy_fn(obs, instructions), np.float32)
                if actions.shape != (worlds, env_s.action_size):
                    raise SedinoError(
                        f"the host policy returned actions of shape {actions.shape}; expected "
                        f"({worlds}, {env_s.action_size})"
                    )
                states = vstep(states, jnp.asarray(actions))
                ok = np.asarray(states.info["success"])
                success |= ~finished & ok
                length = np.where(finished, length, t + 1)
                finished |= ok | (t + 1 >= limit)
                tcp.append(np.asarray(states.obs["proprio"][:, :3]))
            seconds += time.perf_counter() - t0
            steps += worlds * num_steps
            parts["task_id"].append(task_ids[:n])
            parts["seed"].append((seed + ep)[:n])
            parts["success"].append(success[:n])
            parts["length"].append(length[:n])
            parts["tcp"].append(np.stack(tcp, 1)[:n])  # (n, T + 1, 3)
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        records += metrics.episode_records(
            s,
            cat["task_id"],
            cat["seed"],
            cat["success"],
            cat["length"],
            cat["tcp"],
            env_s.instructions,
            env_s.config.ctrl_dt,
        )
        paths[s] = mean_paths(cat["task_id"], cat["tcp"], cat["length"])
        tcp_paths[s] = cat["tcp"]
    out = _finish(
        records,
        paths,
        steps,
        seconds,
        name,
        {"episodes_per_task": episodes, "seed": seed, "num_envs": num_envs, "max_steps": max_steps},
    )
    out["_tcp_paths"] = tcp_paths  # suite -> (E, T + 1, 3) TCP paths; not written to the JSON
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


def plot_success(results: dict[str, dict], path: str | Path) -> None:
    """Grouped bars: success per suite, one bar per policy, whiskers = 95% Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = {display_name(k, v): v for k, v in results.items()}
    suites = [
        s for s in ("spatial", "object", "goal", "long") if any(s in r["suites"] for r in results.values())
    ]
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

    suites = [
        s for s in ("spatial", "object", "goal", "long") if any(s in r["suites"] for r in results.values())
    ]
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
