"""Policies on tower features: metrics against numpy, the episode format and its reader, behaviour cloning
(resume reproduces the losses), a cloned visual SeDINO policy beating random actions on held-out seeds, and
the jitted closed-loop evaluation equal to a host loop over single worlds.

MJX compiles slowly on a 2-core CPU, so one rollout program is compiled for the module: a policy that runs
the scripted expert, the learned policy or random actions by a `mode` in its params (the same branches as
ExpertPolicy, LearnedPolicy and RandomPolicy). It collects the demonstrations, evaluates the cloned policy
and the random one. The host loop (evaluate_host, one world per round) compiles the batched reset/step once.
Tiny towers: transformers DINOv2-with-registers and CLIP with random weights, saved and converted with
`sedino convert`; frames of 28x28 pixels (2x2 DINOv2 patches).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.cli import main as sedino_main
from sedino_jax.errors import SedinoError
from sedino_jax.policies import metrics
from sedino_jax.policies.data import DemoDataset, EpisodeWriter, action_chunks
from sedino_jax.sim import expert as expert_lib
from sedino_jax.sim import xla
from sedino_jax.sim.env import EnvConfig, TabletopEnv
from sedino_jax.sim.episode import episode_fn
from sedino_jax.sim.policy import PRIVILEGED

SIZE = 28  # rendered frames and DINOv2 input: 2 x 2 patches of 14
TASK = 1  # goal suite: "close the drawer of the cabinet" (push the half-open drawer in; ~32 expert steps)
BUDGET = 60  # step budget of every task in the test env
WORLDS = 4
SEED = 0
DEMO_EPISODES = [TASK + 10 * k for k in range(12)]  # episode e runs task e % 10 from PRNGKey(SEED + e)
HELD_OUT = [TASK + 10 * k for k in range(1000, 1008)]
EXPERT, LEARNED, RANDOM = 0, 1, 2
DRAWER_LO, DRAWER_HI = 0.070, 0.075  # initial drawer opening (m) in the test env


# ------------------------------------------------------------------------------------------ metrics
def test_wilson_interval_matches_the_textbook_formula():
    z = 1.959963984540054
    for k, n in [(0, 10), (5, 10), (10, 10), (37, 50), (1, 3)]:
        p = k / n
        lo = (p + z**2 / (2 * n) - z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))) / (1 + z**2 / n)
        hi = (p + z**2 / (2 * n) + z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))) / (1 + z**2 / n)
        np.testing.assert_allclose(metrics.wilson_interval(k, n), (lo, hi), rtol=1e-12)
    np.testing.assert_allclose(metrics.wilson_interval(5, 10), (0.2366, 0.7634), atol=1e-4)  # published value
    assert metrics.wilson_interval(0, 0) == (0.0, 1.0)


def test_jerk_and_path_length_against_numpy():
    dt = 0.05
    t = np.arange(30) * dt
    a = np.array([0.3, -0.2, 0.1])
    cubic = a * t[:, None] ** 3 + 0.5 * t[:, None]  # third derivative 6a everywhere: differences are exact
    np.testing.assert_allclose(metrics.mean_squared_jerk(cubic, 29, dt), np.sum((6 * a) ** 2), rtol=1e-6)
    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(0, 0.01, (41, 3)), 0)
    length = 25  # positions 0..25 belong to the episode; the rest is padding
    d3 = np.diff(path[: length + 1], n=3, axis=0) / dt**3
    np.testing.assert_allclose(
        metrics.mean_squared_jerk(path, length, dt), np.mean(np.sum(d3**2, -1)), rtol=1e-12
    )
    steps = np.linalg.norm(np.diff(path[: length + 1], axis=0), axis=-1)
    np.testing.assert_allclose(metrics.path_length(path, length), steps.sum(), rtol=1e-12)
    assert np.isnan(metrics.mean_squared_jerk(path, 2, dt))  # 3 points: no third difference


def test_summarise_groups_by_suite_and_task():
    rows = []
    rng = np.random.default_rng(1)
    for i in range(23):
        rows.append(
            {
                "suite": "goal" if i % 3 else "long",
                "task_id": i % 4,
                "instruction": f"task {i % 4}",
                "seed": i,
                "success": bool(rng.random() < 0.6),
                "length": int(rng.integers(5, 50)),
                "jerk": float(rng.random()),
                "path_length": float(rng.random()),
            }
        )
    out = metrics.summarise(rows)
    for suite in ("goal", "long"):
        mine = [r for r in rows if r["suite"] == suite]
        k = sum(r["success"] for r in mine)
        assert out[suite]["episodes"] == len(mine) and out[suite]["successes"] == k
        assert out[suite]["ci95"] == list(metrics.wilson_interval(k, len(mine)))
        np.testing.assert_allclose(out[suite]["jerk"], np.mean([r["jerk"] for r in mine]))
        for t, row in out[suite]["per_task"].items():
            task_rows = [r for r in mine if r["task_id"] == int(t)]
            np.testing.assert_allclose(row["mean_length"], np.mean([r["length"] for r in task_rows]))
            np.testing.assert_allclose(row["success_rate"], np.mean([r["success"] for r in task_rows]))


# ------------------------------------------------------------------------------------------ data
def _synthetic_demos(path, lengths=(7, 5, 9, 4), size=SIZE, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    writer = EpisodeWriter(path, ["agentview"], size, 0.05, shard_steps=10)
    episodes = []
    for i, n in enumerate(lengths):
        steps = {
            "proprio": rng.normal(size=(n, 12)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
            "image_agentview": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        }
        writer.add(
            steps,
            suite="goal",
            task_id=i % 2,
            instruction=["open the drawer", "close the drawer"][i % 2],
            seed=i,
            success=True,
        )
        episodes.append(steps)
    writer.close(collected=len(lengths), kept=len(lengths), failed=0)
    return {"episodes": episodes}


def test_episode_format_round_trip_and_deterministic_batches(tmp_path):
    made = _synthetic_demos(tmp_path / "demos")
    ds = DemoDataset(tmp_path / "demos")
    # a shard closes once it holds >= 10 steps, never inside an episode: (7 + 5), (9 + 4)
    assert ds.index["num_shards"] == 2 and [e["shard"] for e in ds.episodes] == [0, 0, 1, 1]
    assert len(ds) == 25 and [e["length"] for e in ds.episodes] == [7, 5, 9, 4]
    arrays = ds.arrays("proprio", "action", "episode", "step", "image_agentview")
    for e, steps in zip(ds.episodes, made["episodes"], strict=True):
        rows = slice(sum(x["length"] for x in ds.episodes[: e["episode"]]), None)
        np.testing.assert_array_equal(arrays["action"][rows][: e["length"]], steps["action"])
        np.testing.assert_array_equal(
            arrays["image_agentview"][rows][: e["length"]], steps["image_agentview"]
        )
    np.testing.assert_array_equal(ds.instruction_ids(), np.repeat([0, 1, 0, 1], [7, 5, 9, 4]))
    # chunks against a loop: the next H actions of the same episode, the last one repeated past the end
    chunks, mask = action_chunks(arrays["action"], arrays["episode"], 3)
    for s in range(len(ds)):
        e, t = arrays["episode"][s], arrays["step"][s]
        acts = made["episodes"][e]["action"]
        for k in range(3):
            assert mask[s, k] == (t + k < len(acts))
            np.testing.assert_array_equal(chunks[s, k], acts[min(t + k, len(acts) - 1)])
    one = list(ds.iterate(8, seed=3, epoch=0, horizon=3))
    again = list(ds.iterate(8, seed=3, epoch=0, horizon=3))
    other = list(ds.iterate(8, seed=3, epoch=1, horizon=3))
    assert len(one) == 3 and one[0]["images"]["agentview"].shape == (8, SIZE, SIZE, 3)
    assert one[0]["actions"].shape == (8, 3, 5) and one[0]["action_mask"].shape == (8, 3)
    for a, b in zip(one, again, strict=True):
        np.testing.assert_array_equal(a["proprio"], b["proprio"])
    assert not np.array_equal(one[0]["proprio"], other[0]["proprio"])
    rows = ds.batch_indices(4, 8, seed=3)  # step 4 = epoch 1, batch 1
    np.testing.assert_array_equal(rows, ds.permutation(3, 1)[8:16])


def test_bad_demonstration_folders_are_sedino_errors(tmp_path):
    with pytest.raises(SedinoError, match="no index.json"):
        DemoDataset(tmp_path)
    _synthetic_demos(tmp_path / "d")
    with pytest.raises(SedinoError, match="already holds"):
        EpisodeWriter(tmp_path / "d", ["agentview"], SIZE, 0.05)


# ------------------------------------------------------------------------------------------ towers
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Tiny transformers DINOv2-with-registers and CLIP models saved and converted with `sedino convert`, and
    a random aligner."""
    import torch
    from transformers import CLIPConfig, CLIPModel, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    from sedino_jax.encoder.aligner import Aligner

    root = tmp_path_factory.mktemp("policy_towers")
    torch.manual_seed(0)
    dino = Dinov2WithRegistersModel(
        Dinov2WithRegistersConfig(
            hidden_size=32,
            num_hidden_layers=2,
            num_attention_heads=4,
            intermediate_size=64,
            image_size=56,
            patch_size=14,
            num_register_tokens=4,
        )
    ).eval()
    clip = CLIPModel(
        CLIPConfig(
            text_config=dict(
                hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2
            ),
            vision_config=dict(
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=1,
                num_attention_heads=2,
                image_size=32,
                patch_size=16,
            ),
            projection_dim=16,
        )
    ).eval()
    dino.save_pretrained(root / "hf_dino")
    clip.save_pretrained(root / "hf_clip")
    assert sedino_main(["convert", "dinov2", str(root / "hf_dino"), str(root / "dino")]) == 0
    assert sedino_main(["convert", "clip", str(root / "hf_clip"), str(root / "clip")]) == 0
    Aligner.random(16, 32, seed=3).save(root / "aligner")
    return root


def _towers(checkpoints, encoder):
    from sedino_jax.policies.features import load_towers

    return load_towers(
        encoder,
        clip=str(checkpoints / "clip"),
        dinov2=str(checkpoints / "dino"),
        aligner=str(checkpoints / "aligner"),
        tower_size=SIZE,
        grid=2,
        max_tags=4,
    )


@pytest.fixture(scope="module")
def towers(checkpoints):
    return _towers(checkpoints, "sedino")


def test_tower_features_match_the_encoder_and_the_towers(checkpoints, towers):
    """ṽ pooled 2x2 -> 2x2 is ṽ itself: equal to SedinoEncoder.encode_arrays on the same normalised frames;
    the CLIP and DINOv2 variants equal the towers' own patch tokens."""
    from sedino_jax.encoder.encoder import SedinoEncoder
    from sedino_jax.towers.image import IMAGENET_MEAN, IMAGENET_STD, normalize

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    instructions = ["close the drawer of the cabinet", "put the black bowl on the plate"]
    rows = towers.instruction_table(instructions)
    ours = np.asarray(towers.features(towers.params, jnp.asarray(frames), jnp.asarray(rows)))  # (2, 4, 32)
    encoder = SedinoEncoder(towers.dinov2, towers.clip, towers.aligner, image_size=SIZE, max_tags=4)
    text, mask = encoder.pad_tags(encoder.extract_tags(instructions))
    ref = encoder.encode_arrays(normalize(frames, IMAGENET_MEAN, IMAGENET_STD), text, mask).features
    np.testing.assert_allclose(ours, np.asarray(ref).reshape(2, 4, 32), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(rows[:, :16], np.asarray(towers.clip.encode_text(instructions)), rtol=1e-5)
    dino = _towers(checkpoints, "dino")
    v = dino.dinov2(normalize(frames, IMAGENET_MEAN, IMAGENET_STD)).patch_tokens  # (2, 2, 2, 32)
    np.testing.assert_allclose(
        np.asarray(dino.features(dino.params, jnp.asarray(frames), jnp.asarray(rows))),
        np.asarray(v).reshape(2, 4, 32),
        rtol=1e-4,
        atol=1e-5,
    )


def test_pool_grid_is_area_averaging():
    from sedino_jax.policies.features import pool_grid

    x = np.random.default_rng(0).normal(size=(1, 4, 6, 3)).astype(np.float32)
    ours = np.asarray(pool_grid(jnp.asarray(x), 2))  # (1, 4, 3)
    ref = x.reshape(1, 2, 2, 2, 3, 3).mean((2, 4)).reshape(1, 4, 3)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6)
    y = np.random.default_rng(1).normal(size=(1, 3, 3, 2)).astype(np.float32)  # 3 patches into 2 cells
    w = np.array([[2 / 3, 1 / 3, 0], [0, 1 / 3, 2 / 3]])
    np.testing.assert_allclose(
        np.asarray(pool_grid(jnp.asarray(y), 2)).reshape(1, 2, 2, 2),
        np.einsum("ih,bhwd,jw->bijd", w, y, w),
        rtol=1e-5,
        atol=1e-6,
    )


# ------------------------------------------------------------------------------------------ training
def _train_config(demos, out, **kw):
    from train.policy import PolicyTrainConfig

    base = dict(
        demos=str(demos),
        out=str(out),
        encoder="dino",
        steps=8,
        batch_size=8,
        lr=1e-3,
        horizon=3,
        width=32,
        mlp_dim=64,
        grid=2,
        tower_size=SIZE,
        save_every=4,
        warmup=2,
    )
    base.update(kw)
    return PolicyTrainConfig(**base)


def test_resumed_training_reproduces_the_uninterrupted_losses(tmp_path, checkpoints):
    from train.policy import train_policy

    _synthetic_demos(tmp_path / "demos")
    dino = _towers(checkpoints, "dino")
    full = train_policy(_train_config(tmp_path / "demos", tmp_path / "a"), towers=dino, progress=False)
    assert len(full["losses"]) == 8
    first = train_policy(
        _train_config(tmp_path / "demos", tmp_path / "b"), towers=dino, progress=False, stop_after=4
    )
    assert first["steps"] == 4 and len(first["losses"]) == 4
    with pytest.raises(SedinoError, match="--resume"):
        train_policy(_train_config(tmp_path / "demos", tmp_path / "b"), towers=dino, progress=False)
    second = train_policy(
        _train_config(tmp_path / "demos", tmp_path / "b"), towers=dino, progress=False, resume=True
    )
    assert second["start_step"] == 4
    np.testing.assert_allclose(first["losses"] + second["losses"], full["losses"], rtol=1e-6, atol=1e-7)
    logged = [json.loads(line)["loss"] for line in (tmp_path / "b" / "losses.jsonl").read_text().splitlines()]
    np.testing.assert_allclose(logged, full["losses"], rtol=1e-6, atol=1e-7)
    # the feature cache was built once from the frames and reused by the resumed run
    cached = np.load(tmp_path / "b" / "features-dino.npy")
    ds = DemoDataset(tmp_path / "demos")
    frames = ds.arrays("image_agentview")["image_agentview"]
    rows = dino.instruction_table(ds.instructions)[ds.instruction_ids()]
    direct = np.asarray(dino.features(dino.params, jnp.asarray(frames), jnp.asarray(rows)))
    np.testing.assert_allclose(cached.astype(np.float32), direct, rtol=2e-3, atol=2e-3)  # float16 cache


# ------------------------------------------------------------------------------------------ closed loop
class ModePolicy:
    """Expert (mode 0), the learned policy (1) or uniform random actions (2), chosen by params["mode"]; the
    branches are ExpertPolicy's, LearnedPolicy's and RandomPolicy's acts."""

    name = "mode"
    privileged = True

    def __init__(self, env, learned):
        self.env, self.learned = env, learned

    def init(self, rng, obs_spec):
        return expert_lib.init(), self.learned.init(rng, obs_spec)

    def act(self, params, state, obs, features, rng):
        expert_state, learned_state = state

        def expert(_):
            action, s = expert_lib.act(self.env, obs[PRIVILEGED], expert_state)
            return action, (s, learned_state)

        def learned(_):
            action, s = self.learned.act(params["policy"], learned_state, obs, features, rng)
            return action, (expert_state, s)

        def random(_):
            return jax.random.uniform(rng, (5,), minval=-1.0, maxval=1.0), state

        return jax.lax.switch(params["mode"], [expert, learned, random], None)


@pytest.fixture(scope="module")
def env():
    env = TabletopEnv(EnvConfig(suite="goal", camera="agentview", image_size=(SIZE, SIZE)))
    # every task gets BUDGET steps; the drawer starts 7.0-7.5 cm open (the suite draws 6-9 cm): with 2x2
    # patches of tiny random towers the policy cannot see a 3 cm shift of the handle, so the CPU test keeps
    # the handle's spread small and leaves the object layout random
    env.tables = env.tables._replace(
        max_steps=jnp.full((env.num_tasks,), BUDGET, jnp.int32),
        drawer=jnp.tile(jnp.asarray([[DRAWER_LO, DRAWER_HI]], jnp.float32), (env.num_tasks, 1)),
    )
    return env


def _config(towers, **kw):
    from sedino_jax.policies.policy_config import PolicyConfig

    fields = dict(
        encoder="sedino",
        horizon=4,
        width=64,
        mlp_dim=128,
        image_size=SIZE,
        tower_size=SIZE,
        grid=2,
        max_tags=4,
        dim=towers.dim,
        text_dim=towers.text_dim,
    )
    fields.update(kw)
    return PolicyConfig(**fields)


@pytest.fixture(scope="module")
def untrained(towers):
    from sedino_jax.policies.head import init_head_params
    from sedino_jax.policies.model import PolicyModel

    config = _config(towers)
    return PolicyModel(config, init_head_params(config, 0), towers)


@pytest.fixture(scope="module")
def program(env, untrained):
    """The module's one compiled rollout: WORLDS worlds, BUDGET steps, agentview frames recorded."""
    return xla.jit(
        episode_fn(
            env,
            ModePolicy(env, untrained.policy(env)),
            BUDGET,
            demos=True,
            cameras=("agentview",),
            image_size=(SIZE, SIZE),
        )
    )


def _run(program, env, model, mode, episodes):
    """Episodes `episodes` in rounds of WORLDS through the compiled program; per-episode numpy arrays."""
    params = {"mode": jnp.int32(mode), "policy": model.rollout_params}
    table = model.instruction_table(env.instructions)
    parts = []
    for r in range(0, len(episodes), WORLDS):
        ep = np.asarray(episodes[r : r + WORLDS])
        assert len(ep) == WORLDS
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(SEED + ep, jnp.int32))
        task_ids = jnp.asarray(ep % env.num_tasks, jnp.int32)
        out = jax.device_get(program(rngs, task_ids, params, jnp.asarray(table)[task_ids]))
        parts.append(
            {
                "episode": ep,
                "task_id": np.asarray(task_ids),
                "success": out["success"],
                "length": out["length"],
                "tcp": np.swapaxes(out["tcp"], 0, 1),
                "proprio": np.swapaxes(out["proprio"], 0, 1),
                "action": np.swapaxes(out["action"], 0, 1),
                "image": np.swapaxes(out["image_agentview"], 0, 1),
            }
        )
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="module")
def demos(tmp_path_factory, program, env, untrained):
    out = _run(program, env, untrained, EXPERT, DEMO_EPISODES)
    assert out["success"].mean() >= 0.75, out["success"]  # the expert closes the drawer
    path = tmp_path_factory.mktemp("demos") / "close_drawer"
    writer = EpisodeWriter(path, ["agentview"], SIZE, env.config.ctrl_dt, shard_steps=200)
    for i in np.flatnonzero(out["success"]):
        n = int(out["length"][i])
        writer.add(
            {
                "proprio": out["proprio"][i, :n],
                "action": out["action"][i, :n],
                "image_agentview": out["image"][i, :n],
            },
            suite="goal",
            task_id=TASK,
            instruction=env.instructions[TASK],
            seed=int(SEED + out["episode"][i]),
            success=True,
        )
    writer.close(collected=len(out["success"]), kept=int(out["success"].sum()))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, demos, towers):
    from sedino_jax.policies.model import PolicyModel
    from train.policy import train_policy

    out = tmp_path_factory.mktemp("bc")
    report = train_policy(
        _train_config(
            demos,
            out,
            encoder="sedino",
            steps=300,
            batch_size=64,
            horizon=4,
            width=64,
            mlp_dim=128,
            save_every=300,
            warmup=20,
        ),
        towers=towers,
        progress=False,
    )
    assert report["final_loss"] < 0.5 * report["first_loss"]
    return PolicyModel.load(out, towers=towers)


@pytest.fixture(scope="module")
def cloned(program, env, trained):
    return _run(program, env, trained, LEARNED, HELD_OUT)


@pytest.mark.slow
def test_cloned_policy_beats_random_actions_on_held_out_seeds(program, env, trained, cloned):
    random = _run(program, env, trained, RANDOM, HELD_OUT)
    # measured here: the cloned policy closes the drawer in 2 of the 8 held-out episodes, random actions in 0
    assert cloned["success"].sum() >= 1
    assert cloned["success"].mean() > random["success"].mean(), (cloned["success"], random["success"])
    assert np.all(cloned["length"][cloned["success"]] < BUDGET)


class Replay:
    """A host-side policy replaying recorded actions (E, T, 5), one episode per round of one world."""

    def __init__(self, actions):
        self.actions, self.episode, self.t = actions, -1, 0

    def reset(self, n):
        assert n == 1
        self.episode, self.t = self.episode + 1, 0

    def __call__(self, obs, instructions):
        assert obs["rgb"].shape == (1, SIZE, SIZE, 3) and obs["proprio"].shape == (1, 12)
        self.t += 1
        return self.actions[self.episode, self.t - 1][None]


@pytest.mark.slow
def test_jitted_evaluation_equals_a_host_loop_over_single_worlds(env, trained, cloned, tmp_path):
    """The held-out episodes of the jitted scan (4 worlds in one program, the cloned policy inside) against
    evaluate_host with one world per round: replaying the scan's actions gives the same episode ends, paths
    and metrics; the policy itself run on the host side (ModelClient) gives the same successes."""
    from eval.policy import ModelClient, evaluate_host, recompute, write_outputs

    host = evaluate_host(
        Replay(cloned["action"]), env=env, episode_ids=HELD_OUT, num_envs=1, seed=SEED, progress=False
    )
    rows = host["episode_results"]
    assert [r["seed"] for r in rows] == [SEED + e for e in HELD_OUT]
    np.testing.assert_array_equal([r["success"] for r in rows], cloned["success"])
    np.testing.assert_array_equal([r["length"] for r in rows], cloned["length"])
    host_paths = host["_tcp_paths"]["goal"]  # (E, T + 1, 3)
    valid = np.arange(BUDGET + 1)[None] <= cloned["length"][:, None]
    np.testing.assert_allclose(host_paths[valid], cloned["tcp"][valid], atol=1e-4)
    dt = env.config.ctrl_dt
    for r, path, n in zip(rows, cloned["tcp"], cloned["length"], strict=True):
        np.testing.assert_allclose(r["path_length"], metrics.path_length(path, n), rtol=1e-3)
        np.testing.assert_allclose(r["jerk"], metrics.mean_squared_jerk(path, n, dt), rtol=2e-2)
    client = evaluate_host(
        ModelClient(trained, env), env=env, episode_ids=HELD_OUT[:4], num_envs=1, seed=SEED, progress=False
    )
    np.testing.assert_array_equal([r["success"] for r in client["episode_results"]], cloned["success"][:4])
    block = host["suites"]["goal"]
    assert block["episodes"] == len(HELD_OUT)
    assert block["success_rate"] == pytest.approx(cloned["success"].mean())
    # the results files: JSON + per-episode rows from which the JSON is recomputed, table and pictures
    write_outputs(host, tmp_path / "res.json", plots=tmp_path / "plots", label="sedino")
    saved = json.loads((tmp_path / "res.json").read_text())
    assert set(saved) >= {"suites", "episodes", "steps_per_second", "device"}
    again = recompute(tmp_path / "res.episodes.jsonl")
    for key in ("success_rate", "ci95", "mean_length", "jerk", "path_length"):
        assert again["goal"][key] == pytest.approx(saved["suites"]["goal"][key])
    assert "| sedino | goal |" in (tmp_path / "plots" / "results.md").read_text()
    for png in ("success.png", "trajectories.png"):
        assert (tmp_path / "plots" / png).stat().st_size > 1000


def test_cli_errors_before_compiling(tmp_path, capsys):
    assert (
        sedino_main(["collect", "--suite", "goal", "--episodes-per-task", "0", "--out", str(tmp_path)]) == 2
    )
    assert "--episodes-per-task must be >= 1" in capsys.readouterr().err
    assert sedino_main(["collect", "--suite", "goal", "--cameras", "top", "--out", str(tmp_path)]) == 2
    assert "unknown camera" in capsys.readouterr().err
