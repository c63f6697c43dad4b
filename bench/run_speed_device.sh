#!/usr/bin/env bash
# The two speed targets of issues 2 and 5 in one device call (< 600 s), each stage under its own time limit:
# DINOv2 B/14 at 224 (variants, parity against PyTorch fp32, GPU kernel tables at the largest batch,
# optimised HLO), then the environment with the fused ray caster, against mjx.ray and CPU MuJoCo.
# Carry wheels/ (see run_all_device.sh). Usage: bash bench/run_speed_device.sh
set -o pipefail
OUTDIR=${OUT:-/tmp}
export PYTHONUNBUFFERED=1 PYTHONPATH=. JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
stage() { echo "== $(date -u +%T) $1"; }
quiet() { grep -v "Failed to import"; }
stage dinov2
timeout "${T_DINOV2:-270}" python3 bench/dinov2.py --batches "${DINOV2_BATCHES:-1,64,256}" \
  --variants "${DINOV2_VARIANTS:-unrolled,split-bf16res}" --profile /tmp/prof_dinov2 \
  2>&1 | quiet | tee "$OUTDIR/dinov2.log"
stage env
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site wheels/*.whl 2>&1 | tail -2
env_bench() { PYTHONPATH=.:/tmp/site timeout "$1" python3 bench/env.py --steps 10 --repeats 3 "${@:2}" 2>&1 | quiet; }
env_bench "${T_ENV1:-160}" --worlds 1024,4096 --variants "64x64 RGB,state only" --json "$OUTDIR/env1.json" \
  | tee "$OUTDIR/env1.log"
env_bench "${T_ENV2:-70}" --worlds 4096 --variants "224x224 RGB" --cpu-worlds "" --json "$OUTDIR/env2.json" \
  | tee "$OUTDIR/env2.log"
env_bench "${T_ENV3:-50}" --worlds 1024 --variants "64x64 RGB (mjx.ray)" --cpu-worlds "" --json "$OUTDIR/env3.json" \
  | tee "$OUTDIR/env3.log"
stage done
