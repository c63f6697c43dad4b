"""The demo's run: the towers loaded, the four stages in order, then summary.json and report.html."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

from sedino_jax.demo.aligner import stage_aligner
from sedino_jax.demo.heatmaps import stage_heatmaps
from sedino_jax.demo.inputs import DemoOptions, Settings, Weights, check_inputs, random_towers
from sedino_jax.demo.policies import stage_policies
from sedino_jax.demo.worlds import stage_worlds

CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
# The libraries whose versions the report lists.
PACKAGES = (
    "sedino-jax",
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "grain",
    "mujoco",
    "mujoco-mjx",
    "numpy",
    "matplotlib",
    "pillow",
)


@contextlib.contextmanager
def quiet_imports():
    """mujoco-mjx prints 'Failed to import warp' when warp (an optional GPU backend) is absent; it is not a
    failure, so those lines are dropped; anything else printed goes through."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        yield
    for line in buffer.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


def run_demo(args: DemoOptions) -> int:
    """`sedino demo`: every option checked, then the whole run; returns the exit status (0)."""
    import jax

    settings, out, weights = check_inputs(args)
    saved = {k: getattr(jax.config, k) for k in CACHE_OPTIONS}
    try:
        return _run(args, settings, out, weights)
    finally:  # the persistent cache is the demo's: leave the process's settings as they were
        for key, value in saved.items():
            jax.config.update(key, value)


def _compile_cache() -> str | None:
    """A persistent XLA cache under $SEDINO_HOME, so identical programs compile once (within a run, and
    for later runs). Off when $SEDINO_HOME cannot be written."""
    import jax

    from sedino_jax.home import sedino_home

    path = sedino_home() / "xla-cache"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    return str(path)


def _run(args: DemoOptions, settings: Settings, out: Path, weights: Weights) -> int:
    started = time.perf_counter()
    timings: dict[str, float] = {}
    dino, clip, summary = _load_towers(args, settings, weights)
    figures: dict[str, bytes] = {}
    random_label = weights.kind == "random"

    t0 = time.perf_counter()
    worlds = stage_worlds(args, settings, out, summary, figures, random_label)
    timings["worlds"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    phis = stage_aligner(args, settings, out, weights, dino, clip, summary, figures, random_label, worlds)
    timings["aligner"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stage_heatmaps(args, settings, out, dino, clip, phis["trained"], summary, figures, random_label, worlds)
    timings["heatmaps"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stage_policies(args, settings, out, dino, clip, phis["trained"], summary, figures, random_label)
    timings["policies"] = time.perf_counter() - t0

    from sedino_jax.demo.report import write_report

    summary["timings"] = {k: round(v, 1) for k, v in timings.items()}
    summary["seconds"] = round(time.perf_counter() - started, 1)
    summary["environment"] = environment()
    summary["commands"] = full_scale_commands(args.suite)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    report = write_report(out / "report.html", summary, figures)
    print(f"done in {summary['seconds']} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())})")
    print(f"summary: {out / 'summary.json'}")
    print(f"report: {report}")
    return 0


def _load_towers(args: DemoOptions, settings: Settings, weights: Weights) -> tuple[Any, Any, dict]:
    """DINOv2 and CLIP (the random towers built or found first), and the summary's head: what ran, how."""
    if weights.kind == "random":
        weights.dinov2, weights.clip = random_towers()
        print(f"WARNING: {weights.note}", file=sys.stderr)
    else:
        print(f"weights: {weights.note}")
    cache = _compile_cache()
    with quiet_imports():
        import mujoco.mjx  # noqa: F401  (prints at import when warp is absent)
    from sedino_jax.loading import load_clip, load_dinov2

    dino = load_dinov2(weights.dinov2, preset=args.preset)
    clip = load_clip(weights.clip)
    summary: dict[str, Any] = {
        "weights": weights.kind,
        "weights_note": weights.note,
        "quick": bool(args.quick),
        "suite": args.suite,
        "seed": args.seed,
        "settings": dataclasses.asdict(settings),
        "towers": {
            "dinov2": weights.dinov2,
            "clip": weights.clip,
            "aligner": weights.aligner,
            "dinov2_config": dino.config.to_dict(),
            "clip_projection_dim": clip.config.projection_dim,
        },
        "compile_cache": cache,
    }
    return dino, clip, summary


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def environment() -> dict:
    """Devices and library versions of this run."""
    from importlib import metadata

    import jax

    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    devices = jax.devices()
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "backend": jax.default_backend(),
        "devices": [
            d.platform
            if getattr(d, "device_kind", d.platform) == d.platform
            else f"{d.platform}: {d.device_kind}"
            for d in devices
        ],
        "device_count": len(devices),
        "cpu_count": __import__("os").cpu_count(),
        "versions": versions,
    }


def full_scale_commands(suite: str) -> dict[str, list[str]]:
    """The commands that run each part at full scale (real checkpoints, real datasets, GPU-sized counts)."""
    ck = "--dinov2 ~/.cache/sedino/dinov2-b14-reg --clip ~/.cache/sedino/clip-b16"
    return {
        "weights": [
            "sedino convert dinov2 facebook/dinov2-with-registers-base --install --verify",
            "sedino convert clip openai/clip-vit-base-patch16 --install --verify",
        ],
        "worlds": [
            f"sedino env tasks --suite {suite}",
            f"sedino env rollout --suite {suite} --num-envs 1000 --policy expert --episodes 1000 "
            "--json expert.json "
            "--video expert.gif",
        ],
        "aligner": [
            f"sedino train aligner --data coco:/data/coco:train2014 --val-data coco:/data/coco:val2014 {ck} "
            "--out runs/phi --preset throughput",
            f"sedino eval seg --dataset sim --sim-suite {suite} --sim-count 500 {ck} "
            "--aligner runs/phi/aligner "
            "--method all --json seg_sim.json",
            f"sedino eval seg --dataset voc20 --root /data/VOCdevkit/VOC2012 {ck} --aligner runs/phi/aligner "
            "--slide --json seg_voc20.json",
        ],
        "encoder": [
            f'sedino encode frame.png --instruction "put the black bowl on the plate" {ck} '
            "--aligner runs/phi/aligner",
        ],
        "policies": [
            f"sedino collect --suite {suite} --episodes-per-task 50 --cameras agentview --image-size 224 "
            f"--out demos/{suite}",
            f"sedino train policy --demos demos/{suite} --encoder sedino {ck} --aligner runs/phi/aligner "
            "--out runs/policy --steps 20000",
            f"sedino eval policy --checkpoint runs/policy --suite {suite} --episodes 50 --num-envs 500 "
            "--json res/sedino.json --video res/sedino.gif --plots res",
            f"sedino eval policy --policy expert --suite {suite} --episodes 50 --num-envs 500 "
            "--json res/expert.json",
        ],
    }
