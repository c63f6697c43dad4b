#!/usr/bin/env bash
# One device call: install the carried MuJoCo wheels, then the expert's 100-seed success on all 40 tasks and the
# throughput table (bench/env.py). Usage on the GPU machine: bash bench/run_env_device.sh [extra bench/env.py args]
set -o pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site wheels/*.whl 2>&1 | tail -2 || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
export PYTHONUNBUFFERED=1 XLA_FLAGS=--xla_gpu_triton_gemm_any=true JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
OUTDIR=${OUT:-/tmp}
PYTHONPATH=.:/tmp/site python3 bench/env.py --json "$OUTDIR/env_bench.json" "$@" 2>&1 | grep -v "Failed to import" | tee "$OUTDIR/env_bench.log"
