"""LIBERO's suites as environments: every suite builds from its BDDL files, the tables follow the files, the
initial layouts are sampled inside the regions' ranges and yaws, and `sedino env tasks --json` lists them."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from sedino_jax.sim import goals, libero, libero_categories, libero_scene, xla
from sedino_jax.sim.env import EnvConfig, TabletopEnv
from sedino_jax.sim.libero_env import LiberoEnv
from sedino_jax.sim.libero_tables import PLACE_TABLE


@pytest.fixture(scope="module")
def envs() -> dict[str, LiberoEnv]:
    return {s: TabletopEnv(EnvConfig(suite=s)) for s in libero.LIBERO_SUITES}


def test_every_suite_builds_from_its_files(envs):
    for suite, env in envs.items():
        assert isinstance(env, LiberoEnv)
        assert env.num_tasks == len(libero.task_files(suite))
        assert env.instructions == libero.instructions(suite)
        expected = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
        if suite in expected:
            assert set(np.asarray(env.tables.max_steps).tolist()) == {expected[suite]}
        for t, task in enumerate(env.task_list):
            present = {env.object_instances[k] for k in np.flatnonzero(np.asarray(env.tables.obj_present[t]))}
            assert present == set(task.objects)
            kinds = np.asarray(env.tables.goal_kind[t])
            assert kinds[: len(task.goal)].tolist() == [goals.KINDS[p.name] for p in task.goal]
            assert (kinds[len(task.goal) :] == goals.NONE).all()
        # segmentation classes are the BDDL instance names
        assert set(env.object_names[3:]) == {n for n, _ in env.suite_scene.objects + env.suite_scene.fixtures}


def test_four_suites_use_only_categories_of_the_table(envs):
    for suite in libero.LIBERO_SUITES[:4]:
        for _, category in envs[suite].suite_scene.objects + envs[suite].suite_scene.fixtures:
            assert category in libero_categories.CATEGORIES, (suite, category)


def test_goal_tables_hand_read(envs):
    """libero_goal task 3: (And (In akita_black_bowl_1 wooden_cabinet_1_top_region)), the top drawer."""
    env = envs["libero_goal"]
    tb = env.tables
    assert int(tb.goal_kind[3, 0]) == goals.IN
    assert env.object_instances[int(tb.goal_obj[3, 0])] == "akita_black_bowl_1"
    assert int(tb.region_body[3, 0]) == env.mj_model.body("wooden_cabinet_1_drawer_top").id
    # task 0 opens the middle drawer; task 7 turns the stove's knob
    assert env.joint_names[int(tb.goal_joint[0, 0])] == "wooden_cabinet_1_drawer_middle_slide"
    assert env.joint_names[int(tb.goal_joint[7, 0])] == "flat_stove_1_knob_hinge"
    # task 5: (On plate_1 main_table_stove_front_region), x (-0.09, -0.01) + 0.16, y (0.17, 0.25)
    np.testing.assert_allclose(np.asarray(tb.region_centre[5, 0]), [-0.05 + 0.16, 0.21, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(tb.region_half[5, 0]), [0.04, 0.04, 0.0], atol=1e-6)


@pytest.mark.parametrize("suite", ["libero_spatial", "libero_10"])
def test_layouts_inside_the_regions(envs, suite):
    """Sampled per world (jit(vmap)): table objects and fixtures inside their ranges, yaws in their yaw
    ranges, absent instances parked behind the cameras."""
    env = envs[suite]
    n = 3 * env.num_tasks
    task_ids = np.arange(n) % env.num_tasks
    sample = xla.jit(jax.vmap(env.sample_layout))
    fix_xy, fix_yaw, obj_xyz, obj_yaw, _ = jax.device_get(
        sample(task_ids, jax.random.split(jax.random.key(1), n))
    )
    tb = jax.device_get(env.tables)
    checked = 0
    for w, t in enumerate(task_ids):
        for k in range(len(env.object_instances)):
            if not tb.obj_present[t, k]:
                assert obj_xyz[w, k, 0] >= libero_scene.PARK_X
                continue
            if tb.obj_place[t, k] != PLACE_TABLE:
                continue
            x0, y0, x1, y1 = tb.obj_rect[t, k]
            assert x0 - 1e-6 <= obj_xyz[w, k, 0] <= x1 + 1e-6 and y0 - 1e-6 <= obj_xyz[w, k, 1] <= y1 + 1e-6
            lo, hi = tb.obj_yaw[t, k]
            assert lo - 1e-6 <= obj_yaw[w, k] <= hi + 1e-6
            checked += 1
        for k in range(len(env.fixture_instances)):
            if not tb.fix_present[t, k]:
                assert fix_xy[w, k, 0] >= libero_scene.PARK_X
                continue
            x0, y0, x1, y1 = tb.fix_rect[t, k]
            assert x0 - 1e-6 <= fix_xy[w, k, 0] <= x1 + 1e-6 and y0 - 1e-6 <= fix_xy[w, k, 1] <= y1 + 1e-6
            lo, hi = tb.fix_yaw[t, k]
            assert lo - 1e-6 <= fix_yaw[w, k] <= hi + 1e-6
    assert checked > n  # most objects stand on table regions
    # layouts differ between worlds of the same task where the ranges are wider than a point
    assert np.abs(obj_xyz[0] - obj_xyz[env.num_tasks]).max() > 1e-4


def test_a_sunk_tilted_plate_rises_flat_onto_the_table(envs):
    """The plate (16 x 16 x 1.6 cm) set down tilted 1 to 4 degrees about a slanted axis, its centre 4 to 8 mm
    too low, rises and settles flat at its half height within 100 physics steps, under MJX and CPU MuJoCo.
    On its collision box alone both kept only the corners within 1 mm of the deepest: such a plate rested on
    one corner, sunk (as pushing it left it), and On(plate, region) failed wherever it was pushed."""
    import mujoco
    from mujoco import mjx

    env = envs["libero_goal"]
    m = env.mj_model
    k = env.object_instances.index("plate_1")
    adr, body = int(env.obj_qpos[k]), int(env.obj_bodies[k])
    half_z = float(env.obj_half[k, 2])
    step = jax.jit(lambda data: jax.lax.fori_loop(0, 100, lambda _, x: mjx.step(env.mjx_model, x), data))
    upright = lambda xmat: float(np.asarray(xmat).reshape(3, 3)[2, 2])  # noqa: E731
    for z, degrees, axis in [(0.004, 2.0, (1.0, 1.0)), (0.0, 4.0, (1.0, 0.3)), (0.002, 1.0, (1.0, 0.5))]:
        axis = np.array([*axis, 0.0]) / np.linalg.norm(axis)
        angle = np.deg2rad(degrees)
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        d.qpos[adr : adr + 7] = [0.1, 0.2, z, np.cos(angle / 2), *(np.sin(angle / 2) * axis)]
        data = jax.device_get(step(mjx.put_data(m, d)))
        for _ in range(100):
            mujoco.mj_step(m, d)
        assert abs(d.xpos[body, 2] - half_z) < 1e-3 and upright(d.xmat[body]) > np.cos(np.deg2rad(0.5))
        assert abs(float(data.xpos[body, 2]) - half_z) < 1e-3, (z, degrees, float(data.xpos[body, 2]))
        assert upright(data.xmat[body]) > np.cos(np.deg2rad(0.5)), (z, degrees)


def test_table_region_shift_follows_the_problem_class(envs):
    """libero_spatial (tabletop, robot at x = -0.66 in LIBERO) shifts x by 0.16; libero_object (floor, -0.6)
    by 0.1: the plate region of spatial task 0 is x (0.05, 0.07) in the file."""
    env = envs["libero_spatial"]
    k = env.object_instances.index("plate_1")
    np.testing.assert_allclose(
        np.asarray(env.tables.obj_rect[0, k])[[0, 2]], [0.05 + 0.16, 0.07 + 0.16], atol=1e-5
    )
    env = envs["libero_object"]
    k = env.object_instances.index("basket_1")
    rect = np.asarray(env.tables.obj_rect[0, k])
    assert abs((rect[0] + rect[2]) / 2 - (0.0 + 0.10)) < 0.011


def test_cli_tasks_json():
    out = subprocess.run(
        [sys.executable, "-m", "sedino_jax.cli", "env", "tasks", "--suite", "libero_goal", "--json"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rows = json.loads(out)
    assert [r["task"] for r in rows] == list(range(10))
    assert rows[0] == {
        "task": 0,
        "instruction": "open the middle drawer of the cabinet",
        "goal": "(And (Open wooden_cabinet_1_middle_region))",
    }
    assert rows[7]["goal"] == "(And (TurnOn flat_stove_1))"


def test_cli_tasks_json_of_a_hand_written_suite():
    out = subprocess.run(
        [sys.executable, "-m", "sedino_jax.cli", "env", "tasks", "--suite", "long", "--json"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rows = json.loads(out)
    assert rows[2]["goal"] == "(And (Open cabinet_drawer) (On mug plate))"
    assert rows[9]["goal"] == "(And (In box_1 basket) (On bowl_1 plate_left_region))"


def test_expert_plans_hand_read(envs):
    """The expert's plan (tables.plan_*): Open and TurnOn goals first, a drawer opened before a placement into
    it, Close last; the rows are the goal rows they come from."""
    kinds = {v: k for k, v in goals.KINDS.items()}

    def plan(suite, t):
        env = envs[suite]
        tb = env.tables
        steps = []
        for k in range(tb.plan_kind.shape[1]):
            kind = kinds.get(int(tb.plan_kind[t, k]), "none")
            if kind in ("on", "in"):
                steps.append((kind, env.object_instances[int(tb.plan_obj[t, k])]))
            elif kind != "none":
                steps.append((kind, env.joint_names[int(tb.plan_joint[t, k])]))
        return steps

    # "open the top drawer and put the bowl inside": (In akita_black_bowl_1 wooden_cabinet_1_top_region)
    assert plan("libero_goal", 3) == [
        ("open", "wooden_cabinet_1_drawer_top_slide"),
        ("in", "akita_black_bowl_1"),
    ]
    # the goal lists Close before In; the drawer is open at init, so its Open is skipped when the run comes
    assert plan("libero_10", 3) == [
        ("open", "white_cabinet_1_drawer_bottom_slide"),
        ("in", "akita_black_bowl_1"),
        ("close", "white_cabinet_1_drawer_bottom_slide"),
    ]
    assert plan("libero_10", 9) == [("in", "white_yellow_mug_1"), ("close", "microwave_1_door_hinge")]
    assert plan("libero_10", 8) == [
        ("turnon", "flat_stove_1_knob_hinge"),
        ("on", "moka_pot_1"),
        ("on", "moka_pot_2"),
    ]
    tb = envs["libero_10"].tables
    # a plan row is its goal row: libero_10 task 9's In is goal 0, its Close goal 1
    np.testing.assert_array_equal(np.asarray(tb.plan_body[9, 0]), np.asarray(tb.region_body[9, 0]))
    np.testing.assert_array_equal(np.asarray(tb.plan_centre[9, 0]), np.asarray(tb.region_centre[9, 0]))
    assert int(tb.plan_joint[9, 1]) == int(tb.goal_joint[9, 1])


def _expert_episodes(env, task_ids, is_random, steps: int, seed: int):
    """`ever` and final success per world: the expert (random actions where `is_random`) from held-out
    layouts of `task_ids`, in one program: vmap(reset), lax.scan of vmap(expert + step)."""
    import jax.numpy as jnp

    from sedino_jax.sim.policy import ExpertPolicy

    policy = ExpertPolicy(env)
    n = len(task_ids)

    def episode(rng):
        keys = jax.random.split(rng, n + 1)
        states = jax.vmap(env.reset)(keys[1:], jnp.asarray(task_ids))
        ps = jax.vmap(lambda k: policy.init(k, {}))(keys[1:])

        def body(carry, key):
            states, ps, ever = carry
            obs = dict(states.obs, privileged=states)
            act, ps = jax.vmap(lambda o, p: policy.act(None, p, o, None, None))(obs, ps)
            rand = jax.random.uniform(key, act.shape, minval=-1, maxval=1)
            act = jnp.where(jnp.asarray(is_random)[:, None], rand, act)
            states = jax.vmap(env.step)(states, act)
            return (states, ps, ever | states.info["success"]), None

        init = (states, ps, jnp.zeros(n, bool))
        (states, _, ever), _ = jax.lax.scan(body, init, jax.random.split(keys[0], steps))
        return ever, states.info["success"]

    return jax.device_get(xla.jit(episode)(jax.random.key(seed)))


def test_the_grasp_of_a_round_object_turns_its_fingers_clear_of_a_plate_beside_it():
    """A bowl (8 x 8 cm) at the origin; the open fingers are 5.5 cm either side of the wrist, along the
    gripper's y. With nothing around, the first of its two grasp yaws (-pi/2 + the bowl's yaw, wrapped to
    [-pi/4, pi/4): 0 here). With the plate's 16 cm box touching the bowl along y, a finger at yaw 0 (fingers
    along world y) lands on it, so the wrist turns a quarter turn (fingers along x). A box with a narrow
    side keeps it whatever stands beside it."""
    import jax.numpy as jnp

    from sedino_jax.sim import libero_grasp

    bowl, box = jnp.array([0.04, 0.04, 0.025]), jnp.array([0.06, 0.035, 0.02])
    p_obj = jnp.array([0.0, 0.0, 0.025])
    plate = (jnp.array([[0.0, 0.04 + 0.08, 0.008]]), jnp.zeros(1), jnp.array([[0.08, 0.08, 0.008]]))
    none = (*plate, jnp.array([False]))
    beside = (*plate, jnp.array([True]))
    assert abs(float(libero_grasp.grasp_yaw(p_obj, 0.0, bowl, none))) < 1e-6
    assert int(libero_grasp.fingers_blocked(p_obj, 0.0, beside)) == 1  # the +y finger, over the plate's edge
    assert int(libero_grasp.fingers_blocked(p_obj, np.pi / 2, beside)) == 0
    assert abs(abs(float(libero_grasp.grasp_yaw(p_obj, 0.0, bowl, beside))) - np.pi / 2) < 1e-6
    # the box's narrow side is along y at yaw 0: fingers along y (yaw 0), plate or not
    assert abs(float(libero_grasp.grasp_yaw(p_obj, 0.0, box, none))) < 1e-6
    assert abs(float(libero_grasp.grasp_yaw(p_obj, 0.0, box, beside))) < 1e-6


@pytest.mark.slow
def test_the_expert_opens_turns_pushes_and_places_on_libero_goal(envs):
    """ExpertPolicy on held-out layouts of libero_goal: "open the top drawer and put the bowl inside" (pull
    the handle, then pick and place into the drawer's frame), "turn on the stove" (twist the knob) and "push
    the plate to the front of the stove" (the plate is wider than the fingers). Each ends with the env's goal
    test holding (tests/test_goals.py checks it against LIBERO's predicates by hand), within the suite's step
    limit; random actions on the first task do not."""
    env = envs["libero_goal"]
    tasks = [3, 7, 5, 3]
    assert env.instructions[3] == "open the top drawer and put the bowl inside"
    assert env.instructions[7] == "turn on the stove" and "push the plate" in env.instructions[5]
    ever, final = _expert_episodes(env, tasks, [False] * 3 + [True], int(env.tables.max_steps[0]), seed=7)
    assert ever[:3].all() and final[:3].all(), (ever, final)  # solved, and still solved at the end
    assert not ever[3]


@pytest.mark.slow
def test_the_expert_closes_the_drawer_and_the_microwave_on_libero_10(envs):
    """libero_10: "put the black bowl in the bottom drawer of the cabinet and close it" (the drawer starts
    open: place, then push the handle in) and "put the yellow and white mug in the microwave and close it"
    (place, then push the open door shut along its arc). Both take the expert under 240 of the 520 steps."""
    env = envs["libero_10"]
    assert "close it" in env.instructions[3] and "microwave" in env.instructions[9]
    ever, final = _expert_episodes(env, [3, 9], [False, False], 240, seed=11)
    assert ever.all() and final.all(), (ever, final)
