"""The scripted expert of the LIBERO suites (LiberoEnv), driven by the task's BDDL goal predicates.

Goals are worked on one after the other (libero_10's two-goal tasks: the first, then the second). On(a, b)
and In(a, r) are grasp-and-place: hover over a with the fingers across its narrow side, descend to its
centre, close, lift, carry a's centre over the target's centre (the region's centre in its body's frame:
an object's box, a fixture's surface, a basket's or drawer's volume), lower a until its bottom is just over
the target's support surface (the top of an On target, the floor of an In volume) or it stops descending,
open, retreat. If the fingers close on nothing while carrying, the goal starts again. A goal that already
holds when its turn comes is skipped. Open / Close / TurnOn / TurnOff goals are not scripted: the expert
idles on them (the task then fails), which the success table reports. The expert reads only the simulator
state (object poses, region frames, controller target) and commands the same 5-D actions as a policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.sim import goals, scene
from sedino_jax.sim.env import State
from sedino_jax.sim.expert import CLOSE_STEPS, GRASP_MIN_Z, OPEN_STEPS, ExpertState, _above, _wrap

HOVER_Z = 0.16
CARRY_CLEARANCE = 0.06  # m between the carried object's bottom and the highest target surface
CARRY_MIN_Z = 0.2
RELEASE_GAP = 0.006  # m between the object's bottom and the support surface when the fingers open
LOWER_MAX_STEPS = 30  # the object stopped descending (a floor under it): open anyway
PLACE_PHASES = 8


def init(state: State | None = None) -> ExpertState:
    zero = jnp.zeros((), jnp.int32)
    return ExpertState(zero, zero, zero)


def _target(env, data, tb, task: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """World centre (3,), support surface height () and kind () of goal g's region."""
    kind = tb.goal_kind[task, g]
    body = tb.region_body[task, g]
    centre, half = tb.region_centre[task, g], tb.region_half[task, g]
    frame_pos, frame_mat = data.xpos[body], data.xmat[body]
    world = frame_pos + frame_mat @ centre  # (3,)
    surface = jnp.where(kind == goals.IN, world[2] - half[2], world[2] + half[2])
    return world, surface, kind


def act(env, state: State, es: ExpertState) -> tuple[jax.Array, ExpertState]:
    """(5,) action and the next expert state for one world of a LiberoEnv."""
    from sedino_jax.sim.libero_tables import MAX_GOALS

    data, info, tb = state.data, state.info, env.tables
    task = info["task_id"]
    g = jnp.minimum(es.goal, MAX_GOALS - 1)
    kind = jnp.where(es.goal < MAX_GOALS, tb.goal_kind[task, g], goals.NONE)
    met = env.goals_met(state)[g]
    tcp, tcp_yaw = env.tcp_pose(data)
    slot_pos, slot_yaw, _ = env.slot_state(data)
    obj = tb.goal_obj[task, g]
    p_obj, y_obj = slot_pos[obj], slot_yaw[obj]
    half = jnp.asarray(env.obj_half)[obj]  # (3,)
    region, surface, _ = _target(env, data, tb, task, g)
    fingers = jnp.mean(data.qpos[env.finger_qpos])  # 0 open .. FINGER_OPEN_HALF_GAP closed
    empty = fingers > scene.FINGER_OPEN_HALF_GAP - 0.006  # closed on nothing

    # the fingers close across the box's narrow side (along the gripper's y at yaw 0, as sim/expert.py)
    grasp_yaw = jnp.where(
        half[0] < half[1],
        _wrap(y_obj - np.pi / 2, np.pi),
        jnp.where(half[0] > half[1], _wrap(y_obj, np.pi), _wrap(y_obj - np.pi / 2, np.pi / 2)),
    )
    grasp_z = jnp.maximum(p_obj[2], GRASP_MIN_Z)
    hover_z = jnp.maximum(HOVER_Z, grasp_z + 0.08)  # over an object standing on a cabinet or a box
    held_offset = tcp - p_obj  # keeps the object's (not the TCP's) xy on the place point while carrying
    carry_xy = region[:2] + held_offset[:2]
    rest_z = surface + half[2] + RELEASE_GAP  # object centre height at release
    carry_z = jnp.maximum(CARRY_MIN_Z, jnp.maximum(surface, 0.0) + CARRY_CLEARANCE + half[2] + held_offset[2])
    carry_z = jnp.maximum(carry_z, grasp_z + 0.05)
    carry_z = jnp.minimum(carry_z, env.workspace_hi[2] - 0.01)
    lower_z = tcp[2] - (p_obj[2] - rest_z)

    targets = jnp.stack(
        [
            _above(p_obj[:2], hover_z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2], grasp_z),
            _above(p_obj[:2] + held_offset[:2], carry_z),
            _above(carry_xy, carry_z),
            _above(carry_xy, lower_z),
            tcp,
            _above(tcp[:2], carry_z),
        ]
    )  # (8, 3)
    grip = jnp.asarray([-1, -1, 1, 1, 1, 1, -1, -1], jnp.float32)
    speed = jnp.asarray([1.0, 0.5, 0.0, 0.6, 1.0, 0.4, 0.0, 0.6])
    xy_err = jnp.linalg.norm(tcp[:2] - p_obj[:2])
    yaw_ok = jnp.abs(_wrap(tcp_yaw - grasp_yaw, 2 * np.pi)) < 0.06
    done = jnp.stack(
        [
            (xy_err < 0.008) & yaw_ok & (jnp.abs(tcp[2] - hover_z) < 0.03),
            (xy_err < 0.01) & (jnp.abs(tcp[2] - grasp_z) < 0.006),
            es.timer >= CLOSE_STEPS,
            tcp[2] > carry_z - 0.02,
            jnp.linalg.norm(p_obj[:2] - region[:2]) < 0.01,
            (p_obj[2] - rest_z < 0.006) | (es.timer >= LOWER_MAX_STEPS),
            es.timer >= OPEN_STEPS,
            tcp[2] > carry_z - 0.03,
        ]
    )
    yaws = jnp.where(jnp.arange(PLACE_PHASES) < 6, grasp_yaw, info["target_yaw"])
    dropped = (es.phase >= 3) & (es.phase <= 5) & empty

    p = jnp.minimum(es.phase, PLACE_PHASES - 1)
    scale = jnp.asarray([env.config.pos_scale] * 3)
    move = jnp.clip((targets[p] - info["target_pos"]) / scale, -speed[p], speed[p])
    turn = jnp.clip(_wrap(yaws[p] - info["target_yaw"], 2 * np.pi) / env.config.yaw_scale, -1.0, 1.0)
    action = jnp.concatenate([move, jnp.stack([turn, grip[p]])])
    placing = (kind == goals.ON) | (kind == goals.IN)
    idle = ~placing
    # the fingers stay closed while idling on a goal left unscripted, open otherwise
    action = jnp.where(idle, jnp.asarray([0.0, 0.0, 0.0, 0.0, -1.0]), action)

    # ---- phase bookkeeping: a goal is done after its last phase, or skipped if it holds before it starts
    next_phase = jnp.where(done[p], es.phase + 1, es.phase)
    next_phase = jnp.where(dropped | idle, 0, next_phase)
    goal_done = (next_phase >= PLACE_PHASES) | ((es.phase == 0) & met)
    new_goal = jnp.where(goal_done & (es.goal < MAX_GOALS), es.goal + 1, es.goal)
    next_phase = jnp.where(goal_done, 0, next_phase)
    timer = jnp.where(next_phase == es.phase, es.timer + 1, 0)
    return action, ExpertState(
        new_goal.astype(jnp.int32), next_phase.astype(jnp.int32), timer.astype(jnp.int32)
    )
