"""LIBERO's suites wherever a command takes a suite: the parsers accept them, the expert's commands refuse
the suites it does not cover (naming those it does), `sedino env coverage` counts the tasks whose goals it
scripts (against the BDDL files read here), libero_90 builds and resets, the sim segmentation dataset and
the aligner's sim captions name LIBERO's instances by their BDDL categories, and a state policy trains on
demonstrations of a LIBERO scene's token count."""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest

from sedino_jax.cli import build_parser, main
from sedino_jax.policies import collect, encoders
from sedino_jax.sim import libero, tasks

UNCOVERED = [s for s in libero.LIBERO_SUITES if s not in collect.LIBERO_EXPERT_SUITES]


# ------------------------------------------------------------------ the parsers
def test_every_suite_option_takes_the_libero_suites():
    from eval.policy_results import SUITE_CHOICES as eval_suites
    from sedino_jax.cli import env as cli_env

    assert cli_env.ENV_SUITES == tasks.SUITES + libero.LIBERO_SUITES
    assert cli_env.LIBERO_SUITES == libero.LIBERO_SUITES
    assert eval_suites == collect.SUITE_CHOICES == cli_env.SUITE_CHOICES
    parser = build_parser()
    for suite in libero.LIBERO_SUITES:
        for argv in (
            ["env", "rollout", "--suite", suite],
            ["env", "picture", "x.png", "--suite", suite],
            ["env", "tasks", "--suite", suite],
            ["env", "coverage", "--suite", suite],
            ["collect", "--suite", suite, "--out", "d"],
            ["eval", "policy", "--policy", "random", "--suite", suite, "--episodes", "1"],
            ["eval", "seg", "--dataset", "sim", "--sim-suite", suite],
            ["demo", "--suite", suite],
        ):
            args = parser.parse_args(argv)
            assert (args.sim_suite if argv[1] == "seg" else args.suite) == suite, argv


# ------------------------------------------------------------------ the expert's suites
@pytest.mark.parametrize("suite", UNCOVERED[:1])
def test_the_experts_commands_refuse_a_suite_it_does_not_cover(tmp_path, capsys, suite):
    """collect, eval policy --policy expert and the demo: exit 2 before any work, one line naming the suites
    the expert covers (small counts, so a missing check fails fast rather than hangs)."""
    covered = ", ".join(collect.EXPERT_SUITES)
    runs = {
        "collect": ["collect", "--suite", suite, "--out", str(tmp_path / "demos"), "--episodes-per-task", "1",
                    "--tasks", "0", "--num-envs", "1", "--max-steps", "1", "--cameras", "none"],
        "eval": ["eval", "policy", "--policy", "expert", "--suite", suite, "--episodes", "1", "--num-envs",
                 "1", "--max-steps", "1"],
        "demo": ["demo", "--quick", "--suite", suite, "--out", str(tmp_path / "demo")],
    }
    for name, argv in runs.items():
        assert main(argv) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "error:" in err, err
        assert f"does not cover {suite!r}" in err and covered in err, err
    assert not (tmp_path / "demos").exists() and not (tmp_path / "demo").exists()  # nothing made


def _goal_kinds(path) -> set[str]:
    """The predicate names of a BDDL file's (:goal ...) block, read with a regex (not sim.bddl)."""
    text = path.read_text()
    goal = text[text.index("(:goal") :]
    return {name.lower() for name in re.findall(r"\(\s*([A-Za-z]+)\s", goal)} - {"and", ":goal"}


def _opens_the_microwave(path) -> bool:
    text = path.read_text()
    return re.search(r"\(\s*Open\s+microwave", text[text.index("(:goal") :], re.IGNORECASE) is not None


def test_coverage_counts_the_tasks_whose_goals_the_expert_scripts(capsys, monkeypatch):
    files = libero.task_files("libero_90")
    expected = [
        _goal_kinds(f) <= set(collect.SCRIPTED_GOAL_KINDS) and not _opens_the_microwave(f) for f in files
    ]
    assert main(["env", "coverage", "--suite", "libero_90", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tasks"] == 90 and report["suite"] == "libero_90" and not report["expert_suite"]
    assert [row["scripted"] for row in report["per_task"]] == expected
    assert report["scripted"] == sum(expected) == 89  # all but "open the microwave"
    assert [set(row["goal_kinds"]) for row in report["per_task"]] == [_goal_kinds(f) for f in files]
    assert report["per_task"][3]["instruction"] == libero.instructions("libero_90")[3]
    assert main(["env", "coverage", "--suite", "libero_goal", "--json"]) == 0
    goal = json.loads(capsys.readouterr().out)
    assert goal["expert_suite"] and goal["scripted"] == 10
    # the set is the library's: with only placements scripted, fewer tasks are covered
    monkeypatch.setattr(collect, "SCRIPTED_GOAL_KINDS", ("on", "in"))
    fewer = [_goal_kinds(f) <= {"on", "in"} for f in files]
    assert main(["env", "coverage", "--suite", "libero_90"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"libero_90: the expert scripts the goal kinds of {sum(fewer)} of 90 tasks")
    assert sum(fewer) < sum(expected)


# ------------------------------------------------------------------ libero_90
@pytest.mark.slow  # the reset of libero_90's 38-instance scene compiles in about 90 s on 2 CPU cores
def test_libero_90_builds_and_resets_worlds_of_several_tasks():
    from sedino_jax.sim import libero_scene, xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.libero_env import LiberoEnv

    env = TabletopEnv(EnvConfig(suite="libero_90"))
    assert isinstance(env, LiberoEnv) and env.num_tasks == 90
    task_ids = np.asarray([0, 31, 62, 89], np.int32)
    rngs = jax.random.split(jax.random.PRNGKey(0), 4)
    states = jax.device_get(xla.jit(jax.vmap(env.reset))(rngs, task_ids))
    np.testing.assert_array_equal(states.info["task_id"], task_ids)
    for field in (states.data.qpos, states.data.xpos, states.obs["proprio"]):
        assert np.isfinite(field).all()
    present = np.asarray(env.tables.obj_present)[task_ids]  # (4, M)
    x = states.data.xpos[:, env.obj_bodies, 0]  # (4, M)
    assert (x[present] < 1.0).all() and (x[~present] >= libero_scene.PARK_X - 1e-3).all()
    for w, t in enumerate(task_ids):  # each world holds its own task's instances
        names = {env.object_instances[k] for k in np.flatnonzero(present[w])}
        assert names == set(env.task_list[t].objects)


# ------------------------------------------------------------------ the sim datasets
def _category_of(env, name: str) -> str:
    cats = dict(env.suite_scene.objects + env.suite_scene.fixtures)
    return name if name in ("background", "table", "robot") else cats[name].replace("_", " ")


def test_each_libero_instance_is_labelled_by_its_bddl_category():
    """Every suite's vocabulary against its BDDL files: an instance's class is its category with spaces
    (instances of one category share it), the tables are the table, nothing else is."""
    from sedino_jax.sim import libero_labels

    for suite in libero.LIBERO_SUITES:
        cats = {n: c for t in libero.suite_tasks(suite) for n, c in {**t.objects, **t.fixtures}.items()}
        names, classes, lut = libero_labels.vocabulary(suite)
        assert names[:3] == ("background", "table", "robot") and len(lut) == len(names)
        assert set(names[3:]) == {n for n, c in cats.items() if "table" not in c and c != "floor"}
        for i, name in enumerate(names[3:], 3):
            assert classes[lut[i]] == [cats[name].replace("_", " ")], (suite, name)
        assert len(classes) == 3 + len({cats[n] for n in names[3:]})  # one class per category
    _, classes, lut = libero_labels.vocabulary("libero_spatial")
    bowls = [lut[i] for i, n in enumerate(libero_labels.object_names("libero_spatial")) if "bowl" in n]
    assert len(bowls) == 2 and bowls[0] == bowls[1] and classes[bowls[0]] == ["akita black bowl"]
    assert libero_labels.caption("akita black bowl") == "an akita black bowl"
    assert libero_labels.caption("plate") == "a plate" and libero_labels.caption("cookies") == "cookies"


@pytest.mark.slow  # compiling the LIBERO scene's reset and renderer takes a minute or more on 2 CPU cores
def test_sim_segmentation_and_captions_of_a_libero_suite():
    """eval seg's sim dataset: each pixel's label is the class named by the BDDL category of the instance
    the renderer saw there; the aligner's sim:libero_object captions crop each instance in view and name
    it by its category (templates: the same class names)."""
    from eval.datasets import SimDataset
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from train.config import AlignerTrainConfig
    from train.data import parse_source, region_crop, sim_captions

    env = TabletopEnv(EnvConfig(suite="libero_object"))
    dataset = SimDataset(size=48, count=2, chunk=2, seed=5, suite="libero_object")
    assert dataset.object_names == env.object_names
    names = [n[0] for n in dataset.class_names]
    assert "alphabet soup" in names and "basket" in names and not any("_" in n for n in names)
    raw = dataset.render_chunk(0)
    for k in range(2):
        sample = dataset.load(k)
        np.testing.assert_array_equal(sample.image, raw["rgb"][k])
        seen = raw["segmentation"][k]
        expected = np.vectorize(lambda o: names.index(_category_of(env, env.object_names[o])))(seen)
        np.testing.assert_array_equal(sample.label, expected)
        assert len(np.unique(seen)) >= 5  # background, table, robot and instances in view
    config = AlignerTrainConfig(sim_worlds=2, sim_image_size=48, sim_min_pixels=10, seed=0)
    rgb, seg, _ = sim_captions("libero_object", 2, 48, 0)
    for style, phrase in (("", "{}"), (":templates", None)):
        data = parse_source(f"sim:libero_object{style}", config)
        assert data.num_images >= 3
        for k, (image, caption) in enumerate(zip(data.image_names, data.captions, strict=True)):
            world, obj = int(image.split(":")[2].removeprefix("world")), image.split(":")[3]
            noun = _category_of(env, obj) if obj != "robot" else "robot arm"
            if phrase:  # "a basket", "an alphabet soup"
                assert caption.split(" ", 1)[1] == noun or caption == noun, (caption, noun)
            else:
                assert noun in caption or (obj == "robot" and "robot" in caption), (caption, noun)
            mask = seg[world] == env.object_names.index(obj)
            assert mask.sum() >= 10
            np.testing.assert_array_equal(data.load(k), region_crop(rgb[world], mask))


# ------------------------------------------------------------------ state policies of LIBERO scenes
@pytest.fixture(scope="module")
def clip_path(tmp_path_factory) -> str:
    from tiny_towers import save_random_clip

    return save_random_clip(tmp_path_factory.mktemp("clip") / "clip")


def test_a_state_policy_trains_on_a_libero_scenes_token_count(tmp_path, clip_path):
    """libero_object's scene has 13 state tokens (11 objects, its fixtures, handle, TCP target), not the
    hand-written 10: the policy reads as many, each token [standardised fields, position relative to the
    TCP in 10 cm, one-hot of its index], checked against numpy."""
    from sedino_jax.policies.data import EpisodeWriter
    from sedino_jax.policies.features import load_towers
    from sedino_jax.policies.model import PolicyModel
    from train.policy import PolicyTrainConfig, train_policy

    n_tok, rng = 13, np.random.default_rng(0)
    writer = EpisodeWriter(tmp_path / "demos", [], 0, 0.05, shard_steps=20)
    for i, n in enumerate((9, 7, 8, 6)):
        steps = {"proprio": rng.normal(size=(n, 12)).astype(np.float32),
                 "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
                 "state": rng.normal(size=(n, n_tok, encoders.STATE_FIELDS)).astype(np.float32)}
        writer.add(steps, suite="libero_object", task_id=i % 2, instruction=["pick a", "pick b"][i % 2],
                   seed=i, success=True)
    writer.close(collected=4, kept=4, failed=0)
    towers = load_towers("none", clip=clip_path)
    cfg = PolicyTrainConfig(demos=str(tmp_path / "demos"), out=str(tmp_path / "run"), encoder="state",
                            steps=3, batch_size=4, horizon=2, width=16, mlp_dim=16, warmup=1, save_every=3,
                            val_fraction=0.0)
    report = train_policy(cfg, towers=towers, progress=False)
    assert np.isfinite(report["final_loss"])
    model = PolicyModel.load(tmp_path / "run", towers=towers)
    assert encoders.state_token_count(model.config) == n_tok
    state = rng.normal(size=(2, n_tok, encoders.STATE_FIELDS)).astype(np.float32)
    proprio = rng.normal(size=(2, 12)).astype(np.float32)
    obs = {"state": state, "proprio": proprio}
    tokens = np.asarray(model.tokens(model.rollout_params, obs, np.zeros(2, np.int32)))
    mean = np.asarray(model.config.state_mean).reshape(n_tok, -1)
    std = np.asarray(model.config.state_std).reshape(n_tok, -1)
    rel = (state[..., :3] - proprio[:, None, :3]) / 0.1
    one_hot = np.broadcast_to(np.eye(n_tok), (2, n_tok, n_tok))
    expected = np.concatenate([(state - mean) / std, rel, one_hot], -1)
    np.testing.assert_allclose(tokens, expected, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ eval policy's plots of LIBERO suites
def test_policy_plots_draw_the_libero_suites(tmp_path):
    """--plots of a LIBERO evaluation: every suite of the results, hand-written first, gets its bar and
    its panel of mean TCP paths (the files are written, the results table names the suite)."""
    from eval import policy as ev
    from eval.policy_results import finish_results, mean_paths
    from sedino_jax.policies import metrics

    task_id, seed = np.asarray([0, 1, 0, 1]), np.arange(4)
    success, length = np.asarray([True, False, True, True]), np.asarray([3, 4, 2, 4])
    tcp = np.cumsum(np.random.default_rng(0).normal(0, 0.01, (4, 5, 3)), 1)  # (episodes, T + 1, 3)
    records = metrics.episode_records("libero_spatial", task_id, seed, success, length, tcp,
                                      ["pick a", "pick b"], 0.05)
    paths = {"libero_spatial": mean_paths(task_id, tcp, length)}
    result = finish_results(records, paths, 16, 1.0, "random", {})
    other = {"suites": {"libero_10": {}, "goal": {}, "all": {}}}
    assert ev._suites_in({"a": result}) == ["libero_spatial"]
    assert ev._suites_in({"a": result, "b": other}) == ["goal", "libero_spatial", "libero_10"]
    ev.write_outputs(result, None, plots=tmp_path / "plots")
    assert (tmp_path / "plots" / "success.png").stat().st_size > 0
    assert (tmp_path / "plots" / "trajectories.png").stat().st_size > 0
    assert "libero_spatial" in (tmp_path / "plots" / "results.md").read_text()


def test_the_demo_gives_a_libero_suites_expert_its_tasks_step_budgets(tmp_path, monkeypatch):
    """The demo's step cap (90 with --quick) is for the hand-written tasks; LIBERO's expert takes 100-220
    steps, so a LIBERO suite runs to each task's own budget."""
    from sedino_jax.demo.inputs import DemoOptions, check_inputs

    monkeypatch.setenv("SEDINO_HOME", str(tmp_path / "home"))
    settings, _, _ = check_inputs(DemoOptions(out=str(tmp_path / "a"), quick=True, suite="goal"))
    assert settings.max_steps == 90
    for suite in collect.LIBERO_EXPERT_SUITES:
        settings, _, _ = check_inputs(DemoOptions(out=str(tmp_path / suite), quick=True, suite=suite))
        assert settings.max_steps is None
