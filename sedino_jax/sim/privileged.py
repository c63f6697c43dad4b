"""The privileged low-dimensional state of a tabletop world, read from the env `State`: what the `state`
policy encoder sees and what demonstrations record per step (privileged: a real robot has no such reading).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

# One token per object the tasks act on: the 5 movable slots (tasks.SLOTS), the 3 receptacles
# (tasks.RECEPTACLES), the drawer handle, then the controller's end-effector target.
# Fields per token: x, y, z, sin(yaw), cos(yaw), extra (the drawer's opening on the drawer token, the
# gripper command's last value is not state and is not stored; 0 elsewhere).
STATE_TOKENS = 10
STATE_FIELDS = 6
STATE_NAMES = (
    "bowl_1",
    "bowl_2",
    "mug",
    "box_1",
    "box_2",
    "plate",
    "basket",
    "cabinet",
    "drawer_handle",
    "tcp_target",
)


def state_tokens(env: Any, state: Any) -> jax.Array:
    """(STATE_TOKENS, STATE_FIELDS) privileged state of one world, read from the env `State`: each movable
    object's position and yaw, the receptacles' positions (z 0, yaw 0), the drawer handle's position and the
    drawer's opening, and the controller's end-effector target (position, yaw)."""
    data, info = state.data, state.info
    pos, yaw, _ = env.slot_state(data)  # (5, 3), (5,)
    rec = env.receptacle_xy(data)  # (3, 2)
    handle = data.geom_xpos[env.handle_geom]  # (3,)
    opening = env.drawer_opening(data)

    def row(p, y, extra):
        return jnp.concatenate([p, jnp.stack([jnp.sin(y), jnp.cos(y), extra])])

    zero = jnp.zeros((), jnp.float32)
    rows = [row(pos[k], yaw[k], zero) for k in range(pos.shape[0])]
    rows += [row(jnp.concatenate([rec[k], zero[None]]), zero, zero) for k in range(rec.shape[0])]
    rows.append(row(handle, zero, opening))
    rows.append(row(info["target_pos"], info["target_yaw"], zero))
    return jnp.stack(rows).astype(jnp.float32)  # (10, 6)
