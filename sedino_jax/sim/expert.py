"""A scripted expert for every task, from the privileged simulator state: a small phase machine per goal.

PLACE: hover over the object with the fingers across its narrow side, descend, close, lift, carry the object
over its target point, lower it until it almost touches the table (or, when something under it holds it up,
such as a plate, for at most LOWER_MAX_STEPS), open, retreat. If the fingers close on
nothing while carrying, it starts the goal again. OPEN: straddle the drawer handle, close, pull, open,
retreat.
CLOSE: lower the closed fingers behind the handle and push. The expert commands the same 5-D actions as a
policy; it reads only the simulator state (object poses, drawer joint, controller target).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.sim import scene, tasks
from sedino_jax.sim.env import State, TabletopEnv

HOVER_Z, CARRY_Z = 0.15, 0.17
GRASP_MIN_Z = 0.03  # lowest TCP height: the finger tips then clear the table by ~2 mm
CLOSE_STEPS, OPEN_STEPS = 6, 4
LOWER_MAX_STEPS = 30  # ~2.5x a free descent; a bowl set on a plate can stay >= 12 mm above its rest height


class ExpertState(NamedTuple):
    goal: jax.Array  # () int32 index of the goal being worked on
    phase: jax.Array  # () int32
    timer: jax.Array  # () int32 steps spent in this phase


def init(state: State | None = None) -> ExpertState:
    zero = jnp.zeros((), jnp.int32)
    return ExpertState(zero, zero, zero)


def _wrap(angle: jax.Array, period: float) -> jax.Array:
    return (angle + period / 2) % period - period / 2


class _Phases(NamedTuple):
    """The script of one goal kind, one row per phase (8; unused phases pad the kinds with fewer)."""

    targets: jax.Array  # (8, 3) TCP target position
    grip: jax.Array  # (8,) float32: -1 open, 1 closed
    speed: jax.Array  # (8,) the largest action per translation axis
    done: jax.Array  # (8,) bool: the phase's exit condition, in the present state


def _above(xy: jax.Array, z: jax.Array | float) -> jax.Array:
    """(3,) the point at height z over xy (2,)."""
    return jnp.concatenate([xy, jnp.reshape(z, (1,))])


def _place_phases(env: TabletopEnv, state: State, task: jax.Array, g: jax.Array, tcp: jax.Array,
                  tcp_yaw: jax.Array, timer: jax.Array) -> tuple[_Phases, jax.Array]:
    """PLACE (goal `g` of `task`): the phases, and the (8,) TCP yaw of each (the grasp's, then the present
    target's once the object is set down)."""
    data, info, tb = state.data, state.info, env.tables
    slot_pos, slot_yaw, _ = env.slot_state(data)
    obj = tb.goal_obj[task, g]
    p_obj, y_obj = slot_pos[obj], slot_yaw[obj]
    rest_z = jnp.asarray([h[2] for _, h, _ in scene.MOVABLE.values()])[obj]
    centres, _ = tasks.goal_regions(tb, task, env.receptacle_xy(data))
    place_xy = centres[g] + tb.goal_place[task, g]
    # the fingers close across the hull's narrow side (box_2 is oblong, the others square)
    oblong = jnp.asarray([h[0] != h[1] for _, h, _ in scene.MOVABLE.values()])[obj]
    grasp_yaw = jnp.where(oblong, _wrap(y_obj - np.pi / 2, np.pi), _wrap(y_obj - np.pi / 2, np.pi / 2))
    grasp_z = jnp.maximum(p_obj[2], GRASP_MIN_Z)
    held_offset = tcp - p_obj  # keeps the object's (not the TCP's) xy on the place point while carrying
    carry_xy = place_xy + held_offset[:2]
    lower_z = tcp[2] - (p_obj[2] - rest_z) + 0.008
    targets = jnp.stack(
        [
            _above(p_obj[:2], HOVER_Z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2] + held_offset[:2], CARRY_Z),
            _above(carry_xy, CARRY_Z),
            _above(carry_xy, lower_z),
            tcp,
            _above(tcp[:2], CARRY_Z),
        ]
    )
    grip = jnp.asarray([-1, -1, 1, 1, 1, 1, -1, -1], jnp.float32)
    speed = jnp.asarray([1.0, 0.5, 0.0, 0.6, 1.0, 0.4, 0.0, 0.6])
    xy_err = lambda xy: jnp.linalg.norm(tcp[:2] - xy)  # noqa: E731
    yaw_ok = jnp.abs(_wrap(tcp_yaw - grasp_yaw, 2 * np.pi)) < 0.06
    done = jnp.stack(
        [
            (xy_err(p_obj[:2]) < 0.008) & yaw_ok & (jnp.abs(tcp[2] - HOVER_Z) < 0.03),
            (xy_err(p_obj[:2]) < 0.01) & (jnp.abs(tcp[2] - grasp_z) < 0.006),
            timer >= CLOSE_STEPS,
            tcp[2] > CARRY_Z - 0.02,
            jnp.linalg.norm(p_obj[:2] - place_xy) < 0.01,
            (p_obj[2] - rest_z < 0.012) | (timer >= LOWER_MAX_STEPS),
            timer >= OPEN_STEPS,
            tcp[2] > CARRY_Z - 0.03,
        ]
    )
    yaw = jnp.where(jnp.arange(8) < 6, grasp_yaw, info["target_yaw"])
    return _Phases(targets, grip, speed, done), yaw


def _open_phases(tcp: jax.Array, tcp_yaw: jax.Array, handle: jax.Array, opening: jax.Array,
                 shut_x: jax.Array, timer: jax.Array) -> _Phases:
    """OPEN: straddle the handle (3,), close, pull past DRAWER_OPEN from the shut x, open, retreat."""
    targets = jnp.stack(
        [
            _above(handle[:2], HOVER_Z),
            handle,
            handle,
            jnp.stack([shut_x - tasks.DRAWER_OPEN - 0.03, handle[1], handle[2]]),
            tcp,
            _above(tcp[:2], HOVER_Z),
            tcp,
            tcp,
        ]
    )
    grip = jnp.asarray([-1, -1, 1, 1, -1, -1, -1, -1], jnp.float32)
    speed = jnp.asarray([1.0, 0.5, 0.0, 0.4, 0.0, 0.6, 0.0, 0.0])
    xy_err = lambda xy: jnp.linalg.norm(tcp[:2] - xy)  # noqa: E731
    done = jnp.stack(
        [
            (xy_err(handle[:2]) < 0.006)
            & (jnp.abs(_wrap(tcp_yaw, 2 * np.pi)) < 0.05)
            & (jnp.abs(tcp[2] - HOVER_Z) < 0.03),
            jnp.abs(tcp[2] - handle[2]) < 0.006,
            timer >= CLOSE_STEPS,
            opening > tasks.DRAWER_OPEN + 0.015,
            timer >= OPEN_STEPS,
            tcp[2] > HOVER_Z - 0.03,
            True,
            True,
        ]
    )
    return _Phases(targets, grip, speed, done)


def _close_phases(tcp: jax.Array, tcp_yaw: jax.Array, handle: jax.Array, opening: jax.Array,
                  shut_x: jax.Array) -> _Phases:
    """CLOSE: lower the closed fingers behind the handle (3,) and push it past the shut x."""
    behind = jnp.stack([handle[0] - 0.045, handle[1], handle[2]])
    targets = jnp.stack(
        [
            _above(behind[:2], HOVER_Z),
            behind,
            jnp.stack([shut_x + 0.02, handle[1], handle[2]]),
            _above(tcp[:2] - jnp.array([0.03, 0.0]), HOVER_Z),
            tcp,
            tcp,
            tcp,
            tcp,
        ]
    )
    grip = jnp.ones(8, jnp.float32)
    speed = jnp.asarray([1.0, 0.6, 0.4, 0.6, 0.0, 0.0, 0.0, 0.0])
    xy_err = lambda xy: jnp.linalg.norm(tcp[:2] - xy)  # noqa: E731
    done = jnp.stack(
        [
            (xy_err(behind[:2]) < 0.008)
            & (jnp.abs(_wrap(tcp_yaw, 2 * np.pi)) < 0.05)
            & (jnp.abs(tcp[2] - HOVER_Z) < 0.03),
            jnp.abs(tcp[2] - handle[2]) < 0.008,
            opening < tasks.DRAWER_CLOSED - 0.007,
            tcp[2] > HOVER_Z - 0.03,
            True,
            True,
            True,
            True,
        ]
    )
    return _Phases(targets, grip, speed, done)


def act(env: TabletopEnv, state: State, es: ExpertState) -> tuple[jax.Array, ExpertState]:
    """(5,) action and the next expert state for one world."""
    data, info, tb = state.data, state.info, env.tables
    task = info["task_id"]
    g = jnp.minimum(es.goal, tasks.MAX_GOALS - 1)
    kind = jnp.where(es.goal < tasks.MAX_GOALS, tb.goal_kind[task, g], tasks.NONE)
    tcp, tcp_yaw = env.tcp_pose(data)
    fingers = jnp.mean(data.qpos[env.finger_qpos])  # 0 open .. FINGER_OPEN_HALF_GAP closed
    empty = fingers > scene.FINGER_OPEN_HALF_GAP - 0.006  # closed on nothing

    place, place_yaw = _place_phases(env, state, task, g, tcp, tcp_yaw, es.timer)
    dropped = (es.phase >= 3) & (es.phase <= 5) & empty
    # the drawer: the handle's x when the drawer is shut, and its present position
    handle = data.geom_xpos[env.handle_geom]
    opening = env.drawer_opening(data)
    shut_x = handle[0] + opening
    drawer_open = _open_phases(tcp, tcp_yaw, handle, opening, shut_x, es.timer)
    drawer_close = _close_phases(tcp, tcp_yaw, handle, opening, shut_x)
    n_phases = jnp.asarray([0, 8, 6, 4])[kind]

    p = jnp.minimum(es.phase, 7)
    is_place, is_open = kind == tasks.PLACE, kind == tasks.OPEN
    pick = lambda a, b, c: jnp.where(is_place, a, jnp.where(is_open, b, c))  # noqa: E731
    target = pick(place.targets[p], drawer_open.targets[p], drawer_close.targets[p])
    yaw = pick(place_yaw[p], 0.0, 0.0)
    grip = pick(place.grip[p], drawer_open.grip[p], drawer_close.grip[p])
    speed = pick(place.speed[p], drawer_open.speed[p], drawer_close.speed[p])
    done_phase = pick(place.done[p], drawer_open.done[p], drawer_close.done[p])

    scale = jnp.asarray([env.config.pos_scale] * 3)
    move = jnp.clip((target - info["target_pos"]) / scale, -speed, speed)
    turn = jnp.clip(_wrap(yaw - info["target_yaw"], 2 * np.pi) / env.config.yaw_scale, -1.0, 1.0)
    action = jnp.concatenate([move, jnp.stack([turn, grip])])
    idle = kind == tasks.NONE
    action = jnp.where(idle, jnp.asarray([0.0, 0.0, 0.0, 0.0, -1.0]), action)

    # ---- phase bookkeeping
    next_phase = jnp.where(done_phase, es.phase + 1, es.phase)
    next_phase = jnp.where(is_place & dropped, 0, next_phase)
    goal_done = next_phase >= n_phases
    new_goal = jnp.where(goal_done & ~idle, es.goal + 1, es.goal)
    next_phase = jnp.where(goal_done, 0, next_phase)
    timer = jnp.where(next_phase == es.phase, es.timer + 1, 0)
    return action, ExpertState(
        new_goal.astype(jnp.int32), next_phase.astype(jnp.int32), timer.astype(jnp.int32)
    )
