"""Success predicates at their thresholds, for every goal of every task of the four suites.

The thresholds are the documented rule, written here as numbers (not read from the package): an object
rests when its centre is within 1.2 cm of its resting height and it moves slower than 5 cm/s, and it must
lie inside the target rectangle (the plate's ±5 cm square, the basket's inner half extents less 1.5 cm,
the "beside the plate" squares 14 cm to its side); the drawer is open beyond 12 cm and closed below
1.5 cm. States just inside and just outside each bound are set by hand, first through the pure predicate
(`tasks.goals_met`), then as MJX states with `qvel` set (what the env reads), and `env.step` must report
the same success in `reward`, `done` and `info["success"]` as the rule applied to the stepped state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.sim import scene, tasks

REST_TOLERANCE = 0.012  # m
REST_SPEED = 0.05  # m/s
DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.015  # m
PLATE_HALF = (0.05, 0.05)  # the plate's target square, half extents (m)
BASKET_HALF = (0.09 - 0.015, 0.12 - 0.015)  # the basket's inner half extents less a 1.5 cm margin
BESIDE_OFFSET = 0.14  # "to the left / right of the plate": the square's centre this far along y
EPS = 2e-3  # how far either side of a bound the hand-set states sit (m or m/s)
REST_Z = {name: half[2] for name, (_, half, _) in scene.MOVABLE.items()}  # box hull on the table plane


def _region(instruction: str, ref: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """(offset from the receptacle, half extents) of a PLACE goal's rectangle, from the instruction."""
    if ref == "basket":
        return (0.0, 0.0), BASKET_HALF
    assert ref == "plate", ref
    if "to the right of the plate" in instruction:  # the robot's right is -y
        return (0.0, -BESIDE_OFFSET), PLATE_HALF
    if "to the left of the plate" in instruction:
        return (0.0, BESIDE_OFFSET), PLATE_HALF
    return (0.0, 0.0), PLATE_HALF


def _goals(suite: str) -> list[list[tuple]]:
    """Per task its goals as (kind, slot index, receptacle index, offset, half) from the instruction."""
    tables = tasks.suite_tables(suite)
    out = []
    for t, task in enumerate(tasks.suite_tasks(suite)):
        goals = []
        for g in range(tasks.MAX_GOALS):
            kind = int(tables.goal_kind[t, g])
            if kind == tasks.NONE:
                continue
            obj, ref = int(tables.goal_obj[t, g]), int(tables.goal_ref[t, g])
            offset, half = (0, 0), (0, 0)
            if kind == tasks.PLACE:
                offset, half = _region(task.instruction, tasks.RECEPTACLES[ref])
            goals.append((kind, obj, ref, offset, half))
        kinds = {k for k, *_ in goals}
        if "open the drawer" in task.instruction:
            assert tasks.OPEN in kinds, task.instruction
        if "close the drawer" in task.instruction:
            assert tasks.CLOSE in kinds, task.instruction
        out.append(goals)
    return out


def _satisfied(goals, receptacle_xy) -> tuple[np.ndarray, np.ndarray, float]:
    """Slot positions (S, 3), velocities (S, 3) and a drawer opening meeting every goal, well inside."""
    pos = np.zeros((len(tasks.SLOTS), 3), np.float32)
    pos[:, 0], pos[:, 2] = 1.0, 0.5  # off the table, in the air: no goal holds by accident
    drawer = 0.07
    for kind, obj, ref, offset, _ in goals:
        if kind == tasks.PLACE:
            pos[obj, :2] = receptacle_xy[ref] + np.asarray(offset)
            pos[obj, 2] = REST_Z[tasks.SLOTS[obj]]
        elif kind == tasks.OPEN:
            drawer = 0.14
        elif kind == tasks.CLOSE:
            drawer = 0.005
    return pos, np.zeros_like(pos), drawer


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _cases(suite: str, goals_per_task, rng):
    """Hand-set states either side of each bound: (task, pos, vel, receptacles, drawer, goal, expected)."""
    tables = tasks.suite_tables(suite)
    cases = []
    for t, goals in enumerate(goals_per_task):
        layout = tasks.sample_layout(tables, jnp.int32(t), jax.random.PRNGKey(100 + t))
        receptacle_xy = np.asarray(layout.receptacle_xy)
        base = _satisfied(goals, receptacle_xy)
        cases.append((t, base[0], base[1], receptacle_xy, base[2], None, True))  # all goals hold
        for g, (kind, obj, ref, offset, half) in enumerate(goals):
            variants = []  # (pos, vel, drawer, goal g holds)
            if kind == tasks.PLACE:
                centre = receptacle_xy[ref] + np.asarray(offset)
                for axis in (0, 1):
                    for sign in (-1, 1):
                        for delta, holds in ((-EPS, True), (EPS, False)):
                            pos = base[0].copy()
                            pos[obj, axis] = centre[axis] + sign * (half[axis] + delta)
                            variants.append((pos, base[1], base[2], holds))
                for sign in (-1, 1):
                    for delta, holds in ((-EPS / 2, True), (EPS / 2, False)):
                        pos = base[0].copy()
                        pos[obj, 2] += sign * (REST_TOLERANCE + delta)
                        variants.append((pos, base[1], base[2], holds))
                for speed, holds in ((REST_SPEED - EPS, True), (REST_SPEED + EPS, False)):
                    vel = base[1].copy()
                    vel[obj] = speed * _unit(rng)
                    variants.append((base[0], vel, base[2], holds))
                other = base[1].copy()  # another object moving fast does not matter
                other[(obj + 1) % len(tasks.SLOTS)] = [0.5, 0.0, 0.0]
                if all(o != (obj + 1) % len(tasks.SLOTS) for k, o, *_ in goals if k == tasks.PLACE):
                    variants.append((base[0], other, base[2], True))
            elif kind == tasks.OPEN:
                variants += [(base[0], base[1], DRAWER_OPEN + EPS, True),
                             (base[0], base[1], DRAWER_OPEN - EPS, False)]
            elif kind == tasks.CLOSE:
                variants += [(base[0], base[1], DRAWER_CLOSED - EPS, True),
                             (base[0], base[1], DRAWER_CLOSED + EPS, False)]
            for pos, vel, drawer, holds in variants:
                cases.append((t, pos, vel, receptacle_xy, drawer, g, holds))
    return cases


@pytest.mark.parametrize("suite", tasks.SUITES)
def test_goals_met_either_side_of_every_threshold(suite):
    rng = np.random.default_rng(0)
    goals_per_task = _goals(suite)
    assert {k for goals in goals_per_task for k, *_ in goals} <= {tasks.PLACE, tasks.OPEN, tasks.CLOSE}
    cases = _cases(suite, goals_per_task, rng)
    tables = tasks.suite_tables(suite)
    met = jax.jit(jax.vmap(lambda t, p, v, r, d: tasks.goals_met(tables, t, p, v, r, d)))(
        jnp.asarray([c[0] for c in cases], jnp.int32),
        jnp.asarray(np.stack([c[1] for c in cases])),
        jnp.asarray(np.stack([c[2] for c in cases])),
        jnp.asarray(np.stack([c[3] for c in cases]), jnp.float32),
        jnp.asarray([c[4] for c in cases], jnp.float32),
    )
    met = np.asarray(met)  # (N, G)
    checked = 0
    for (t, *_, g, holds), row in zip(cases, met, strict=True):
        n_goals = len(goals_per_task[t])
        assert row[n_goals:].all()  # padding goals always hold
        if g is None:
            assert row[:n_goals].all(), (suite, t, row)
            continue
        others = [row[i] for i in range(n_goals) if i != g]
        assert all(others), (suite, t, g, row)  # only goal g was moved off its state
        assert bool(row[g]) == holds, (suite, t, tasks.suite_tasks(suite)[t].instruction, g, holds)
        checked += 1
    assert checked >= 10 * 2  # every task contributed bounds


# ------------------------------------------------------------------------------- MJX states and env.step
@pytest.fixture(scope="module")
def env(all_suites):
    return all_suites.env


NAMES = ["put the black bowl on the plate", "put the black bowl on the plate",
         "open the drawer of the cabinet", "close the drawer of the cabinet",
         "close the drawer of the cabinet", "put both the red box and the blue box in the basket",
         "close the drawer of the cabinet and put the black bowl in the basket",
         "put the white bowl to the right of the plate"]


@pytest.fixture(scope="module")
def worlds(env, all_suites):
    """One reset world per entry of NAMES, by the session's compiled vmap(reset) (shared with test_sim.py)."""
    ids = [env.instructions.index(n) for n in NAMES]
    assert len(ids) == all_suites.worlds
    states = all_suites.reset(jax.random.split(jax.random.PRNGKey(11), len(ids)), jnp.asarray(ids, jnp.int32))
    return ids, states


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _set(env, data, placements: dict, drawer=None, qvel: dict | None = None):
    """MJX data with objects teleported (slot -> (x, y, z), upright; qpos and the body position), optional
    drawer opening, slot velocities (slot -> 6 numbers: linear, angular), everything else at rest."""
    qpos, xpos, vel = data.qpos, data.xpos, jnp.zeros_like(data.qvel)
    for slot, xyz in placements.items():
        k = tasks.SLOTS.index(slot)
        adr = int(env.slot_qpos[k])
        qpos = qpos.at[adr : adr + 3].set(jnp.asarray(xyz, jnp.float32))
        qpos = qpos.at[adr + 3 : adr + 7].set(jnp.asarray([1.0, 0, 0, 0]))
        xpos = xpos.at[int(env.slot_bodies[k])].set(jnp.asarray(xyz, jnp.float32))
    for slot, v in (qvel or {}).items():
        dof = int(env.slot_dofs[tasks.SLOTS.index(slot)])
        vel = vel.at[dof : dof + 6].set(jnp.asarray(v, jnp.float32))
    if drawer is not None:
        qpos = qpos.at[env.drawer_qpos].set(drawer)
    return data.replace(qpos=qpos, xpos=xpos, qvel=vel)


def _rule(env, task_id: int, data) -> bool:
    """The documented success rule in numpy on an MJX state (object body positions, free-joint velocity)."""
    task = env.task_list[task_id]
    mocap = np.asarray(data.mocap_pos)
    receptacles = {r: mocap[env.receptacle_mocap[i], :2] for i, r in enumerate(scene.MOCAP_RECEPTACLES)}
    drawer = float(data.qpos[env.drawer_qpos])
    ok = True
    for goal in task.goals:
        if goal.kind == tasks.OPEN:
            ok &= drawer > DRAWER_OPEN
        elif goal.kind == tasks.CLOSE:
            ok &= drawer < DRAWER_CLOSED
        else:
            k = tasks.SLOTS.index(goal.obj)
            pos = np.asarray(data.xpos[env.slot_bodies[k]])
            dof = int(env.slot_dofs[k])
            speed = np.linalg.norm(np.asarray(data.qvel[dof : dof + 3]))
            offset, half = _region(task.instruction, goal.ref)
            centre = receptacles[goal.ref] + np.asarray(offset)
            ok &= bool(np.all(np.abs(pos[:2] - centre) <= half))
            ok &= abs(pos[2] - REST_Z[goal.obj]) < REST_TOLERANCE and speed < REST_SPEED
    return bool(ok)


def test_env_reads_speed_and_drawer_from_the_mjx_state(env, worlds):
    """Through `env.goals_met`: the linear velocity of the goal's object (qvel) decides at 5 cm/s, its
    spin does not; the drawer joint decides at 12 cm and 1.5 cm."""
    ids, states = worlds
    bowl = _take(states, 0)  # the black bowl on the plate
    plate = np.asarray(env.receptacle_xy(bowl.data)[0])
    xyz = (plate[0] + 0.01, plate[1] - 0.02, REST_Z["bowl_1"])
    rng = np.random.default_rng(1)
    cases = []  # (world index, data, expected)
    for speed, holds in ((REST_SPEED - EPS, True), (REST_SPEED + EPS, False)):
        for axis in range(3):
            v = np.zeros(6)
            v[axis] = speed * (1 if axis != 2 else -1)
            cases.append((0, _set(env, bowl.data, {"bowl_1": xyz}, qvel={"bowl_1": v}), holds))
        v = np.concatenate([speed * _unit(rng), np.zeros(3)])
        cases.append((0, _set(env, bowl.data, {"bowl_1": xyz}, qvel={"bowl_1": v}), holds))
    spin = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3.0])  # 3 rad/s about z, the centre still
    cases.append((0, _set(env, bowl.data, {"bowl_1": xyz}, qvel={"bowl_1": spin}), True))
    for k, drawer, holds in ((2, DRAWER_OPEN + EPS, True), (2, DRAWER_OPEN - EPS, False),
                             (3, DRAWER_CLOSED - EPS, True), (3, DRAWER_CLOSED + EPS, False)):
        cases.append((k, _set(env, _take(states, k).data, {}, drawer=drawer), holds))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[_take(states, k).replace(data=d) for k, d, _ in cases])
    met = np.asarray(jax.jit(jax.vmap(env.goals_met))(batch)).all(axis=-1)
    np.testing.assert_array_equal(met, [holds for *_, holds in cases])
    for (k, data, holds) in cases:  # the numpy rule agrees on the same states
        assert _rule(env, ids[k], data) == holds


def test_step_reward_done_and_success_agree_with_the_rule(env, worlds, all_suites):
    """One control step from hand-set states on both sides of success: reward, done, info["success"] and
    the documented rule on the stepped state all agree, and both outcomes occur."""
    ids, states = worlds
    datas = []
    for i in range(len(ids)):
        data = _take(states, i).data
        plate = np.asarray(data.mocap_pos[env.receptacle_mocap[0], :2])
        basket = np.asarray(data.mocap_pos[env.receptacle_mocap[1], :2])
        z = REST_Z
        datas.append([
            _set(env, data, {"bowl_1": (*plate, z["bowl_1"])}),  # resting on the plate: success
            _set(env, data, {"bowl_1": (*plate, z["bowl_1"] + 0.05)}),  # dropped from 5 cm: falling, no
            _set(env, data, {}, drawer=0.15),  # open
            _set(env, data, {}, drawer=0.004),  # closed
            _set(env, data, {}, drawer=0.05),  # half open: no
            _set(env, data, {"box_1": (basket[0], basket[1] + 0.05, z["box_1"]),
                             "box_2": (basket[0], basket[1] - 0.05, z["box_2"])}),
            _set(env, data, {"bowl_1": (*basket, z["bowl_1"])}, drawer=0.06),  # bowl in, drawer open: no
            _set(env, data, {"bowl_2": (plate[0], plate[1] - BESIDE_OFFSET, z["bowl_2"])}),
        ][i])
    batch = states.replace(data=jax.tree.map(lambda *x: jnp.stack(x), *datas))
    stepped = all_suites.step(batch, jnp.zeros((len(ids), 5)))
    success = np.asarray(stepped.info["success"])
    np.testing.assert_array_equal(np.asarray(stepped.reward), success.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(stepped.done), success.astype(np.float32))
    expected = [_rule(env, ids[i], _take(stepped, i).data) for i in range(len(ids))]
    np.testing.assert_array_equal(success, expected)
    np.testing.assert_array_equal(success, [True, False, True, True, False, True, False, True])
