"""Evaluation metrics: success with a 95% Wilson score interval, and the smoothness of end-effector paths.

- Wilson interval of k successes in n episodes (z = 1.96):
  (p + z²/2n ± z·√(p(1−p)/n + z²/4n²)) / (1 + z²/n), p = k/n.
- Mean squared jerk of an episode's TCP path x_0..x_L (L = episode length, x_0 at reset, control period dt):
  mean over t of ‖(x_{t+3} − 3x_{t+2} + 3x_{t+1} − x_t) / dt³‖², the third finite difference (m²/s⁶);
  undefined (NaN) for paths of fewer than 4 points.
- Path length: Σ_t ‖x_{t+1} − x_t‖ over the episode (m).

`episode_records` turns per-episode arrays into JSON-ready rows and `summarise` rebuilds the per-task and
per-suite tables from those rows alone, so a saved results file can be recomputed from its episodes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

Z95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a success rate; (0, 1) when there are no episodes."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / denom), min(1.0, (centre + half) / denom)


def mean_squared_jerk(path: np.ndarray, length: int, dt: float) -> float:
    """path (T + 1, 3) positions at reset and after each step; the first length + 1 belong to the episode."""
    x = np.asarray(path, np.float64)[: int(length) + 1]  # (L + 1, 3)
    if len(x) < 4:
        return float("nan")
    d3 = (x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]) / dt**3  # (L - 2, 3)
    return float(np.mean(np.sum(d3 * d3, axis=-1)))


def path_length(path: np.ndarray, length: int) -> float:
    """Σ ‖x_{t+1} − x_t‖ over the episode's first length steps (m)."""
    x = np.asarray(path, np.float64)[: int(length) + 1]
    return float(np.sum(np.linalg.norm(np.diff(x, axis=0), axis=-1))) if len(x) > 1 else 0.0


def episode_records(
    suite: str,
    task_id: Sequence[int],
    seed: Sequence[int],
    success: Sequence[bool],
    length: Sequence[int],
    tcp_path: np.ndarray,
    instructions: Sequence[str],
    dt: float,
) -> list[dict]:
    """One JSON-ready dict per episode: suite, task_id, instruction, seed, success, length, jerk,
    path_length."""
    rows = []
    for i in range(len(task_id)):
        t, n = int(task_id[i]), int(length[i])
        rows.append(
            {
                "suite": suite,
                "task_id": t,
                "instruction": instructions[t],
                "seed": int(seed[i]),
                "success": bool(success[i]),
                "length": n,
                "jerk": mean_squared_jerk(tcp_path[i], n, dt),
                "path_length": path_length(tcp_path[i], n),
            }
        )
    return rows


def _nanmean(values: list[float]) -> float | None:
    finite = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def _block(rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(bool(r["success"]) for r in rows)
    lo, hi = wilson_interval(k, n)
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "mean_length": float(np.mean([r["length"] for r in rows])) if n else 0.0,
        "jerk": _nanmean([r["jerk"] for r in rows]),
        "path_length": _nanmean([r["path_length"] for r in rows]),
    }


def summarise(records: Iterable[dict]) -> dict:
    """{suite: {"success_rate", "ci95", "per_task": {task: {... , "instruction"}}, "mean_length", "jerk",
    "path_length", "episodes", "successes"}} from per-episode rows (`episode_records`). Jerk and path
    length are means over the episodes of the group (NaN jerks of paths under 4 points skipped)."""
    by_suite: dict[str, list[dict]] = {}
    for r in records:
        by_suite.setdefault(r["suite"], []).append(r)
    out = {}
    for suite, rows in by_suite.items():
        block = _block(rows)
        per_task = {}
        for t in sorted({r["task_id"] for r in rows}):
            task_rows = [r for r in rows if r["task_id"] == t]
            per_task[str(t)] = {"instruction": task_rows[0]["instruction"], **_block(task_rows)}
        block["per_task"] = per_task
        out[suite] = block
    return out
