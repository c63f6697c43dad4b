"""LeRobot's dataset statistics, computed as lerobot-dataset 0.4.4 computes them (`compute_episode_stats`
per episode, then `aggregate_stats`): min, max, mean, std, count and the q01 q10 q50 q90 q99 quantiles of
its 5000-bin histograms; images per channel in [0, 1] over the frames it samples. One deliberate
difference: image moments are taken in float64 (LeRobot squares uint8 pixels in uint8, which wraps).
"""

from __future__ import annotations

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_BINS = 5000


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    """LeRobot's histogram quantile: linear inside the bin where the cumulative count reaches target."""
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return float(edges[0])
    if idx >= len(cumsum):
        return float(edges[-1])
    before = cumsum[idx - 1]
    inside = cumsum[idx] - before
    if inside == 0:
        return float(edges[idx])
    return float(edges[idx] + (target - before) / inside * (edges[idx + 1] - edges[idx]))


def feature_stats(rows: np.ndarray, count: int | None = None) -> dict[str, np.ndarray]:
    """Stats of rows (M, D) per column, as LeRobot's `get_feature_stats` computes them (one batch):
    min, max, mean, std (from the mean of squares), count (M unless given) and histogram quantiles."""
    rows = np.asarray(rows)
    m, d = rows.shape
    if m < 2:  # LeRobot's basic stats: the quantiles are the mean
        out = {"min": rows.min(0), "max": rows.max(0), "mean": rows.mean(0), "std": rows.std(0)}
        out.update({f"q{int(q * 100):02d}": out["mean"].copy() for q in QUANTILES})
        out["count"] = np.array([count if count is not None else m])
        return _order(out)
    mean = rows.mean(0)
    mean_sq = (rows * rows).mean(0)
    lo, hi = rows.min(0), rows.max(0)
    out = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(0, mean_sq - mean**2)),
           "count": np.array([count if count is not None else m])}
    for q in QUANTILES:
        values = []
        for i in range(d):
            edges = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, QUANTILE_BINS + 1)
            hist, _ = np.histogram(rows[:, i], bins=edges)
            values.append(_quantile(hist.astype(np.float64), edges, q * m))
        out[f"q{int(q * 100):02d}"] = np.asarray(values)
    return out


def _order(stats: dict) -> dict:
    keys = ["min", "max", "mean", "std", "count"] + [f"q{int(q * 100):02d}" for q in QUANTILES]
    return {k: stats[k] for k in keys}


def sample_indices(n: int) -> np.ndarray:
    """The frames LeRobot samples from an episode of n frames for image stats (all of them below 100)."""
    num = max(min(n, 100), min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, num)).astype(int)


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """(L, H, W, 3) uint8 frames -> per-channel stats (3, 1, 1) in [0, 1] over LeRobot's sampled frames
    (sides of 300 pixels and more strided down as LeRobot does); count = frames sampled."""
    picked = frames[sample_indices(len(frames))]  # (K, H, W, 3)
    h, w = picked.shape[1:3]
    if max(h, w) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        picked = picked[:, ::step, ::step]
    rows = picked.reshape(-1, 3).astype(np.float64)  # float64: LeRobot's uint8 squares wrap (see top)
    stats = feature_stats(rows, count=len(picked))
    return {k: v if k == "count" else np.asarray(v, np.float64).reshape(3, 1, 1) / 255.0
            for k, v in stats.items()}


def aggregate(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """LeRobot's `aggregate_feature_stats` of two stats blocks: count-weighted means, pooled variance,
    elementwise min / max, count-weighted quantiles."""
    counts = np.stack([a["count"], b["count"]])  # (2, 1)
    means = np.stack([a["mean"], b["mean"]])
    total = counts.sum(0)
    while counts.ndim < means.ndim:
        counts = counts[..., None]
    mean = (means * counts).sum(0) / total
    var = ((np.stack([a["std"] ** 2, b["std"] ** 2]) + (means - mean) ** 2) * counts).sum(0) / total
    out = {"min": np.minimum(a["min"], b["min"]), "max": np.maximum(a["max"], b["max"]), "mean": mean,
           "std": np.sqrt(var), "count": total}
    for q in QUANTILES:
        k = f"q{int(q * 100):02d}"
        out[k] = (np.stack([a[k], b[k]]) * counts).sum(0) / total
    return out


def jsonable(stats: dict) -> dict:
    """A stats block as JSON lists (stats.json)."""
    return {k: np.asarray(v).tolist() for k, v in stats.items()}
