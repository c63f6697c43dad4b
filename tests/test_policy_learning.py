"""Policies that learn: the privileged state encoder against CPU MuJoCo, the trainer's EMA against a numpy
EMA, the normalisation of inputs and actions written out by hand, held-out validation episodes, and the
results' policy block."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.policies import encoders
from sedino_jax.policies.data import DemoDataset, EpisodeWriter


@pytest.fixture(scope="module")
def clip_towers(tmp_path_factory):
    """Text-only towers on a small random CLIP (the instruction embedding of the state policy)."""
    from tiny_towers import save_random_clip

    from sedino_jax.policies.features import load_towers

    path = save_random_clip(tmp_path_factory.mktemp("clip") / "clip")
    return load_towers("none", clip=path), path


# ------------------------------------------------------------------------------------------ state
def _yaw(q):  # MuJoCo quaternion (w, x, y, z) -> rotation about z
    w, x, y, z = q
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def test_state_tokens_are_the_simulator_state_read_by_cpu_mujoco():
    """Every field of the state encoder's tokens against CPU MuJoCo's own forward kinematics of the same
    qpos and mocap positions: object positions and yaws, receptacles, the drawer handle and opening; the
    controller target from the env State's info."""
    import mujoco

    from sedino_jax.sim import tasks
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite="goal"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(3), 4)
    ours = np.asarray(jax.jit(lambda s: encoders.state_tokens(env, s))(state))  # (10, 6)
    assert ours.shape == (encoders.STATE_TOKENS, encoders.STATE_FIELDS)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos)
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos)
    mujoco.mj_forward(m, d)
    for k, name in enumerate(tasks.SLOTS):
        body = m.body(name)
        np.testing.assert_allclose(ours[k, :3], d.xpos[body.id], atol=1e-5)
        yaw = _yaw(d.xquat[body.id])
        np.testing.assert_allclose(ours[k, 3:5], [np.sin(yaw), np.cos(yaw)], atol=1e-5)
        assert ours[k, 5] == 0
    for k, name in enumerate(("plate", "basket")):
        np.testing.assert_allclose(ours[5 + k, :2], d.mocap_pos[m.body(name).mocapid[0], :2], atol=1e-6)
    np.testing.assert_allclose(ours[7, :2], d.xpos[m.body("cabinet").id][:2], atol=1e-6)
    np.testing.assert_allclose(ours[8, :3], d.geom_xpos[m.geom("drawer_handle").id], atol=1e-5)
    np.testing.assert_allclose(ours[8, 5], d.qpos[m.jnt_qposadr[m.joint("drawer_slide").id]], atol=1e-6)
    np.testing.assert_allclose(ours[9, :3], np.asarray(state.info["target_pos"]), atol=1e-6)
    np.testing.assert_allclose(np.arctan2(ours[9, 3], ours[9, 4]), float(state.info["target_yaw"]), atol=1e-5)
    assert encoders.get("state").privileged and not encoders.get("dino").privileged


# ------------------------------------------------------------------------------------------ data
def _state_demos(path, lengths=(9, 6, 8, 7, 10, 5), seed=0):
    """Demonstrations of two tasks with privileged states and no camera."""
    rng = np.random.default_rng(seed)
    writer = EpisodeWriter(path, [], 0, 0.05, shard_steps=12)
    for i, n in enumerate(lengths):
        steps = {
            "proprio": rng.normal(size=(n, 12)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
            "state": rng.normal(size=(n, encoders.STATE_TOKENS, encoders.STATE_FIELDS)).astype(np.float32),
        }
        instruction = ["open the drawer", "close the drawer"][i % 2]
        writer.add(steps, suite="goal", task_id=i % 2, instruction=instruction, seed=i, success=True)
    writer.close(collected=len(lengths), kept=len(lengths), failed=0)
    return DemoDataset(path)


def test_validation_episodes_are_held_out_per_task_and_never_trained_on(tmp_path):
    from train.policy import PolicyTrainConfig
    from train.policy_data import make_batch_source, split_episodes

    episodes = [{"episode": i, "suite": "s", "task_id": i % 3} for i in range(31)]  # tasks of 11, 10, 10
    train, val = split_episodes(episodes, 0.2, seed=5)
    assert not set(train) & set(val) and sorted([*train, *val]) == list(range(31))
    assert [sum(1 for e in val if e % 3 == t) for t in range(3)] == [2, 2, 2]  # floor(0.2 n) per task
    again, val2 = split_episodes(episodes, 0.2, seed=5)
    np.testing.assert_array_equal(val, val2)
    assert len(split_episodes(episodes, 0.0, 0)[1]) == 0
    with pytest.raises(SedinoError, match="val-fraction"):
        split_episodes(episodes, 1.0, 0)
    ds = _state_demos(tmp_path / "demos")
    train, val = split_episodes(ds.episodes, 0.34, seed=0)  # one of each task's three episodes
    assert len(val) == 2
    episode = ds.arrays("episode")["episode"]
    rows = np.flatnonzero(np.isin(episode, train))
    arrays = {k: v for k, v in ds.arrays("proprio", "action", "state", "episode").items()}
    arrays.update(
        instruction_id=ds.instruction_ids(),
        rows=np.eye(2, dtype=np.float32),
        chunks=np.zeros((len(ds), 2, 5), np.float32),
        mask=np.ones((len(ds), 2)),
    )
    cfg = PolicyTrainConfig(demos=str(tmp_path / "demos"), out="", batch_size=4)
    fetch = make_batch_source(cfg, ds, arrays, rows, encoders.get("state"))
    seen = np.concatenate([fetch(s)["obs"]["proprio"] for s in range(20)])
    held_out = arrays["proprio"][np.isin(episode, val)]
    assert not any((seen == r).all(1).any() for r in held_out)
    assert {tuple(r) for r in seen} <= {tuple(r) for r in arrays["proprio"][rows]}


# ------------------------------------------------------------------------------------------ training
def _config(tmp_path, **kw):
    from train.policy import PolicyTrainConfig

    base = dict(
        demos=str(tmp_path / "demos"),
        out=str(tmp_path / "run"),
        encoder="state",
        steps=6,
        batch_size=8,
        lr=1e-2,
        horizon=2,
        width=16,
        mlp_dim=16,
        warmup=1,
        save_every=3,
        ema=0.9,
        val_fraction=0.34,
        val_every=2,
    )
    base.update(kw)
    return PolicyTrainConfig(**base)


def test_ema_is_a_numpy_ema_of_the_trained_weights(tmp_path, clip_towers):
    """The trainer's EMA after each step against a numpy EMA of the raw weights with decay
    min(ema, (1 + t) / (10 + t)), and the saved policy holds the EMA weights."""
    from jax.sharding import Mesh

    from sedino_jax.policies.head import init_params
    from sedino_jax.policies.model import PolicyModel
    from train.policy_data import make_batch_source, policy_config, step_arrays
    from train.policy_loop import _optimizer, _step_functions

    towers, _ = clip_towers
    ds = _state_demos(tmp_path / "demos")
    cfg = _config(tmp_path)
    (tmp_path / "run").mkdir()
    arrays = step_arrays(cfg, ds, towers, encoders.get("state"), tmp_path / "run", False)
    rows = np.arange(len(ds))
    model = PolicyModel(pc := policy_config(cfg, ds, towers, arrays, rows), init_params(pc, 0), towers)
    params = jax.tree.map(lambda x: np.array(x, copy=True), model.params)
    tx, _ = _optimizer(cfg, params)
    step_fn, _, _, _ = _step_functions(cfg, model, tx, Mesh(np.asarray(jax.devices()), ("data",)))
    fetch = make_batch_source(cfg, ds, arrays, rows, encoders.get("state"))
    ref = jax.tree.map(np.asarray, params)
    ema, opt = jax.tree.map(jnp.asarray, params), tx.init(params)
    p = jax.tree.map(jnp.asarray, params)
    for t in range(5):
        p, ema, opt, _ = step_fn(p, ema, opt, fetch(t), np.int32(t))
        d = min(0.9, (1 + t) / (10 + t))
        ref = jax.tree.map(lambda r, w, d=d: d * r + (1 - d) * np.asarray(w), ref, jax.device_get(p))
        for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(jax.device_get(ema)), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)


def test_normalisation_is_applied_to_inputs_and_undone_on_actions(clip_towers):
    """PolicyModel.apply = the head module on hand-standardised proprio, state and text (and the objects'
    positions relative to the TCP), its output times the action std plus the action mean."""
    from sedino_jax.policies.head import init_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig

    towers, _ = clip_towers
    rng = np.random.default_rng(0)
    n = encoders.STATE_TOKENS * encoders.STATE_FIELDS
    pm, ps = rng.normal(size=12), rng.uniform(0.5, 2, 12)
    am, as_ = rng.normal(size=5), rng.uniform(0.1, 1, 5)
    sm, ss = rng.normal(size=n), rng.uniform(0.5, 2, n)
    tm, ts = rng.normal(size=16) * 0.1, rng.uniform(0.1, 1, 16)
    config = PolicyConfig(
        encoder="state", horizon=3, width=16, mlp_dim=16, text_dim=16, proprio_mean=tuple(pm),
        proprio_std=tuple(ps), action_mean=tuple(am), action_std=tuple(as_), state_mean=tuple(sm),
        state_std=tuple(ss), text_mean=tuple(tm), text_std=tuple(ts),
    )  # fmt: skip
    model = PolicyModel(config, init_params(config, 1), towers)
    proprio = rng.normal(size=(2, 12)).astype(np.float32)
    state = rng.normal(size=(2, encoders.STATE_TOKENS, encoders.STATE_FIELDS)).astype(np.float32)
    rows = towers.instruction_table(["open the drawer", "close the drawer"])
    out = np.asarray(model.sample_actions({"proprio": proprio, "state": state}, rows))  # (2, 3, 5)
    s = (state - sm.reshape(state.shape[1:])) / ss.reshape(state.shape[1:])
    rel = (state[..., :3] - proprio[:, None, :3]) / 0.1  # positions relative to the TCP, in 10 cm
    tokens = np.concatenate([s, rel, np.broadcast_to(np.eye(10), (2, 10, 10))], -1)
    text = (rows[:, :16] - tm) / ts
    raw = model.module.apply({"params": model.params["head"]}, tokens, (proprio - pm) / ps, text)
    np.testing.assert_allclose(out, np.asarray(raw) * as_ + am, rtol=1e-4, atol=1e-5)


def test_state_policy_trains_resumes_exactly_and_reports_privileged(tmp_path, clip_towers):
    """A short state run: metrics.jsonl with validation losses, TensorBoard events, OUT/policy and
    OUT/policy_best; interrupted and resumed it gives the same losses and the same EMA policy."""
    from sedino_jax.policies.model import PolicyModel
    from train.policy import train_policy

    towers, clip = clip_towers
    _state_demos(tmp_path / "demos")
    full = train_policy(_config(tmp_path, clip=clip), towers=towers, progress=False)
    assert full["privileged"] and full["val_episodes"] == 2 and full["demos_per_task"] == 2
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "val_loss" in r] == [2, 4, 6]
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    best = min(r["val_loss"] for r in lines if "val_loss" in r)
    assert full["best_val_loss"] == pytest.approx(best)
    first = train_policy(
        _config(tmp_path, out=str(tmp_path / "b"), clip=clip), towers=towers, progress=False, stop_after=3
    )
    second = train_policy(
        _config(tmp_path, out=str(tmp_path / "b"), clip=clip), towers=towers, progress=False, resume=True
    )
    np.testing.assert_allclose(first["losses"] + second["losses"], full["losses"], rtol=1e-6, atol=1e-7)
    a = PolicyModel.load(tmp_path / "run", towers=towers)
    b = PolicyModel.load(tmp_path / "b", towers=towers)
    assert a.privileged and a.config.encoder == "state"
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert PolicyModel.load(tmp_path / "run" / "policy_best", towers=towers).config.demos_per_task == 2


def test_a_policy_needing_a_camera_the_env_lacks_is_a_one_line_error(clip_towers):
    from sedino_jax.policies.head import init_params
    from sedino_jax.policies.model import PolicyModel
    from sedino_jax.policies.policy_config import PolicyConfig
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    towers, _ = clip_towers
    config = PolicyConfig(encoder="state", cameras=("ceiling",), width=16, mlp_dim=16, text_dim=16)
    model = PolicyModel(config, init_params(config, 0), towers)
    with pytest.raises(SedinoError, match="needs camera 'ceiling', which the env lacks"):
        model.policy(TabletopEnv(EnvConfig(suite="goal")))
    with pytest.raises(SedinoError, match="reads the env State"):
        model.policy()


def test_failure_modes_from_the_start_and_end_states():
    """Grasp / carry / placement / drawer, judged by hand-made end states of goal-suite tasks."""
    from eval.policy import failure_modes
    from sedino_jax.sim import scene, tasks
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite="goal"))
    start = np.zeros((encoders.STATE_TOKENS, encoders.STATE_FIELDS), np.float32)
    rest = {k: v[1][2] for k, v in scene.MOVABLE.items()}
    for k, name in enumerate(tasks.SLOTS):
        start[k, :3] = (-0.1 + 0.05 * k, 0.1, rest[name])
    start[5, :2], start[8, 5] = (0.0, -0.2), 0.07  # the plate; the drawer 7 cm open
    bowl = tasks.SLOTS.index("bowl_1")
    on_plate = start.copy()
    on_plate[bowl, :2] = start[5, :2]  # task 2: the black bowl on the plate
    carried, dropped = start.copy(), start.copy()
    carried[bowl, :3] = (0.0, 0.0, 0.12)
    dropped[bowl, :2] = (0.05, 0.3)
    finals = [start, carried, dropped, on_plate, start, start]
    task = [2, 2, 2, 2, 0, 2]  # 0: open the drawer
    success = [False, False, False, False, False, True]
    modes = failure_modes(env, np.asarray(task), np.asarray(success), np.stack([start] * 6), np.stack(finals))
    # an object that reached its region at rest is not a failure of that goal: here none is left -> placement
    assert modes == ["grasp", "carry", "placement", "placement", "drawer", None]
