"""A batched MJX tabletop manipulation benchmark with language-instructed tasks."""

from __future__ import annotations

import contextlib
import io
import sys

from sedino_jax.log import get_logger

_NOISE = ("Failed to import warp", "Failed to import mujoco_warp")


def _import_mjx_quietly() -> None:
    """mujoco-mjx prints 'Failed to import warp' at import when warp (an optional GPU renderer backend) is
    absent, which reads as a failure; import it once here with those lines dropped (others pass through)."""
    if "mujoco.mjx" in sys.modules:
        return
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer):
            import mujoco.mjx  # noqa: F401
    except ImportError:
        pass  # reported where the simulator is used, with the install hint
    finally:
        for line in buffer.getvalue().splitlines():
            if not line.startswith(_NOISE):
                get_logger(__name__).info(line)


_import_mjx_quietly()

# LIBERO's suites register their env class with TabletopEnv
from sedino_jax.sim import libero_env  # noqa: E402, F401
