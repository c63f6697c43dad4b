"""BDDL goal predicates of one world, in JAX, from positions and joint angles (the LIBERO suites' success).

- On(a, b): a rests on b. b is an object (its footprint: its collision box), a fixture's surface region (the
  cabinet's top side, the stove's cook region, the rack's shelf; a box of zero height at the surface) or a
  table region (a rectangle at z = 0). Holds when a's centre is above the region's bottom, a's xy lies
  inside the region's xy extents (in the region's frame), a's bottom touches the region's vertical extent
  (within ON_TOLERANCE: LIBERO's contact test), and a is at rest (speed < REST_SPEED).
- In(a, r): a's centre lies inside r's box (in r's frame; LIBERO lowers the floor by 1 cm), a at rest.
- Open / Close: the articulated joint's opening past LIBERO's thresholds: drawers open beyond 0.14 m
  (LIBERO: slide qpos < -0.14) and close below 0.005 m; the microwave door opens beyond 1.3 rad and closes
  below 0.005 rad.
- TurnOn / TurnOff: the stove knob at >= 0.5 rad (LIBERO's turn-on range starts there) / below 0.005 rad.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

NONE, ON, IN, OPEN, CLOSE, TURNON, TURNOFF = range(7)
KINDS = {"on": ON, "in": IN, "open": OPEN, "close": CLOSE, "turnon": TURNON, "turnoff": TURNOFF}
ON_TOLERANCE = 0.015  # m between a's bottom and the supporting extent
IN_FLOOR_SLACK = 0.01  # m, as LIBERO's in_box
REST_SPEED = 0.05  # m/s
DRAWER_OPEN, DRAWER_CLOSED = 0.14, 0.005  # m
DOOR_OPEN, DOOR_CLOSED = 1.3, 0.005  # rad
KNOB_ON, KNOB_OFF = 0.5, 0.005  # rad


def local_point(point: jax.Array, frame_pos: jax.Array, frame_mat: jax.Array, centre: jax.Array) -> jax.Array:
    """(3,) `point` relative to the region centre `centre` (given in the frame), in the frame's axes."""
    return frame_mat.T @ (point - frame_pos) - centre


def on(
    pos: jax.Array,
    half_z: jax.Array,
    speed: jax.Array,
    frame_pos: jax.Array,
    frame_mat: jax.Array,
    centre: jax.Array,
    half: jax.Array,
) -> jax.Array:
    """On(a, region): `pos` (3,) a's centre, `half_z` () a's half height, `speed` () its speed; the region is
    `centre` (3,) and `half` (3,) in the frame (`frame_pos` (3,), `frame_mat` (3, 3))."""
    rel = local_point(pos, frame_pos, frame_mat, centre)
    region_z = frame_pos[2] + (frame_mat @ centre)[2]
    bottom = pos[2] - half_z
    above = pos[2] > region_z - half[2]  # above the target's bottom: a box sunk into a bowl counts, as LIBERO
    inside_xy = jnp.all(jnp.abs(rel[:2]) <= half[:2])
    touching = (bottom <= region_z + half[2] + ON_TOLERANCE) & (bottom >= region_z - half[2] - ON_TOLERANCE)
    return above & inside_xy & touching & (speed < REST_SPEED)


def inside(
    pos: jax.Array,
    speed: jax.Array,
    frame_pos: jax.Array,
    frame_mat: jax.Array,
    centre: jax.Array,
    half: jax.Array,
) -> jax.Array:
    """In(a, region): a's centre `pos` (3,) inside the region's box, a at rest."""
    rel = local_point(pos, frame_pos, frame_mat, centre)
    lower = -half - jnp.asarray([0.0, 0.0, IN_FLOOR_SLACK])
    return jnp.all(rel > lower) & jnp.all(rel < half) & (speed < REST_SPEED)


def joint(kind: jax.Array, q: jax.Array, is_door: jax.Array) -> jax.Array:
    """Open / Close / TurnOn / TurnOff of a joint at `q` (drawer opening in m, door or knob angle in rad)."""
    open_at = jnp.where(is_door, DOOR_OPEN, DRAWER_OPEN)
    closed_at = jnp.where(is_door, DOOR_CLOSED, DRAWER_CLOSED)
    return jnp.select(
        [kind == OPEN, kind == CLOSE, kind == TURNON, kind == TURNOFF],
        [q > open_at, q < closed_at, q >= KNOB_ON, q < KNOB_OFF],
        default=False,
    )
