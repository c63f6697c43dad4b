#!/usr/bin/env bash
# Every GPU benchmark in one device call (< 600 s), each stage under its own time limit so that a slow stage
# cannot starve the next; logs and JSON go to $OUT. Needs the MuJoCo wheels in wheels/ (carry=["wheels"]) for
# the environment stage (the GPU machine has no MuJoCo and no network). Fetch them once, where pip works:
#   pip download --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 --no-deps -d wheels \
#     mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-studio-wasm==4.0.1 mujoco-mjx==3.17.0 \
#     glfw pyopengl trimesh 'websockets>=13'
# Usage: bash bench/run_all_device.sh   (stage limits: T_DINOV2, T_CLIP, T_SEDINO, T_ENV seconds)
set -o pipefail
OUTDIR=${OUT:-/tmp}
export PYTHONUNBUFFERED=1 PYTHONPATH=. JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
stage() { echo "== $(date -u +%T) $1"; }
stage dinov2
timeout "${T_DINOV2:-220}" python3 bench/dinov2.py --variants unrolled,split-bf16res 2>&1 | grep -v "Failed to import" | tee "$OUTDIR/dinov2.log"
stage clip
timeout "${T_CLIP:-100}" python3 bench/clip.py --repeats 15 --jax-variants bf16 --skip-highest 2>&1 | tee "$OUTDIR/clip.log"
stage sedino
timeout "${T_SEDINO:-140}" python3 bench/sedino.py --skip-check --extra-size 0 --budget-s 100 --json "$OUTDIR/sedino.json" \
  2>&1 | tee "$OUTDIR/sedino.log"
stage env
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site wheels/*.whl 2>&1 | tail -2
PYTHONPATH=.:/tmp/site timeout "${T_ENV:-165}" python3 bench/env.py --worlds 1024 --variants "64x64 RGB,state only" --expert 100 \
  --expert-after 1 --steps 10 --repeats 3 --json "$OUTDIR/env_bench.json" 2>&1 | grep -v "Failed to import" \
  | tee "$OUTDIR/env_bench.log"
stage done
