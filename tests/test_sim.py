"""The MJX tabletop environment: determinism, vmap = loop, success predicates, expert success, ray-cast images
against CPU MuJoCo's mj_ray, and numerical health under random actions. One env (all 40 tasks) and its
compiled functions are shared by every test, and with test_success_boundaries.py (the session fixture
`all_suites`: MJX compiles slowly on CPU)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.sim import render, scene, tasks, xla
from sedino_jax.sim.env import EnvConfig, State, TabletopEnv
from sedino_jax.sim.episode import episode_fn

# spatial task 0, goal task 0 (drawer), long task 9 (the worlds the tests read), then five more of all suites
TASKS = [0, 20, 39, 4, 13, 27, 31, 9]


@pytest.fixture(scope="module")
def env(all_suites):
    return all_suites.env


@pytest.fixture(scope="module")
def vreset(all_suites):
    return all_suites.reset


@pytest.fixture(scope="module")
def vstep(all_suites):
    return all_suites.step


@pytest.fixture(scope="module")
def batch(all_suites, vreset):
    """One world per entry of TASKS."""
    assert len(TASKS) == all_suites.worlds  # the batch the shared programs were compiled for
    return vreset(jax.random.split(jax.random.PRNGKey(7), len(TASKS)), jnp.asarray(TASKS))


def _world(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_scene_follows_the_mjx_rules():
    m = scene.build_model()
    assert m.nmat >= 1  # mjx.ray fails inside jit without a material
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)  # no cylinder rays in mjx.ray
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)  # contacts only from <pair>s
    assert m.npair == len(scene.MOVABLE) * 3 + 4
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    # UR5e kinematics: the chain's joint offsets reproduce the DH lengths
    pos = {n: m.body(n).pos for n in scene.ARM_LINKS}
    assert pos["shoulder_link"][2] == pytest.approx(scene.UR5E_D1)
    assert pos["forearm_link"][2] == pytest.approx(scene.UR5E_A2)
    assert pos["wrist_1_link"][2] == pytest.approx(scene.UR5E_A3)
    y_offsets = pos["upper_arm_link"][1] + pos["forearm_link"][1] + pos["wrist_2_link"][1]
    assert y_offsets == pytest.approx(scene.UR5E_D4)
    assert pos["wrist_3_link"][2] == pytest.approx(scene.UR5E_D5)
    assert pos["gripper"][1] == pytest.approx(scene.UR5E_D6)


def test_suites_have_ten_instructed_tasks():
    for suite in tasks.SUITES:
        listed = tasks.suite_tasks(suite)
        assert len(listed) >= 10
        assert len({t.instruction for t in listed}) == len(listed)
    assert len(tasks.suite_tasks("long")[0].goals) == 2


def test_reset_is_deterministic_per_seed(env, vreset, batch):
    again = vreset(jax.random.split(jax.random.PRNGKey(7), len(TASKS)), jnp.asarray(TASKS))
    for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(again), strict=False):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = vreset(jax.random.split(jax.random.PRNGKey(8), len(TASKS)), jnp.asarray(TASKS))
    pos, _, _ = jax.vmap(env.slot_state)(batch.data)
    pos2, _, _ = jax.vmap(env.slot_state)(other.data)
    assert np.abs(np.asarray(pos) - np.asarray(pos2)).max() > 1e-3  # another seed, another layout
    # home pose: TCP at the requested point, pointing down, fingers open, objects resting on the table
    tcp = np.asarray(batch.obs["proprio"][:, :3])
    np.testing.assert_allclose(tcp, np.tile([-0.17, 0.0, 0.25], (len(TASKS), 1)), atol=2e-3)
    assert np.all(np.asarray(pos[:, :, 2]) > 0.0)


def test_step_is_deterministic_and_vmap_equals_a_loop(env, vstep, batch):
    actions = jnp.asarray(
        [[1.0, 0.2, -0.5, 0.3, -1.0], [-0.4, 0.8, 0.1, -1.0, 1.0], [0.0, -1.0, 0.9, 0.5, 0.2]]
    )
    more = jax.random.uniform(jax.random.PRNGKey(2), (len(TASKS) - 3, 5), minval=-1.0)
    actions = jnp.concatenate([actions, more])
    s1, s2 = vstep(batch, actions), vstep(batch, actions)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2), strict=False):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    looped = xla.jit(lambda s, a: jax.lax.map(lambda sa: env.step(*sa), (s, a)))(batch, actions)
    np.testing.assert_allclose(np.asarray(s1.data.qpos), np.asarray(looped.data.qpos), atol=1e-5)
    np.testing.assert_allclose(np.asarray(s1.obs["proprio"]), np.asarray(looped.obs["proprio"]), atol=1e-5)
    # the controller moved the TCP the commanded way (world 0: +x, world 2: -y, +z)
    moved = np.asarray(s1.obs["proprio"][:, :3] - batch.obs["proprio"][:, :3])
    assert moved[0, 0] > 0.005 and moved[2, 1] < -0.005 and moved[2, 2] > 0.005


def test_action_size_and_observation_spec_match_the_env(env):
    assert env.action_size == 5
    traced = jax.eval_shape(env.reset, jax.random.PRNGKey(0), 0).obs
    assert env.observation_spec == {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in traced.items()}
    assert set(env.observation_spec) == {"proprio"}
    cam = TabletopEnv(EnvConfig(suite="spatial", camera="wrist", image_size=(8, 12)))
    traced = jax.eval_shape(cam.reset, jax.random.PRNGKey(0), 0).obs
    assert cam.observation_spec == {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in traced.items()}
    assert cam.observation_spec["rgb"].shape == (8, 12, 3) and cam.observation_spec["rgb"].dtype == jnp.uint8


def test_wrong_action_shapes_and_task_ids_are_errors(env, vstep, batch):
    from sedino_jax.sim.wrappers import VmapWrapper

    one = _world(batch, 0)
    for bad in (jnp.zeros(4), jnp.zeros((1, 5)), jnp.zeros(())):
        with pytest.raises(SedinoError, match=r"expected \(5,\)"):
            env.step(one, bad)
        with pytest.raises(SedinoError, match=r"expected \(5,\)"):
            jax.jit(env.step)(one, bad)  # shapes are static: the check holds under jit
    with pytest.raises(SedinoError, match=r"expected \(5,\)"):
        vstep(batch, jnp.zeros((len(TASKS), 6)))  # and under vmap
    batched = VmapWrapper(env)
    with pytest.raises(SedinoError, match=rf"actions of shape \(5,\) for {len(TASKS)} worlds"):
        batched.step(batch, jnp.zeros(5))
    key = jax.random.PRNGKey(0)
    for task in (env.num_tasks, -1, 1000):
        with pytest.raises(
            SedinoError, match=f"task id {task} out of range.*expected 0..{env.num_tasks - 1}"
        ):
            env.reset(key, task)
    with pytest.raises(SedinoError, match="task id 40 out of range"):
        batched.reset(jax.random.split(key, 2), jnp.asarray([3, 40]))
    with pytest.raises(SedinoError, match="task ids must be integers"):
        env.reset(key, 1.5)


def test_friction_reaches_the_finger_contacts():
    pair_friction = {}
    for friction in (0.7, 2.0):
        env = TabletopEnv(EnvConfig(suite="spatial", friction=friction))
        m = env.mj_model
        names = [
            (m.geom(int(m.pair_geom1[p])).name, m.geom(int(m.pair_geom2[p])).name) for p in range(m.npair)
        ]
        fingers = [
            p for p, (a, _) in enumerate(names) if a.startswith("finger_") and names[p][1] != "table_plane"
        ]
        assert len(fingers) == 2 * (len(scene.MOVABLE) + 1)  # both pads x (objects + drawer handle)
        np.testing.assert_allclose(m.pair_friction[fingers, :2], friction)
        pair_friction[friction] = np.asarray(env.mjx_model.pair_friction)[fingers, 0]
    np.testing.assert_allclose(pair_friction[0.7], 0.7, rtol=1e-6)  # and the MJX model the env steps
    with pytest.raises(SedinoError, match="friction must be a positive number"):
        TabletopEnv(EnvConfig(friction=float("nan")))


def test_out_of_range_actions_are_clipped(vstep, batch):
    big = jnp.asarray([[7.0, -9.0, 3.0, 4.0, 5.0]] * len(TASKS))
    clipped = jnp.clip(big, -1.0, 1.0)
    a, b = vstep(batch, big), vstep(batch, clipped)
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))


def _hand_set(env, state, slot: str, xyz, drawer=None):
    """A copy of `state` with one object teleported (qpos, body pose), at rest; optional drawer opening."""
    k = tasks.SLOTS.index(slot)
    adr, body = int(env.slot_qpos[k]), int(env.slot_bodies[k])
    data = state.data
    qpos = data.qpos.at[adr : adr + 3].set(jnp.asarray(xyz, jnp.float32))
    if drawer is not None:
        qpos = qpos.at[env.drawer_qpos].set(drawer)
    data = data.replace(
        qpos=qpos, xpos=data.xpos.at[body].set(jnp.asarray(xyz, jnp.float32)), qvel=jnp.zeros_like(data.qvel)
    )
    return state.replace(data=data)


def test_success_predicates_on_hand_set_states(env, batch):
    spatial0 = _world(batch, 0)  # "pick up the black bowl ... and place it on the plate"
    plate = np.asarray(env.receptacle_xy(spatial0.data)[0])
    rest = scene.MOVABLE["bowl_1"][1][2]
    assert not bool(env.goals_met(spatial0)[0])
    on = _hand_set(env, spatial0, "bowl_1", (plate[0] + 0.02, plate[1] - 0.03, rest))
    assert bool(env.goals_met(on)[0])
    lifted = _hand_set(env, spatial0, "bowl_1", (plate[0], plate[1], rest + 0.05))
    assert not bool(env.goals_met(lifted)[0])
    beside = _hand_set(env, spatial0, "bowl_1", (plate[0] + 0.1, plate[1], rest))
    assert not bool(env.goals_met(beside)[0])
    wrong_bowl = _hand_set(env, spatial0, "bowl_2", (plate[0], plate[1], rest))
    assert not bool(env.goals_met(wrong_bowl)[0])

    drawer_task = _world(batch, 1)  # "open the drawer of the cabinet"
    assert not bool(jnp.all(env.goals_met(drawer_task)))
    opened = _hand_set(
        env, drawer_task, "mug", np.asarray(drawer_task.data.xpos[env.slot_bodies[2]]), drawer=0.15
    )
    assert bool(jnp.all(env.goals_met(opened)))

    long9 = _world(batch, 2)  # red box in the basket AND black bowl to the left of the plate
    basket = np.asarray(env.receptacle_xy(long9.data)[1])
    plate = np.asarray(env.receptacle_xy(long9.data)[0])
    box_in = _hand_set(env, long9, "box_1", (basket[0], basket[1] + 0.05, scene.MOVABLE["box_1"][1][2]))
    np.testing.assert_array_equal(np.asarray(env.goals_met(box_in)), [True, False])
    both = _hand_set(env, box_in, "bowl_1", (plate[0], plate[1] + 0.14, rest))
    np.testing.assert_array_equal(np.asarray(env.goals_met(both)), [True, True])
    wrong_side = _hand_set(env, box_in, "bowl_1", (plate[0], plate[1] - 0.14, rest))
    np.testing.assert_array_equal(np.asarray(env.goals_met(wrong_side)), [True, False])


@pytest.mark.slow
def test_scripted_expert_succeeds(env):
    """A few seeds per suite here; 100 seeds per task are measured on the GPU (bench/RESULTS.md). The last
    world is a layout where the bowl, set down on the plate, never gets within 12 mm of its table rest height:
    the expert used to keep pushing down until the episode ran out (it must open after a while)."""
    task_ids = jnp.asarray([3, 17, 20, 21, 26, 32, 38])  # spatial, object, goal drawer + mug, long x 2
    rngs = jax.random.split(jax.random.PRNGKey(3), len(task_ids) - 1)
    rngs = jnp.concatenate([rngs, jax.random.fold_in(jax.random.PRNGKey(7000), 68)[None]])  # bowl stalls
    out = xla.jit(episode_fn(env, "expert", 300))(rngs, task_ids)
    assert np.asarray(out["success"]).all(), np.asarray(out["success"])
    assert np.all(np.asarray(out["length"]) < np.asarray(env.tables.max_steps)[np.asarray(task_ids)])


@pytest.mark.parametrize("camera", ["agentview", "wrist"])
def test_ray_cast_images_match_cpu_mj_ray(env, batch, camera):
    state = _world(batch, 1)
    cam = env.mj_model.camera(camera).id
    h, w = 24, 32
    images = jax.jit(lambda d, c: render.render(env, d, cam, (h, w), c))(state.data, state.info["geom_rgb"])
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos)
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos)
    d.mocap_quat[:] = np.asarray(state.data.mocap_quat)
    mujoco.mj_forward(m, d)
    dirs_cam = render.camera_rays(m.cam_fovy[cam], h, w)
    dirs = dirs_cam @ d.cam_xmat[cam].reshape(3, 3).T
    geomgroup = np.asarray(render.GEOMGROUP, np.uint8)
    ref_depth, ref_seg = np.zeros(h * w), np.zeros(h * w, np.int32)
    geom_id = np.zeros(1, np.int32)
    for p in range(h * w):
        dist = mujoco.mj_ray(m, d, d.cam_xpos[cam], dirs[p].astype(np.float64), geomgroup, 1, -1, geom_id)
        if geom_id[0] >= 0:
            ref_depth[p] = dist * -dirs_cam[p, 2]
            ref_seg[p] = env.geom_object[geom_id[0]]
    seg = np.asarray(images["segmentation"]).reshape(-1)
    depth = np.asarray(images["depth"]).reshape(-1)
    same = seg == ref_seg
    assert same.mean() > 0.99, same.mean()
    np.testing.assert_allclose(depth[same], ref_depth[same], atol=2e-3)
    assert len(np.unique(seg)) >= 3  # table, robot and objects are in view
    rgb = np.asarray(images["rgb"]).reshape(-1, 3)
    miss = ref_seg == 0
    if miss.any():
        np.testing.assert_allclose(rgb[miss], np.tile(render.SKY * 255, (miss.sum(), 1)), atol=1.0)
    assert rgb[~miss].std() > 5  # shaded, coloured geometry


PRIMITIVES = {
    "plane": (mujoco.mjtGeom.mjGEOM_PLANE, [(0.3, 0.4, 0.1), (0.0, 0.0, 0.1)]),
    "sphere": (mujoco.mjtGeom.mjGEOM_SPHERE, [(0.2, 0.0, 0.0)]),
    "capsule": (mujoco.mjtGeom.mjGEOM_CAPSULE, [(0.1, 0.25, 0.0)]),
    "ellipsoid": (mujoco.mjtGeom.mjGEOM_ELLIPSOID, [(0.3, 0.15, 0.08)]),
    "box": (mujoco.mjtGeom.mjGEOM_BOX, [(0.2, 0.05, 0.12), (0.02, 0.3, 0.3)]),
}


@pytest.mark.parametrize("name", list(PRIMITIVES))
def test_ray_primitive_tests_match_mju_ray_geom(name):
    """The fused caster's closed-form tests against MuJoCo's own, on rays from outside and inside each
    primitive, in random poses: the same hits and misses, the same distances."""
    geom_type, sizes = PRIMITIVES[name]
    rng = np.random.default_rng(int(geom_type))
    for size in sizes:
        size = np.asarray(size)
        quat = rng.normal(size=4)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat / np.linalg.norm(quat))
        pos = rng.normal(size=3) * 0.1
        n = 400
        pnt = pos + rng.normal(size=(n, 3)) * 0.4  # some start inside
        target = pos + rng.normal(size=(n, 3)) * 0.15  # most rays pass near the geom
        vec = target - pnt
        vec /= np.linalg.norm(vec, axis=-1, keepdims=True)
        vec[: n // 4] = rng.normal(size=(n // 4, 3))  # and some go anywhere, not unit length
        expected = np.array([mujoco.mju_rayGeom(pos, mat, size, pnt[i], vec[i], geom_type) for i in range(n)])
        rot = mat.reshape(3, 3)
        got = np.asarray(render.ray_geom(int(geom_type), size, (pnt - pos) @ rot, vec @ rot))  # geom frame
        got = np.where(np.isinf(got), -1.0, got)
        hit = expected >= 0
        assert 0.1 < hit.mean() < 0.95, hit.mean()  # both outcomes are exercised
        same = (got >= 0) == hit
        assert same.mean() >= 0.995, (name, size, np.flatnonzero(~same))
        both = same & hit
        np.testing.assert_allclose(got[both], expected[both], rtol=1e-4, atol=1e-5)


def test_fused_ray_caster_equals_mjx_ray(env, batch):
    """The default caster and the `mjx.ray` reference give the same images of the same worlds."""
    cam = env.mj_model.camera("agentview").id
    draw = {
        caster: jax.jit(jax.vmap(lambda d, c, caster=caster: render.render(env, d, cam, (20, 24), c, caster)))
        for caster in render.RAY_CASTERS
    }
    images = {caster: fn(batch.data, batch.info["geom_rgb"]) for caster, fn in draw.items()}
    fused, reference = jax.device_get(images["fused"]), jax.device_get(images["mjx"])
    assert (fused["segmentation"] == reference["segmentation"]).mean() >= 0.999
    same = fused["segmentation"] == reference["segmentation"]
    np.testing.assert_allclose(fused["depth"][same], reference["depth"][same], atol=1e-4)
    with pytest.raises(SedinoError, match="unknown ray caster 'warp'"):
        TabletopEnv(EnvConfig(camera="agentview", ray_caster="warp"))


@pytest.mark.slow
def test_no_nan_after_1000_random_steps(env, vstep, batch):
    state, key = batch, jax.random.PRNGKey(0)
    for _ in range(1000):
        key, k = jax.random.split(key)
        state = vstep(state, jax.random.uniform(k, (len(TASKS), 5), minval=-1.0, maxval=1.0))
    for leaf in jax.tree.leaves(state.data):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.isfinite(np.asarray(leaf)).all()
    pos, _, _ = jax.vmap(env.slot_state)(state.data)
    assert np.all(np.abs(np.asarray(pos)) < 5.0)  # nothing flew away


class _CountingEnv:
    """A tiny pure-JAX env with the TabletopEnv interface: the wrappers' logic without MJX compile time."""

    def reset(self, rng, task_id=None):
        task_id = jnp.asarray(0 if task_id is None else task_id, jnp.int32)
        step, success = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
        info = {"rng": rng, "task_id": task_id, "step": step, "success": success}
        return State(jax.random.uniform(rng, (3,)), {}, jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        info = dict(state.info, step=state.info["step"] + 1)
        return state.replace(data=state.data + action, info=info)


def test_episode_limit_and_auto_reset():
    """After the step budget a world is done and truncated, then replaced by a fresh draw of the same task."""
    from sedino_jax.sim.wrappers import wrap_for_training

    batched = wrap_for_training(_CountingEnv(), episode_length=2)
    states = batched.reset(jax.random.split(jax.random.PRNGKey(1), 2), jnp.asarray([0, 25]))
    step = xla.jit(batched.step)
    ones = jnp.ones((2, 3))
    s1 = step(states, ones)
    np.testing.assert_array_equal(np.asarray(s1.done), [0, 0])
    np.testing.assert_allclose(np.asarray(s1.data), np.asarray(states.data) + 1, rtol=1e-6)
    s2 = step(s1, ones)
    np.testing.assert_array_equal(np.asarray(s2.done), [1, 1])
    np.testing.assert_array_equal(np.asarray(s2.info["truncated"]), [1, 1])
    np.testing.assert_array_equal(np.asarray(s2.info["step"]), [0, 0])  # the fresh episode's counter
    np.testing.assert_array_equal(np.asarray(s2.info["task_id"]), [0, 25])
    assert np.all(np.asarray(s2.data) < 1.0)  # a fresh uniform draw, not the stepped data (>= 2)
    assert np.abs(np.asarray(s2.data - states.data)).max() > 1e-3  # and not the cached first state
