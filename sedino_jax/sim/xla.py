"""`jit` for programs that reset or step MJX worlds: `jax.jit` with the CPU compiler tuned for physics."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

# LLVM at -O1 instead of XLA:CPU's default -O2. MJX's step is many small loops (the constraint solver, the
# collision pairs) over a few worlds; -O2's vectorised code for them runs several times slower on the CPU
# and takes no less time to compile (bench/cpu_physics.py measures both). GPUs keep their defaults.
CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def jit(fun: Callable, **kwargs: Any) -> Callable:
    """`jax.jit(fun, **kwargs)`, plus `CPU_COMPILER_OPTIONS` when the default backend is the CPU (unless the
    caller passes its own `compiler_options`)."""
    if jax.default_backend() == "cpu":
        kwargs.setdefault("compiler_options", CPU_COMPILER_OPTIONS)
    return jax.jit(fun, **kwargs)
