"""What a policy evaluation runs and reports, shared by the in-scan evaluation (eval/policy.py), the host
loop (eval/policy_host.py) and the remote one (eval/remote.py): the suites and the default seed, mean TCP
paths resampled over each episode's duration, how a failed episode failed (`failure_modes`, from the
privileged state), the policy block and the results dict (`finish_results`) with its per-suite summaries
(`policies.metrics`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sedino_jax import suite_names
from sedino_jax.policies import metrics

SUITE_CHOICES = suite_names.SUITE_CHOICES  # every suite (written out: `sedino --help` imports no jax)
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


def device_name() -> str:
    """The first device, as the results name it ("gpu: NVIDIA H100 80GB HBM3", "cpu")."""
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


def finish_results(records: list[dict], paths: dict, steps: int, seconds: float, name: str, extra: dict,
                   model: Any = None) -> dict:
    """The results dict of an evaluation: the per-suite summaries of the episode `records` (with each
    task's mean TCP path from `paths` and its failed episodes by failure mode), the policy block, the steps
    per second over the compiled (or stepped) rounds, the device, `extra` and the episode rows."""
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
        "device": device_name(),
        **extra,
        "episode_results": records,
    }
