"""`sedino demo --quick` end to end: summary.json against the report's HTML and against independent facts
(the Wilson formula, mIoU recomputed with numpy from the saved label PNGs, a separate expert rollout, the
demonstrations on disk, the tags of each instruction); bad input fails before any work."""

from __future__ import annotations

import json
import math
import re
import statistics
import time

import numpy as np
import pytest
from PIL import Image

from sedino_jax.cli import main
from sedino_jax.encoder.tags import extract_tags


def _wilson(k: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval by its formula, z the normal quantile of 0.975."""
    z = statistics.NormalDist().inv_cdf(0.975)
    p = k / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def _miou(pred_dir, gt_dir, num_classes: int) -> float:
    """mmseg's mIoU by hand: per class I and U summed over the images (label 255 ignored), nan-mean."""
    inter, union = np.zeros(num_classes), np.zeros(num_classes)
    for gt_path in sorted(gt_dir.glob("*.png")):
        gt = np.asarray(Image.open(gt_path)).astype(np.int64)
        pred = np.asarray(Image.open(pred_dir / gt_path.name)).astype(np.int64)
        keep = gt != 255
        for c in range(num_classes):
            p, g = (pred == c) & keep, (gt == c) & keep
            inter[c] += (p & g).sum()
            union[c] += (p | g).sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return float(np.nanmean(inter / union)) * 100


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    home = tmp_path_factory.mktemp("sedino_home")
    out = tmp_path_factory.mktemp("demo") / "out"
    mp = pytest.MonkeyPatch()
    mp.setenv("SEDINO_HOME", str(home))
    import contextlib
    import io

    stdout, stderr = io.StringIO(), io.StringIO()
    started = time.perf_counter()
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = main(["demo", "--quick", "--out", str(out)])
    finally:
        mp.undo()
    assert code == 0, stderr.getvalue()[-2000:]
    return {
        "out": out,
        "home": home,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "seconds": time.perf_counter() - started,
        "summary": json.loads((out / "summary.json").read_text()),
        "html": (out / "report.html").read_text(encoding="utf-8"),
    }


@pytest.mark.slow
def test_quick_demo_writes_the_report_and_its_json_twin(quick_demo):
    out, summary, html = quick_demo["out"], quick_demo["summary"], quick_demo["html"]
    assert f"report: {(out / 'report.html').absolute()}" in quick_demo["stdout"]
    # random towers: said in the terminal and at the top of the report, cached outside --out, small
    assert summary["weights"] == "random"
    assert "RANDOM weights" in quick_demo["stderr"]
    assert html.index("RANDOM weights") < html.index("<h2>")  # the banner, above every section
    random_dir = quick_demo["home"] / "random"
    assert sum(p.stat().st_size for p in random_dir.rglob("*") if p.is_file()) < 30e6
    assert str(random_dir) in summary["towers"]["dinov2"]
    assert sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) < 30e6
    assert "Failed to import warp" not in quick_demo["stdout"] + quick_demo["stderr"]
    # self-contained: every picture embedded, none linked
    sources = re.findall(r'<img[^>]*src="([^"]*)"', html)
    assert len(sources) >= 8 and all(
        s.startswith(("data:image/png;base64,", "data:image/gif;base64,")) for s in sources
    )
    assert summary["seconds"] > 0 and set(summary["timings"]) == {"worlds", "aligner", "heatmaps", "policies"}
    assert summary["environment"]["versions"]["jax"] and summary["environment"]["devices"]
    for part in ("worlds", "aligner", "encoder", "policies", "weights"):
        for command in summary["commands"][part]:
            assert command.startswith("sedino ")
            assert command.replace('"', "&quot;") in html


@pytest.mark.slow
def test_quick_demo_worlds_and_heat_maps_per_tag(quick_demo):
    summary = quick_demo["summary"]
    tasks = summary["worlds"]["tasks"]
    assert [t["task"] for t in tasks] == list(range(10))
    for t in tasks:
        assert t["tags"] == extract_tags(t["instruction"])
    heat = summary["heatmaps"]
    assert heat["tags"] and [r["tag"] for r in heat["tags"]] == extract_tags(heat["instruction"])
    assert len(heat["tags"]) >= 2
    maps = []
    for row in heat["tags"]:
        assert row["head"] == int(np.argmax(row["similarities"]))  # the selected head is the best one
        dense = np.asarray(row["dense_similarity"])
        weights = np.asarray(row["head_weights"])
        assert dense.shape == weights.shape == tuple(heat["features_shape"][1:3])
        assert np.all(np.abs(dense) <= 1 + 1e-4) and weights.mean() == pytest.approx(1.0, abs=1e-3)
        maps.append(dense)
    assert not np.allclose(maps[0], maps[1])  # per tag: two tags give two different similarity maps


@pytest.mark.slow
def test_quick_demo_segmentation_numbers(quick_demo):
    out, summary, html = quick_demo["out"], quick_demo["summary"], quick_demo["html"]
    seg = summary["segmentation"]
    training = summary["aligner_training"]
    assert training["steps"] == summary["settings"]["train_steps"]
    first = json.loads((out / "aligner" / "metrics.jsonl").read_text().splitlines()[0])["loss"]
    assert training["final_loss"] < 0.8 * first  # φ learned on the sim captions
    gt = out / seg["ground_truth"]
    assert len(list(gt.glob("*.png"))) == seg["images"] == summary["worlds"]["renders"]
    for phi in ("random_aligner", "trained_aligner"):
        block = seg[phi]
        assert block["mIoU"] == block["methods"]["sedino"]["mIoU"]
        assert block["methods"] == block["vocabularies"]["class_names"]
        for vocab, results in block["vocabularies"].items():
            for method, result in results.items():
                ours = _miou(out / result["predictions"], gt, len(seg["classes"]))
                assert result["mIoU"] == pytest.approx(ours, abs=1e-3), (phi, vocab, method)
                assert f"{result['mIoU']:.2f}" in html
    # the captions vocabulary: per class the trainer's captions, in the dataset's label order: the class's
    # benchmark names written with Talk2DINO's templates (the headline's own text)
    from eval.datasets import dataset_class_names
    from sedino_jax.towers.prompts import TALK2DINO_TEMPLATES

    classes = seg["vocabularies"]["captions"]["classes"]
    assert len(classes) == len(seg["classes"]) - 1
    bowl = next(names for names in dataset_class_names("sim") if names[0] == "bowl")
    written = {t.format(n) for t in TALK2DINO_TEMPLATES for n in bowl}
    assert "itap of a bowl." in classes[[c[0] in written for c in classes].index(True)]
    assert any(set(c) <= written for c in classes)


@pytest.mark.slow
def test_quick_demo_policies_against_a_separate_rollout(quick_demo):
    from sedino_jax.policies.data import DemoDataset
    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    out, summary, html = quick_demo["out"], quick_demo["summary"], quick_demo["html"]
    policy = summary["policy"]
    per_task = summary["settings"]["eval_per_task"]
    assert policy["state"]["privileged"] and not policy["cloned"]["privileged"]
    for name in ("expert", "cloned", "state", "random"):
        block = policy[name]
        rows = block["episode_results"]
        assert sorted(r["task_id"] for r in rows) == sorted(list(range(10)) * per_task)  # every task covered
        k = sum(r["success"] for r in rows)
        assert block["successes"] == k and block["success_rate"] == pytest.approx(k / len(rows))
        lo, hi = _wilson(k, len(rows))
        assert block["ci95"] == pytest.approx([lo, hi], abs=1e-9)
        assert f"{block['success_rate']:.3f} [{lo:.3f}, {hi:.3f}]" in html
    assert policy["expert"]["success_rate"] >= 0.7  # the scripted expert solves the held-out worlds
    # the expert's episodes equal a separate rollout of the same seeds (another program, no camera)
    env = TabletopEnv(EnvConfig(suite=summary["suite"]))
    check = rollout.evaluate(
        env,
        "expert",
        num_envs=2,
        episodes=2,
        seed=policy["held_out_seed"],
        max_steps=policy["max_steps"],
        progress=False,
    )
    rows = policy["expert"]["episode_results"][:2]
    assert [bool(s) for s in check.success] == [r["success"] for r in rows]
    assert [int(n) for n in check.length] == [r["length"] for r in rows]
    # the demonstrations on disk: the expert's successful episodes, one per task and seed
    demos = DemoDataset(out / policy["demonstrations"]["folder"])
    assert len(demos.episodes) == policy["demonstrations"]["kept"] >= 5
    assert len(demos) == policy["demonstrations"]["steps"] == policy["training"]["demo_steps"]
    assert policy["training"]["final_loss"] < 0.5 * policy["training"]["first_loss"]
    gif = Image.open(out / "rollout.gif")
    assert gif.n_frames > 10


def test_bad_input_fails_before_any_work(tmp_path, capsys):
    started = time.perf_counter()
    assert main(["demo", "--size", "100", "--out", str(tmp_path / "a")]) == 2
    assert "--size must be a multiple of 14" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert main(["demo", "--episodes-per-task", "0", "--out", str(tmp_path / "b")]) == 2
    assert "--episodes-per-task must be in 1..100" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "c"), "--dinov2", str(tmp_path)]) == 2
    assert "both --dinov2 and --clip" in capsys.readouterr().err
    assert (
        main(
            [
                "demo",
                "--out",
                str(tmp_path / "d"),
                "--dinov2",
                str(tmp_path / "no"),
                "--clip",
                str(tmp_path / "no"),
            ]
        )
        == 2
    )
    assert "no such checkpoint" in capsys.readouterr().err
    assert time.perf_counter() - started < 10  # nothing was rendered or compiled


def test_installed_checkpoints_are_the_default(tmp_path, monkeypatch, capsys):
    """`sedino convert aligner SRC --install` writes to $SEDINO_HOME/aligner, which default_checkpoint and
    the CLIs' fill_defaults then find; a wrong family in a slot and a missing required one are errors."""
    import argparse

    import torch

    from sedino_jax.errors import SedinoError
    from sedino_jax.home import checkpoint_path, default_checkpoint, fill_defaults, sedino_home
    from sedino_jax.loading import load_aligner

    monkeypatch.setenv("SEDINO_HOME", str(tmp_path / "home"))
    assert sedino_home() == tmp_path / "home"
    assert default_checkpoint("aligner") is None and default_checkpoint("dinov2") is None
    gen = torch.Generator().manual_seed(0)
    state = {
        "linear_layer.weight": torch.randn(6, 4, generator=gen),
        "linear_layer.bias": torch.randn(6, generator=gen),
        "hidden_layers.0.weight": torch.randn(6, 6, generator=gen),
        "hidden_layers.0.bias": torch.randn(6, generator=gen),
    }
    torch.save(state, tmp_path / "proj.pth")
    assert main(["convert", "aligner", str(tmp_path / "proj.pth"), "--install"]) == 0
    installed = default_checkpoint("aligner")
    assert installed == str(checkpoint_path("aligner")) == str(tmp_path / "home" / "aligner")
    phi = load_aligner(installed)
    np.testing.assert_allclose(
        np.asarray(phi.params["dense_0"]["kernel"]), state["linear_layer.weight"].numpy().T
    )
    np.testing.assert_allclose(
        np.asarray(phi.params["dense_1"]["bias"]), state["hidden_layers.0.bias"].numpy()
    )
    args = argparse.Namespace(dinov2=None, clip="given", aligner=None)
    fill_defaults(args)
    assert (args.dinov2, args.clip, args.aligner) == (None, "given", installed)
    with pytest.raises(SedinoError, match="--dinov2 CKPT is required"):
        fill_defaults(args, required=("dinov2",))
    assert main(["convert", "aligner", str(tmp_path / "proj.pth"), str(tmp_path / "x"), "--install"]) == 2
    assert "not both" in capsys.readouterr().err
    # an aligner sitting in the DINOv2 slot would load the wrong model: refused
    import shutil

    shutil.copytree(installed, checkpoint_path("dinov2"))
    with pytest.raises(SedinoError, match="expected a 'dinov2' one"):
        default_checkpoint("dinov2")
