"""`sedino demo` end to end: every stage runs and its outputs agree with the parts they come from."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from sedino_jax.cli import main
from sedino_jax.encoder.tags import extract_tags


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--num-envs", "2", "--size", "112"]) == 0
    summary = json.loads((out / "summary.json").read_text())

    rollout = summary["rollout"]
    assert rollout["episodes"] == 2 and 0.0 <= rollout["success_rate"] <= 1.0
    assert rollout["steps_per_second"] > 0
    assert sum(t["episodes"] for t in rollout["per_task"].values()) == 2
    gif = Image.open(out / "rollout.gif")
    assert gif.n_frames > 1

    frame = np.asarray(Image.open(out / "frame.png"))
    assert frame.shape == (224, 224, 3) and frame.std() > 5  # a rendered scene, not a blank image
    assert summary["random_towers"] is True
    assert "RANDOM weights" in capsys.readouterr().err

    assert [t["tag"] for t in summary["tags"]] == extract_tags(summary["instruction"])
    for tag in summary["tags"]:
        heads = len(tag["similarities"])  # one similarity per DINOv2-S head
        assert heads == 6 and tag["head"] == int(np.argmax(tag["similarities"]))
        stem = "".join(c if c.isalnum() else "_" for c in tag["tag"])
        assert (out / f"tag_{stem}.png").is_file()
    assert summary["features_shape"] == [1, 8, 8, 384]  # 112 / 14 patches, ViT-S width

    labels = np.asarray(Image.open(out / "frame_labels.png"))
    assert labels.shape == (224, 224)
    assert sum(summary["segmentation_pixels"].values()) == labels.size
    assert labels.max() < len(summary["segmentation_pixels"])


def test_demo_needs_both_towers_or_neither(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--dinov2", str(tmp_path)]) == 2
    assert "both --dinov2 and --clip" in capsys.readouterr().err
