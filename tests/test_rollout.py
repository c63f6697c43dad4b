"""The policy seam and `rollout.evaluate`: a custom policy through the batched, jitted rollout gives what a
Python loop over single worlds with env.step gives; RolloutResult.summary() against numpy; demonstrations
with images; bad input is a SedinoError before anything compiles. Tiny settings: 2 worlds per round, 3
episodes, 4 steps, 32x32 images (MJX compiles slowly on a 2-core CPU: one compiled rollout per module)."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.cli import main
from sedino_jax.errors import SedinoError
from sedino_jax.sim import render, rollout, xla
from sedino_jax.sim.env import EnvConfig, TabletopEnv
from sedino_jax.sim.episode import resolve_policy
from sedino_jax.sim.policy import PRIVILEGED, ExpertPolicy, Policy, RandomPolicy

SEED, EPISODES, WORLDS, SIZE = 5, 3, 2, 32
BUDGETS = [2, 4, 3]  # per-task step budgets of tasks 0, 1, 2 (all others 4): episodes end at different steps
CAMS = ("agentview", "wrist")


class WavePolicy:
    """Deterministic, stateful, uses params and the instruction features: a(c) for step counter c."""

    name = "wave"

    def __init__(self):
        self.seen_obs_keys = None

    def init(self, rng, obs_spec):
        self.seen_obs_keys = sorted(obs_spec)
        return jnp.zeros((), jnp.int32)  # () step counter

    def act(self, params, c, obs, instruction_features, rng):
        assert PRIVILEGED not in obs  # a non-privileged policy sees only the observation
        return wave_action(params["gain"], c, instruction_features), c + 1


def wave_action(gain, c, feats):
    t = jnp.asarray(c, jnp.float32)
    return jnp.stack(
        [gain * jnp.cos(0.7 * t), gain * jnp.sin(0.7 * t), feats[0], -0.5 + 0.1 * t, feats[1]]
    )  # (5,)


@pytest.fixture(scope="module")
def env():
    env = TabletopEnv(EnvConfig(suite="spatial"))
    budgets = np.full(env.num_tasks, 4, np.int32)
    budgets[: len(BUDGETS)] = BUDGETS
    env.tables = env.tables._replace(max_steps=jnp.asarray(budgets))
    return env


@pytest.fixture(scope="module")
def features(env):
    k = np.arange(env.num_tasks, dtype=np.float32)
    return np.stack([0.1 * k - 0.3, 1.0 - 0.2 * k], axis=1)  # (num_tasks, 2)


@pytest.fixture(scope="module")
def result(env, features):
    policy = WavePolicy()
    out = rollout.evaluate(
        env,
        policy,
        {"gain": jnp.float32(0.8)},
        instruction_features=features,
        num_envs=WORLDS,
        episodes=EPISODES,
        seed=SEED,
        record=1,
        progress=False,
        demos=True,
        cameras=CAMS,
        image_size=SIZE,
    )
    assert policy.seen_obs_keys == ["proprio"]  # init got env.observation_spec
    return out


@pytest.fixture(scope="module")
def reference(env, features):
    """Each episode alone: reset from PRNGKey(seed + e), env.step in a Python loop, images by render()."""
    reset, step = xla.jit(env.reset), xla.jit(env.step)
    ids = {cam: env.mj_model.camera(cam).id for cam in CAMS}
    draw = {
        cam: jax.jit(functools.partial(render.render, env, camera_id=ids[cam], image_size=(SIZE, SIZE)))
        for cam in CAMS
    }
    budgets = np.asarray(env.tables.max_steps)
    steps = int(budgets.max())
    ref = {k: [] for k in ("task", "success", "length", "tcp", "proprio", "action", *CAMS)}
    for e in range(EPISODES):
        task = e % env.num_tasks
        k_reset, _, _ = jax.random.split(jax.random.PRNGKey(SEED + e), 3)
        state = reset(k_reset, task)
        tcp, proprio, actions, images = [np.asarray(state.obs["proprio"][:3])], [], [], {c: [] for c in CAMS}
        length, success = None, False
        for t in range(steps):
            for cam in CAMS:
                images[cam].append(np.asarray(draw[cam](state.data, geom_rgb=state.info["geom_rgb"])["rgb"]))
            action = wave_action(0.8, t, jnp.asarray(features[task]))
            proprio.append(np.asarray(state.obs["proprio"]))
            actions.append(np.asarray(action))
            state = step(state, action)
            tcp.append(np.asarray(state.obs["proprio"][:3]))
            if length is None and (bool(state.info["success"]) or t + 1 >= budgets[task]):
                length, success = t + 1, bool(state.info["success"])
        ref["task"].append(task)
        ref["success"].append(success)
        ref["length"].append(length)
        ref["tcp"].append(np.stack(tcp))
        ref["proprio"].append(np.stack(proprio))
        ref["action"].append(np.stack(actions))
        for cam in CAMS:
            ref[cam].append(np.stack(images[cam]))
    return {k: np.asarray(v) for k, v in ref.items()}


@pytest.mark.slow  # one compiled rollout and one compiled single-world step for the module
def test_custom_policy_equals_a_loop_over_single_worlds(result, reference):
    assert isinstance(WavePolicy(), Policy)
    np.testing.assert_array_equal(result.episode, np.arange(EPISODES))
    np.testing.assert_array_equal(result.task_id, np.arange(EPISODES) % 10)  # episode e -> task e % 10
    np.testing.assert_array_equal(result.seed, SEED + np.arange(EPISODES))  # and seed + e
    np.testing.assert_array_equal(result.success, reference["success"])
    np.testing.assert_array_equal(result.length, reference["length"])
    np.testing.assert_array_equal(result.length, BUDGETS)  # no success in 4 steps: each task's budget
    np.testing.assert_allclose(result.tcp_path, reference["tcp"], atol=1e-5)
    assert np.abs(np.diff(reference["tcp"], axis=1)).max() > 1e-3  # the policy moved the arm
    expected_valid = np.arange(result.episode_steps + 1)[None] <= np.asarray(BUDGETS)[:, None]
    np.testing.assert_array_equal(result.tcp_valid, expected_valid)
    assert result.policy == "wave" and result.num_envs == WORLDS and result.episode_steps == max(BUDGETS)
    assert result.suite == "spatial" and result.steps_per_second > 0


@pytest.mark.slow
def test_demos_record_images_proprio_actions_and_masks(result, reference):
    demos = result.demos
    steps = result.episode_steps
    assert set(demos.images) == set(CAMS)
    for cam in CAMS:
        images = demos.images[cam]
        assert images.shape == (EPISODES, steps, SIZE, SIZE, 3) and images.dtype == np.uint8
        diff = np.abs(images.astype(int) - reference[cam].astype(int))
        assert (diff == 0).mean() > 0.99 and diff.mean() < 0.5, (cam, diff.mean())
        assert images.std() > 5  # real pictures, not blanks
    np.testing.assert_allclose(demos.proprio, reference["proprio"], atol=1e-5)
    np.testing.assert_allclose(demos.action, reference["action"], atol=1e-6)
    np.testing.assert_array_equal(demos.valid, np.arange(steps)[None] < np.asarray(BUDGETS)[:, None])
    np.testing.assert_array_equal(demos.task_id, result.task_id)
    np.testing.assert_array_equal(demos.success, result.success)
    assert demos.instruction == tuple(result.instructions[t] for t in result.task_id)
    arrays = demos.arrays()
    assert set(arrays) == {
        "image_agentview",
        "image_wrist",
        "proprio",
        "action",
        "valid",
        "task_id",
        "success",
        "length",
        "instruction",
    }
    assert arrays["instruction"].dtype.kind == "U"  # loads without pickle
    # frames of the first world, every second step, 96x96
    assert result.frames.shape == (-(-steps // 2), 1, 96, 96, 3) and result.frames.dtype == np.uint8


@pytest.mark.slow
def test_demos_npz_round_trip(result, tmp_path):
    path = tmp_path / "demos.npz"
    rollout.save_demos(result.demos, str(path))
    with np.load(path) as loaded:
        for key, value in result.demos.arrays().items():
            np.testing.assert_array_equal(loaded[key], value)


@pytest.mark.slow
def test_result_is_a_pytree(result):
    leaves = jax.tree.leaves(result)
    assert any(leaf is result.success for leaf in leaves)
    doubled = jax.tree.map(lambda x: x, result)
    assert doubled.summary() == result.summary()


def _synthetic(task_id, success, length, instructions):
    n = len(task_id)
    return rollout.RolloutResult(
        episode=np.arange(n),
        task_id=np.asarray(task_id),
        seed=np.arange(n) + 100,
        success=np.asarray(success, bool),
        length=np.asarray(length),
        tcp_path=np.zeros((n, 11, 3), np.float32),
        tcp_valid=np.ones((n, 11), bool),
        suite="goal",
        policy="expert",
        num_envs=4,
        episode_steps=10,
        steps_per_second=123.5,
        device="cpu",
        instructions=tuple(instructions),
    )


def test_summary_schema_and_totals_against_numpy():
    rng = np.random.default_rng(0)
    n, tasks = 37, 5
    task_id = rng.integers(0, tasks, n)
    task_id[task_id == 3] = 4  # one task never run: absent from per_task
    success = rng.random(n) < 0.6
    length = rng.integers(1, 11, n)
    instructions = [f"instruction {t}" for t in range(tasks)]
    summary = _synthetic(task_id, success, length, instructions).summary()
    json.loads(json.dumps(summary))  # plain JSON types
    assert set(summary) == {
        "success_rate",
        "per_task",
        "steps_per_second",
        "episodes",
        "num_envs",
        "episode_steps",
        "suite",
        "policy",
        "device",
    }
    assert summary["episodes"] == n and summary["success_rate"] == pytest.approx(success.mean())
    assert (summary["num_envs"], summary["episode_steps"], summary["steps_per_second"]) == (4, 10, 123.5)
    assert (summary["suite"], summary["policy"], summary["device"]) == ("goal", "expert", "cpu")
    assert set(summary["per_task"]) == {str(t) for t in np.unique(task_id)}
    for key, row in summary["per_task"].items():
        mask = task_id == int(key)
        assert set(row) == {"instruction", "episodes", "success_rate", "mean_length"}
        assert row["instruction"] == instructions[int(key)]
        assert row["episodes"] == mask.sum()
        assert row["success_rate"] == pytest.approx(success[mask].mean())
        assert row["mean_length"] == pytest.approx(length[mask].mean())
    assert sum(r["episodes"] for r in summary["per_task"].values()) == n
    weighted = sum(r["success_rate"] * r["episodes"] for r in summary["per_task"].values()) / n
    assert weighted == pytest.approx(summary["success_rate"])


@pytest.mark.slow
def test_summary_of_the_rollout_matches_its_arrays(result):
    summary = result.summary()
    assert summary["episodes"] == EPISODES
    for t in range(EPISODES):
        row = summary["per_task"][str(t)]
        assert row["episodes"] == 1 and row["mean_length"] == BUDGETS[t]
        assert row["instruction"] == result.instructions[t]


def test_policy_names_map_to_the_two_implementations(env):
    assert isinstance(resolve_policy(env, "expert"), ExpertPolicy)
    random_policy = resolve_policy(env, "random")
    assert isinstance(random_policy, RandomPolicy) and random_policy.action_size == env.action_size == 5
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    state = random_policy.init(keys[0], env.observation_spec)
    actions, _ = jax.vmap(random_policy.act, in_axes=(None, None, None, None, 0))(None, state, {}, None, keys)
    actions = np.asarray(actions)
    assert actions.shape == (64, 5) and np.all(np.abs(actions) <= 1.0)
    assert actions.std(axis=0).min() > 0.3  # uniform on [-1, 1]: std 0.577
    with pytest.raises(SedinoError, match="unknown policy 'greedy'"):
        resolve_policy(env, "greedy")
    with pytest.raises(SedinoError, match="no init/act"):
        resolve_policy(env, object())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_envs": 0}, "--num-envs must be >= 1"),
        ({"num_envs": True}, "--num-envs must be an integer"),
        ({"episodes": 0}, "--episodes must be >= 1"),
        ({"seed": 2**31}, "--seed must be in"),
        ({"max_steps": 0}, "--max-steps must be >= 1"),
        ({"instruction_features": np.zeros((3, 2))}, r"expected \(10, P\)"),
        ({"demos": True, "cameras": ("top",)}, "unknown camera 'top'"),
        ({"demos": True, "image_size": 300}, "--image-size must be in 1..224"),
    ],
)
def test_bad_arguments_fail_before_compiling(env, kwargs, message):
    with pytest.raises(SedinoError, match=message):
        rollout.evaluate(env, "random", progress=False, **kwargs)


def test_cpu_rounds_are_planned_and_announced():
    worlds, rounds, note = rollout.plan_rounds(100_000, 100_000, "cpu")
    assert (worlds, rounds) == (rollout.CPU_MAX_WORLDS, 12_500)
    assert "100000 episodes as 12500 rounds of 8 worlds" in note
    assert rollout.plan_rounds(16, 40, "gpu") == (16, 3, None)
    assert rollout.plan_rounds(8, 9, "cpu") == (8, 2, None)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--num-envs", "0"], "--num-envs must be >= 1"),
        (["--episodes", "-3"], "--episodes must be >= 1"),
        (["--demos", "{tmp}/d.npz", "--cameras", "agentview,top"], "unknown camera 'top'"),
        (["--demos", "{tmp}/d.npz", "--image-size", "0"], "--image-size must be in 1..224"),
        (["--json", "{tmp}"], "is a directory"),
        (["--demos", "{tmp}/missing/d.npz"], "does not exist"),
    ],
)
def test_cli_rejects_bad_counts_and_outputs_up_front(tmp_path, capsys, extra, message):
    extra = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    assert main(["env", "rollout", "--suite", "spatial", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sedino env: error: "), err
    assert message in err[0]
    assert list(tmp_path.iterdir()) == []  # nothing written
