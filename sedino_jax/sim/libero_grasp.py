"""How the LIBERO expert takes hold of an object: pushed or grasped (`is_pushed`), and from which side
(`grasp_yaw`: across the narrow side; of a square footprint's two, the side whose open fingers land clear of
the neighbours, `fingers_blocked`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.sim import scene
from sedino_jax.sim.expert import _wrap

FINGER_MARGIN = 0.012  # m around a neighbour's footprint that an open finger (radius 8 mm) keeps clear of
PUSH_MIN_HALF = 0.045  # m: objects whose narrow half width exceeds this are pushed (open fingers: 0.047)

# the objects around: positions (M, 3), yaws (M,), collision half extents (M, 3), which count (M,)
Neighbours = tuple[jax.Array, jax.Array, jax.Array, jax.Array]


def is_pushed(half: jax.Array) -> jax.Array:
    """Whether an object of collision half extents `half` (..., 3) is pushed, not grasped: its narrow side is
    wider than the open fingers."""
    return jnp.minimum(half[..., 0], half[..., 1]) > PUSH_MIN_HALF


def fingers_blocked(p_obj: jax.Array, yaw: float | jax.Array, neighbours: Neighbours) -> jax.Array:
    """() how many of the two open fingers, at wrist yaw `yaw` over `p_obj` (3,), come down inside a
    neighbour's footprint (`neighbours`: positions (M, 3), yaws (M,), half extents (M, 3), mask (M,))."""
    pos, yaws, halves, mask = neighbours
    side = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])  # (2,) the gripper's y: the fingers' line
    fingers = p_obj[:2] + jnp.array([[1.0], [-1.0]]) * scene.FINGER_OPEN_HALF_GAP * side  # (2, 2)
    rel = fingers[:, None] - pos[None, :, :2]  # (2, M, 2)
    c, s = jnp.cos(yaws), jnp.sin(yaws)
    local = jnp.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    inside = jnp.all(jnp.abs(local) < halves[None, :, :2] + FINGER_MARGIN, -1) & mask[None]  # (2, M)
    return jnp.sum(inside)


def grasp_yaw(
    p_obj: jax.Array, y_obj: float | jax.Array, half: jax.Array, neighbours: Neighbours
) -> jax.Array:
    """The fingers close across the box's narrow side (along the gripper's y at yaw 0, as sim/expert.py). A
    square footprint (a bowl, a can, a mug) has two such sides: the one whose fingers land clear of the
    neighbours (the plate beside a bowl), the first on a tie."""
    square = jnp.abs(half[0] - half[1]) < 1e-3
    first = jnp.where(half[0] > half[1], _wrap(y_obj, np.pi), _wrap(y_obj - np.pi / 2, np.pi))
    first = jnp.where(square, _wrap(y_obj - np.pi / 2, np.pi / 2), first)
    second = _wrap(first + np.pi / 2, np.pi)
    better = fingers_blocked(p_obj, second, neighbours) < fingers_blocked(p_obj, first, neighbours)
    return jnp.where(square & better, second, first)
