"""Timing and error helpers shared by the benchmark scripts (run as `PYTHONPATH=. python3 bench/X.py`)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median seconds of `fn()` after `warmup` calls; `fn` must block until its result is ready."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def rel_err(a, b) -> float:
    """max |a - b| / max |b|, in float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def gpu_kernel_table(fn: Callable[[], object], log_dir: str, repeats: int = 3, top: int = 30) -> list[dict]:
    """Per-kernel GPU time of `fn()` (blocking) from a JAX profiler trace: [{name, ms, calls, share}].

    Runs `fn` `repeats` times under `jax.profiler.trace`, reads the Perfetto trace it writes and sums the
    durations of device-side events by kernel name (XLA fusion names, cuBLAS/cuDNN kernel names).
    """
    import glob
    import gzip
    import json
    from collections import defaultdict

    import jax

    fn()
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for _ in range(repeats):
            fn()
    path = sorted(glob.glob(f"{log_dir}/**/perfetto_trace.json.gz", recursive=True))[-1]
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    device_pids = {
        e["pid"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "GPU" in str(e["args"].get("name", ""))
    }
    threads = {
        (e["pid"], e.get("tid")): str(e["args"].get("name", ""))
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name" and e.get("pid") in device_pids
    }
    # a GPU's trace has one line per CUDA stream plus summary lines (XLA Modules / Ops) over the same time
    streams = {k for k, name in threads.items() if name.startswith("Stream")} or set(threads)
    print(f"trace lines on the GPU: {sorted(set(threads.values()))}")
    totals, calls = defaultdict(float), defaultdict(int)
    for e in events:
        if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in streams:
            totals[e["name"]] += e.get("dur", 0.0) / 1e3 / repeats  # ms per call
            calls[e["name"]] += 1
    total = sum(totals.values()) or 1.0
    rows = sorted(
        ({"name": n, "ms": t, "calls": calls[n] / repeats, "share": t / total} for n, t in totals.items()),
        key=lambda r: -r["ms"],
    )
    print(f"GPU kernels per call: {total:.2f} ms in {sum(calls.values()) / repeats:.0f} launches")
    for r in rows[:top]:
        print(f"  {r['ms']:8.3f} ms {r['share']:6.1%} x{r['calls']:<5.0f} {r['name'][:110]}")
    return rows


def tower_configs(smoke: bool, *, width: int = 64, clip_vision_depth: int = 1):
    """(DINOv2, CLIP) configs the benchmarks time: ViT-B/14 with 4 registers (Talk2DINO's dinov2_vitb14_reg)
    and CLIP B/16, or with `smoke` tiny ones of `width` channels (a CPU check of the script, not a figure)."""
    from sedino_jax.towers.clip import ClipConfig, ClipTextConfig, ClipVisionConfig
    from sedino_jax.towers.dinov2 import Dinov2Config

    if not smoke:
        return Dinov2Config.from_variant("B/14", registers=4), ClipConfig.from_variant("B/16")
    dino = Dinov2Config(hidden_size=width, num_layers=2, num_heads=4, mlp_dim=2 * width,
                        num_register_tokens=4, pos_grid=4, origin="hf-registers", interpolate_antialias=True)
    clip = ClipConfig(
        text=ClipTextConfig(width=width, mlp_dim=2 * width, depth=1, num_heads=2),
        vision=ClipVisionConfig(image_size=32, patch_size=16, width=width, mlp_dim=2 * width,
                                depth=clip_vision_depth, num_heads=2),
        projection_dim=width // 2,
    )
    return dino, clip
