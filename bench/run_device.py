"""The one GPU-machine runner: chosen benchmark stages, each under its own time limit, results as JSON.

    python3 bench/run_device.py dinov2 env            # stages by name; `--list` shows them all
    python3 bench/run_device.py all --out /tmp/bench   # every stage ($OUT by default on the device machine)

Each stage runs one benchmark script in a subprocess with a wall-clock limit, so a slow stage cannot starve
the next. Its output goes to OUT/<stage>.log, the script's own JSON (when it writes one) to
OUT/<stage>.json, and OUT/run.json collects, per stage, the command, exit code, seconds and that JSON, with
the card and the library versions, which is what a row of bench/RESULTS.md needs.

The GPU machine has no MuJoCo, no grain and no network. Stages that need them install the cp312 wheels
carried in `wheels/` first (fetch them once where pip works):

    pip download --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 \
      --no-deps -d wheels mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 \
      mujoco-studio-wasm==4.0.1 mujoco-mjx==3.17.0 glfw pyopengl trimesh 'websockets>=13' \
      grain array-record cloudpickle portpicker etils absl-py tensorboardX
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

SITE = "/tmp/site"  # where the carried wheels are installed


@dataclasses.dataclass(frozen=True)
class Stage:
    script: str
    args: tuple[str, ...] = ()
    limit_s: int = 120
    needs_wheels: bool = False
    writes_json: bool = True  # the script takes --json PATH


STAGES = {
    "dinov2": Stage("bench/dinov2.py", ("--variants", "unrolled,split-bf16res"), 220, writes_json=False),
    "clip": Stage(
        "bench/clip.py",
        ("--repeats", "15", "--jax-variants", "bf16", "--skip-highest"),
        100,
        writes_json=False,
    ),
    "sedino": Stage("bench/sedino.py", ("--skip-check", "--extra-size", "0", "--budget-s", "100"), 140),
    "kernels": Stage("bench/pallas_kernels.py", ("--repeats", "10"), 90, writes_json=False),
    "env": Stage(
        "bench/env.py",
        ("--worlds", "1024,4096", "--variants", "64x64 RGB,state only", "--steps", "10", "--repeats", "3"),
        200,
        needs_wheels=True,
    ),
    # LIBERO's suites: 1,024 and 4,096 worlds, state only, 64x64 and 128x128 RGB, CPU MuJoCo in the same run
    **{
        f"env_{suite}": Stage(
            "bench/env.py",
            ("--suite", suite, "--worlds", "1024,4096", "--variants", "state only,64x64 RGB,128x128 RGB",
             "--steps", "10", "--repeats", "3"),
            420,
            needs_wheels=True,
        )
        for suite in ("libero_goal", "libero_10")
    },
    # the scripted expert on LIBERO's suites: 50 held-out layouts per task, random actions in the same program
    **{
        f"libero_expert_{suite}": Stage(
            "bench/libero_expert.py", ("--suite", suite, "--per-task", "50", "--rounds", "1"), 420,
            needs_wheels=True,
        )
        for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    },
    "train_aligner": Stage("bench/train_aligner.py", (), 200, needs_wheels=True),
    "eval_seg": Stage("bench/eval_seg.py", (), 200),
    "eval_policy": Stage("bench/eval_policy.py", (), 300, needs_wheels=True),
    "remote_policy": Stage(
        "bench/remote_policy.py", ("--worlds", "1,8,64", "--steps", "20"), 300, needs_wheels=True
    ),
    # policies that learn: expert, random and the privileged state policy on three suites + the curve
    "policy_learning": Stage(
        "bench/policy_learning.py", ("--setting", "gpu", "--no-image-policies", "--plot", "curve.png"), 600,
        needs_wheels=True,
    ),
    # ... and the image policies (cnn, dino, sedino) on one suite
    "policy_learning_images": Stage(
        "bench/policy_learning.py", ("--setting", "gpu", "--suites", "spatial", "--images-only"), 600,
        needs_wheels=True,
    ),
}


def _device_info() -> dict:
    info: dict = {"date": time.strftime("%Y-%m-%d", time.gmtime())}
    try:
        smi = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        info["gpus"] = [line.strip() for line in smi.stdout.splitlines() if line.strip()]
    except (OSError, subprocess.TimeoutExpired):
        info["gpus"] = []
    for module in ("jax", "flax", "optax", "torch", "transformers"):
        try:
            info[module] = __import__(module).__version__
        except Exception:  # noqa: BLE001 (a missing library is a fact to record, not an error)
            info[module] = None
    try:
        info["commit"] = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except OSError:
        info["commit"] = None
    return info


def _install_wheels() -> str:
    wheels = sorted(Path("wheels").glob("*.whl"))
    if not wheels:
        return "no wheels/ carried: stages that need MuJoCo or grain will fail"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-index",
            "--no-deps",
            "--no-compile",
            "--target",
            SITE,
            *map(str, wheels),
        ],
        capture_output=True,
        text=True,
    )
    return (done.stdout + done.stderr)[-500:] or "installed"


def run_stage(name: str, stage: Stage, out: Path, extra: list[str], wheels_ready: bool) -> dict:
    json_path = out / f"{name}.json"
    command = [sys.executable, stage.script, *stage.args, *extra]
    if stage.writes_json:
        command += ["--json", str(json_path)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(["."] + ([SITE] if stage.needs_wheels and wheels_ready else []))
    print(f"== {time.strftime('%H:%M:%S')} {name}: {' '.join(command)}", flush=True)
    start = time.perf_counter()
    with open(out / f"{name}.log", "w") as log:
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        timer = threading.Timer(stage.limit_s, proc.kill)  # the limit holds even while it prints nothing
        timer.start()
        for line in proc.stdout:  # echo and keep, minus MJX's harmless warp import notice
            if "Failed to import warp" not in line:
                sys.stdout.write(line)
                log.write(line)
        rc = proc.wait()
        timed_out = not timer.is_alive()
        timer.cancel()
    seconds = time.perf_counter() - start
    if timed_out:
        rc = 124
    result = {"command": " ".join(command), "rc": rc, "seconds": round(seconds, 1)}
    if json_path.is_file():
        try:
            result["result"] = json.loads(json_path.read_text())
        except json.JSONDecodeError:
            result["result"] = None
    return result


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stages", nargs="*", help=f"stage names, or 'all' ({', '.join(STAGES)})")
    parser.add_argument("--out", default=os.environ.get("OUT", "/tmp/bench"), help="results folder ($OUT)")
    parser.add_argument("--list", action="store_true", help="list the stages and exit")
    parser.add_argument(
        "--limit", action="append", default=[], metavar="STAGE=SECONDS", help="override a stage's time limit"
    )
    parser.add_argument(
        "--arg",
        action="append",
        default=[],
        metavar="STAGE=ARGS",
        help="extra arguments for a stage's script, e.g. --arg 'env=--worlds 4096 --variants \"64x64 RGB\"'",
    )
    args = parser.parse_args()
    if args.list or not args.stages:
        for name, stage in STAGES.items():
            print(f"{name:14s} {stage.limit_s:4d} s  {stage.script} {' '.join(stage.args)}")
        return 0
    names = list(STAGES) if args.stages == ["all"] else args.stages
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        parser.error(f"unknown stage(s) {unknown}; expected some of {', '.join(STAGES)} or 'all'")
    limits = dict(item.split("=", 1) for item in args.limit)
    extras = {}
    for item in args.arg:
        stage_name, _, rest = item.partition("=")
        extras[stage_name] = shlex.split(rest)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"device": _device_info(), "stages": {}}
    print(json.dumps(report["device"]), flush=True)
    wheels_ready = False
    if any(STAGES[n].needs_wheels for n in names):
        print(_install_wheels(), flush=True)
        wheels_ready = True
    for name in names:
        stage = STAGES[name]
        if name in limits:
            stage = dataclasses.replace(stage, limit_s=int(limits[name]))
        report["stages"][name] = run_stage(name, stage, out, extras.get(name, []), wheels_ready)
        (out / "run.json").write_text(json.dumps(report, indent=2) + "\n")  # after every stage: nothing lost
    print(f"== done; results in {out / 'run.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
