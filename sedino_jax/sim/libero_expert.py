"""The scripted expert of the LIBERO suites (LiberoEnv), driven by the task's BDDL goal predicates.

It works through the task's plan (`tables.plan_*`: the goals, Open and TurnOn first, Close and TurnOff last,
each placement into a closed drawer preceded by opening it), one step after the other; a step that already
holds when its turn comes is skipped. Each step is a phase machine of at most PHASES phases, picked by its
predicate and what it acts on:
- PLACE (On / In): hover over the object with the fingers across its narrow side (of a square footprint's
  two, the one whose fingers land clear of the neighbours), descend to its centre, close, lift, carry its
  centre over the target's centre (the region's centre in its body's frame), lower it until its bottom is
  just over the support surface (or it stops descending), open, retreat. Fingers that close on nothing while
  carrying start the step again.
- PUSH (On of an object wider than the open fingers, LIBERO's plate): set the open fingers behind it,
  across the line to the target, push it there, retreat; the push starts again when it slides off the line.
- OPEN / CLOSE a drawer: straddle its handle with the fingers across the pull direction, close, pull past
  LIBERO's open threshold, open, retreat / push the handle in with the closed fingers until shut.
- CLOSE the microwave door: set the closed fingers outside the open door and push it shut along its arc.
- TURNON / TURNOFF the stove knob: straddle the knob's grip, close, twist the wrist, open, retreat.
Opening a door is not scripted (none of the four suites needs it); the expert then idles, and the task fails.
The expert reads only the simulator state (object poses, joint frames and positions, controller target) and
commands the same 5-D actions as a policy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.sim import goals, libero_grasp, scene
from sedino_jax.sim.env import State
from sedino_jax.sim.expert import CLOSE_STEPS, GRASP_MIN_Z, OPEN_STEPS, _above, _wrap

HOVER_Z = 0.16  # lowest hover height
FINGER_CLEAR = 0.045  # m from the TCP down past the finger tips, with a margin: hovers clear a top by it
CARRY_CLEARANCE = 0.06  # m between the carried object's bottom and the highest target surface
CARRY_MIN_Z = 0.2
RELEASE_GAP = 0.006  # m between the object's bottom and the support surface when the fingers open
LOWER_MAX_STEPS = 30  # the object stopped descending (a floor under it): open anyway
STUCK_STEPS = 60  # a phase that has not ended after this many steps starts its step again
PHASES = 8
PUSH_Z = GRASP_MIN_Z  # TCP height while pushing: the finger tips just over the table
PUSH_BEHIND = 0.025  # m between the object's edge and the fingers before a push
PUSH_LEAD = 0.03  # m the push leads the contact point, on the line from the object to the goal
TWIST = 0.9  # rad the wrist turns on a knob
DOOR_RADIUS = 0.18  # m from the hinge where the fingers push the door
DOOR_LEAD = 0.35  # rad the push point leads the door's angle
PLACE, PUSH, OPEN_DRAWER, CLOSE_DRAWER, CLOSE_DOOR, TURN_ON, TURN_OFF, IDLE = range(8)
N_PHASES = np.array([8, 4, 6, 4, 4, 6, 6, 0])


class ExpertState(NamedTuple):
    goal: jax.Array  # () int32 index of the plan step being worked on
    phase: jax.Array  # () int32
    timer: jax.Array  # () int32 steps spent in this phase
    carry_floor: jax.Array  # () float32 lowest carry height: 5 cm over where the object was grasped


def init(state: State | None = None) -> ExpertState:
    zero = jnp.zeros((), jnp.int32)
    return ExpertState(zero, zero, zero, jnp.zeros((), jnp.float32))


class _Motion(NamedTuple):
    """One motion's script, a row per phase (PHASES; the motions with fewer pad)."""

    targets: jax.Array  # (8, 3) TCP target position
    yaw: jax.Array  # (8,) TCP target yaw
    grip: jax.Array  # (8,) -1 open, 1 closed
    speed: jax.Array  # (8,) the largest action per translation axis
    done: jax.Array  # (8,) bool: the phase's exit condition, in the present state
    restart: jax.Array  # () bool: start the step again (the object dropped or slid off)


def _pad(rows: list, fill) -> jax.Array:
    rows = [jnp.asarray(r, jnp.float32) for r in rows]
    return jnp.stack(rows + [jnp.asarray(fill, jnp.float32)] * (PHASES - len(rows)))


def _motion(targets, yaw, grip, speed, done, restart=False) -> _Motion:
    return _Motion(
        _pad(targets, targets[-1]),
        _pad(yaw, yaw[-1]),
        _pad(grip, grip[-1]),
        _pad(speed, 0.0),
        jnp.stack([jnp.asarray(d, bool) for d in done] + [jnp.asarray(True)] * (PHASES - len(done))),
        jnp.asarray(restart, bool),
    )


class _Scene(NamedTuple):
    """What every motion reads of the present state."""

    tcp: jax.Array  # (3,)
    tcp_yaw: jax.Array  # ()
    target_yaw: jax.Array  # () the controller's yaw target
    target_pos: jax.Array  # (3,) the controller's position target
    hover_z: jax.Array  # () TCP height at which the fingers clear every object's top
    timer: jax.Array  # () steps in this phase
    phase: jax.Array  # ()


def _yaw_ok(sc: _Scene, yaw) -> jax.Array:
    return jnp.abs(_wrap(sc.tcp_yaw - yaw, 2 * np.pi)) < 0.06


def _at(sc: _Scene, point, xy_tol: float, z_tol: float) -> jax.Array:
    return (jnp.linalg.norm(sc.tcp[:2] - point[:2]) < xy_tol) & (jnp.abs(sc.tcp[2] - point[2]) < z_tol)


def _place(env, sc: _Scene, p_obj, y_obj, half, region, surface, empty, carry_floor, clear_top,
           neighbours) -> _Motion:
    grasp_yaw = libero_grasp.grasp_yaw(p_obj, y_obj, half, neighbours)
    tcp = sc.tcp
    grasp_z = jnp.maximum(p_obj[2], GRASP_MIN_Z)
    hover_z = jnp.maximum(sc.hover_z, grasp_z + 0.08)  # over an object standing on a cabinet or a box
    held_offset = tcp - p_obj  # keeps the object's (not the TCP's) xy on the place point while carrying
    carry_xy = region[:2] + held_offset[:2]
    rest_z = surface + half[2] + RELEASE_GAP  # object centre height at release
    carry_z = jnp.maximum(CARRY_MIN_Z, jnp.maximum(surface, 0.0) + CARRY_CLEARANCE + half[2] + held_offset[2])
    carry_z = jnp.maximum(carry_z, clear_top + 0.02 + half[2] + held_offset[2])  # over the other things
    carry_z = jnp.minimum(jnp.maximum(carry_z, carry_floor), env.workspace_hi[2] - 0.01)
    lower_z = tcp[2] - (p_obj[2] - rest_z)
    xy_err = jnp.linalg.norm(tcp[:2] - p_obj[:2])
    return _motion(
        [
            _above(p_obj[:2], hover_z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2] + held_offset[:2], carry_z),
            _above(carry_xy, carry_z),
            _above(carry_xy, lower_z),
            tcp,
            _above(tcp[:2], carry_z),
        ],
        [grasp_yaw] * 6 + [sc.target_yaw] * 2,
        [-1, -1, 1, 1, 1, 1, -1, -1],
        [1.0, 0.5, 0.0, 0.6, 1.0, 0.4, 0.0, 0.6],
        [
            (xy_err < 0.008) & _yaw_ok(sc, grasp_yaw) & (jnp.abs(tcp[2] - hover_z) < 0.03),
            (xy_err < 0.01) & (jnp.abs(tcp[2] - grasp_z) < 0.006),
            sc.timer >= CLOSE_STEPS,
            tcp[2] > carry_z - 0.02,
            jnp.linalg.norm(p_obj[:2] - region[:2]) < 0.01,
            (p_obj[2] - rest_z < 0.006) | (sc.timer >= LOWER_MAX_STEPS),
            sc.timer >= OPEN_STEPS,
            tcp[2] > carry_z - 0.03,
        ],
        restart=(sc.phase >= 3) & (sc.phase <= 5) & empty,
    )


def _push(sc: _Scene, p_obj, half, region) -> _Motion:
    """PUSH: the open fingers side by side behind the object (3,), across the line to the region's centre
    (3,), then a push whose controller target leads the TCP itself (not the controller's target, which would
    stop where the object resists), so the push force grows until the object slides."""
    radius = jnp.maximum(half[0], half[1])
    to_goal = region[:2] - p_obj[:2]
    u = to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-6)  # (2,) push direction
    across = _wrap(jnp.arctan2(u[1], u[0]), np.pi)  # the gripper's x along the push: both fingers touch
    behind = p_obj[:2] - u * (radius + PUSH_BEHIND)
    lead = jnp.minimum(PUSH_LEAD, jnp.linalg.norm(to_goal))  # eases off near the goal: no overshoot
    rel = sc.tcp[:2] - p_obj[:2]
    off_line = jnp.abs(u[0] * rel[1] - u[1] * rel[0]) > 0.035
    # after a restart the fingers are down beside the object: rise before moving across, not through it
    low = sc.tcp[2] < sc.hover_z - 0.03
    return _motion(
        [
            jnp.where(low, _above(sc.tcp[:2], sc.hover_z), _above(behind, sc.hover_z)),
            _above(behind, PUSH_Z),
            sc.target_pos + _above(p_obj[:2] - u * (radius + 0.008) + u * lead, PUSH_Z) - sc.tcp,
            _above(sc.tcp[:2] - u * 0.04, sc.hover_z),
        ],
        [across] + [sc.target_yaw] * 3,  # the wrist keeps its yaw once down: no flip mid-push
        [-1, -1, -1, -1],
        [1.0, 0.5, 0.3, 0.6],
        [
            _at(sc, _above(behind, sc.hover_z), 0.01, 0.03) & _yaw_ok(sc, across),
            _at(sc, _above(behind, PUSH_Z), 0.01, 0.006),
            jnp.linalg.norm(to_goal) < 0.012,
            sc.tcp[2] > sc.hover_z - 0.03,
        ],
        restart=(sc.phase == 2) & off_line,
    )


def _drawer(sc: _Scene, handle, pull, q, opening: bool) -> _Motion:
    """OPEN (`opening`) or CLOSE a drawer: its handle (3,), pull direction (3,) (increasing q), opening q."""
    straddle = _wrap(jnp.arctan2(pull[1], pull[0]), np.pi)  # the gripper's x along the pull
    hover_z = jnp.maximum(sc.hover_z, handle[2] + 0.08)
    if opening:
        return _motion(
            [_above(handle[:2], hover_z), handle, handle, handle + pull * 0.05, sc.tcp,
             _above(sc.tcp[:2], hover_z)],
            [straddle] * 4 + [sc.target_yaw] * 2,
            [-1, -1, 1, 1, -1, -1],
            [1.0, 0.5, 0.0, 0.4, 0.0, 0.6],
            [
                _at(sc, _above(handle[:2], hover_z), 0.006, 0.03) & _yaw_ok(sc, straddle),
                _at(sc, handle, 0.01, 0.006),
                sc.timer >= CLOSE_STEPS,
                q > goals.DRAWER_OPEN + 0.01,
                sc.timer >= OPEN_STEPS,
                sc.tcp[2] > hover_z - 0.03,
            ],
        )
    front = handle + pull * 0.035  # the closed fingers just in front of the handle
    shut = handle - pull * q  # where the handle is when the drawer is shut
    return _motion(
        [
            _above(front[:2], hover_z),
            front,
            shut + pull * 0.005,
            _above(sc.tcp[:2] + pull[:2] * 0.03, hover_z),
        ],
        [straddle] * 3 + [sc.target_yaw],
        [1, 1, 1, 1],
        [1.0, 0.5, 0.4, 0.6],
        [
            _at(sc, _above(front[:2], hover_z), 0.008, 0.03) & _yaw_ok(sc, straddle),
            _at(sc, front, 0.01, 0.008),
            q < goals.DRAWER_CLOSED - 0.002,
            sc.tcp[2] > hover_z - 0.03,
        ],
    )


def _close_door(sc: _Scene, hinge, frame, q) -> _Motion:
    """CLOSE the microwave door: its hinge (3,), frame (3, 3) (columns: the panel's normal into the oven when
    shut, the panel's direction from the hinge), angle q."""
    normal, along = frame[:, 0], frame[:, 1]
    lead_along = jnp.cos(DOOR_LEAD) * along + jnp.sin(DOOR_LEAD) * normal  # the panel DOOR_LEAD further shut
    lead_normal = jnp.cos(DOOR_LEAD) * normal - jnp.sin(DOOR_LEAD) * along
    start = hinge + DOOR_RADIUS * along - 0.04 * normal
    hover_z = jnp.maximum(sc.hover_z, hinge[2] + 0.14)
    return _motion(
        [_above(start[:2], hover_z), start, hinge + DOOR_RADIUS * lead_along - 0.012 * lead_normal,
         _above(sc.tcp[:2] - 0.05 * normal[:2], hover_z)],
        [sc.target_yaw] * 4,
        [1, 1, 1, 1],
        [1.0, 0.5, 0.5, 0.6],
        [
            _at(sc, _above(start[:2], hover_z), 0.01, 0.03),
            _at(sc, start, 0.012, 0.01),
            q < goals.DOOR_CLOSED - 0.002,
            sc.tcp[2] > hover_z - 0.03,
        ],
    )


def _turn(sc: _Scene, grip, knob_yaw, q, sign: float) -> _Motion:
    """TURNON (`sign` +1) or TURNOFF (-1) the knob: its grip geom's centre (3,), its yaw, its angle q."""
    # the fingers across the grip's thin (x) side, at a wrist yaw that leaves room for the twist in the
    # controller's [-pi/2, pi/2]
    room = TWIST / 2 * sign
    straddle = _wrap(knob_yaw + np.pi / 2 + room, np.pi) - room
    straddle = jnp.clip(straddle, -np.pi / 2, np.pi / 2)
    hover_z = jnp.maximum(sc.hover_z, grip[2] + 0.08)
    turned = q > goals.KNOB_ON + 0.2 if sign > 0 else q < goals.KNOB_OFF - 0.003
    return _motion(
        [_above(grip[:2], hover_z), grip, grip, grip, sc.tcp, _above(sc.tcp[:2], hover_z)],
        [straddle] * 3 + [straddle + sign * TWIST] + [sc.target_yaw] * 2,
        [-1, -1, 1, 1, -1, -1],
        [1.0, 0.4, 0.0, 0.0, 0.0, 0.6],
        [
            _at(sc, _above(grip[:2], hover_z), 0.005, 0.03) & _yaw_ok(sc, straddle),
            _at(sc, grip, 0.006, 0.005),
            sc.timer >= CLOSE_STEPS,
            turned,
            sc.timer >= OPEN_STEPS,
            sc.tcp[2] > hover_z - 0.03,
        ],
    )


def _region(data, body, centre, half, kind) -> tuple[jax.Array, jax.Array]:
    """World centre (3,) and support surface height () of a plan step's region."""
    world = data.xpos[body] + data.xmat[body] @ centre  # (3,)
    return world, jnp.where(kind == goals.IN, world[2] - half[2], world[2] + half[2])


def act(env, state: State, es: ExpertState) -> tuple[jax.Array, ExpertState]:
    """(5,) action and the next expert state for one world of a LiberoEnv."""
    from sedino_jax.sim.libero_tables import MAX_PLAN

    data, info, tb = state.data, state.info, env.tables
    task = info["task_id"]
    step = jnp.minimum(es.goal, MAX_PLAN - 1)
    kind = jnp.where(es.goal < MAX_PLAN, tb.plan_kind[task, step], goals.NONE)
    met = env.plan_met(state)[step]
    tcp, tcp_yaw = env.tcp_pose(data)
    slot_pos, slot_yaw, _ = env.slot_state(data)
    obj = tb.plan_obj[task, step]
    # hovers and carries clear the tops of the things on the table (a wine bottle stands 20 cm tall)
    tops = slot_pos[:, 2] + jnp.asarray(env.obj_half[:, 2])  # (M,)
    present = tb.obj_present[task]
    hover_z = jnp.max(jnp.where(present, tops, 0.0)) + FINGER_CLEAR
    others = present & (jnp.arange(len(env.obj_bodies)) != obj)
    clear_top = jnp.max(jnp.where(others, tops, 0.0))
    if len(env.fix_bodies):
        fix_tops = data.xpos[env.fix_bodies, 2] + jnp.asarray(env.fix_height)  # (F,)
        clear_top = jnp.maximum(clear_top, jnp.max(jnp.where(tb.fix_present[task], fix_tops, 0.0)))
    hover_z = jnp.clip(hover_z, HOVER_Z, env.workspace_hi[2] - 0.02)
    sc = _Scene(tcp, tcp_yaw, info["target_yaw"], info["target_pos"], hover_z, es.timer, es.phase)

    p_obj, half = slot_pos[obj], jnp.asarray(env.obj_half)[obj]  # (3,), (3,)
    # the things beside the object that a finger could land on: not the ones under it (a bowl on a box)
    neighbours = (slot_pos, slot_yaw, jnp.asarray(env.obj_half), others & (tops > p_obj[2] - half[2] + 0.005))
    region, surface = _region(data, tb.plan_body[task, step], tb.plan_centre[task, step],
                              tb.plan_half[task, step], kind)
    fingers = jnp.mean(data.qpos[env.finger_qpos])  # 0 open .. FINGER_OPEN_HALF_GAP closed
    empty = fingers > scene.FINGER_OPEN_HALF_GAP - 0.006  # closed on nothing

    j = tb.plan_joint[task, step]
    q = env.joint_state(data)[j] if len(env.joint_qpos) else jnp.zeros(())
    grip_at = data.geom_xpos[jnp.asarray(env.joint_grip)[j]]  # (3,) handle, knob grip or door panel
    jid, body = jnp.asarray(env.joint_ids)[j], jnp.asarray(env.joint_body)[j]
    frame = data.xmat[body]
    part_yaw = jnp.arctan2(frame[1, 0], frame[0, 0])
    # the carry height clears where the object was grasped (fixed once it is lifted: it moves with it)
    carry_floor = jnp.where(es.phase <= 2, jnp.maximum(p_obj[2], GRASP_MIN_Z) + 0.05, es.carry_floor)
    motions = [
        _place(env, sc, p_obj, slot_yaw[obj], half, region, surface, empty, carry_floor, clear_top,
               neighbours),
        _push(sc, p_obj, half, region),
        _drawer(sc, grip_at, data.xaxis[jid], q, True),
        _drawer(sc, grip_at, data.xaxis[jid], q, False),
        _close_door(sc, data.xanchor[jid], frame, q),
        _turn(sc, grip_at, part_yaw, q, 1.0),
        _turn(sc, grip_at, part_yaw, q, -1.0),
    ]
    is_door = jnp.asarray(env.joint_is_door if len(env.joint_qpos) else np.zeros(1, bool))[j]
    wide = libero_grasp.is_pushed(half)
    motion = jnp.select(
        [
            (kind == goals.ON) & wide,
            (kind == goals.ON) | (kind == goals.IN),
            (kind == goals.OPEN) & ~is_door,
            (kind == goals.CLOSE) & ~is_door,
            kind == goals.CLOSE,
            kind == goals.TURNON,
            kind == goals.TURNOFF,
        ],
        [PUSH, PLACE, OPEN_DRAWER, CLOSE_DRAWER, CLOSE_DOOR, TURN_ON, TURN_OFF],
        default=IDLE,
    )
    m = jax.tree.map(lambda *xs: jnp.stack(xs)[jnp.minimum(motion, len(motions) - 1)], *motions)

    p = jnp.minimum(es.phase, PHASES - 1)
    scale = jnp.asarray([env.config.pos_scale] * 3)
    move = jnp.clip((m.targets[p] - info["target_pos"]) / scale, -m.speed[p], m.speed[p])
    turn = jnp.clip(_wrap(m.yaw[p] - info["target_yaw"], 2 * np.pi) / env.config.yaw_scale, -1.0, 1.0)
    action = jnp.concatenate([move, jnp.stack([turn, m.grip[p]])])
    idle = motion == IDLE
    action = jnp.where(idle, jnp.asarray([0.0, 0.0, 0.0, 0.0, -1.0]), action)

    # ---- phase bookkeeping: a step is done after its last phase, or skipped if it holds before it starts
    restart = m.restart | (es.timer >= STUCK_STEPS) | idle
    next_phase = jnp.where(m.done[p], es.phase + 1, es.phase)
    next_phase = jnp.where(restart, 0, next_phase)
    step_done = (next_phase >= jnp.asarray(N_PHASES)[motion]) & ~idle | ((es.phase == 0) & met)
    new_step = jnp.where(step_done & (es.goal < MAX_PLAN), es.goal + 1, es.goal)
    next_phase = jnp.where(step_done, 0, next_phase)
    timer = jnp.where((next_phase == es.phase) & ~restart, es.timer + 1, 0)
    return action, ExpertState(
        new_step.astype(jnp.int32), next_phase.astype(jnp.int32), timer.astype(jnp.int32), carry_floor
    )
