"""The LeRobot v3.0 export read back with LeRobot's own dataset reader (`lerobot-dataset`, module
`ledataset`) and checked against the npz demonstrations it came from: every PNG frame exactly, every video
frame within the codec's error (decoded with PyAV), states, actions, tasks and indices, and the stats
against LeRobot's `compute_episode_stats` + `aggregate_stats` run on the same episodes.

lerobot-dataset imports torchvision (`transforms.ToTensor`, the v2 augmentation classes, `torchvision.io`
for video decoding). No torchvision built for the CPU torch exists on these machines (PyPI's fails at import:
"operator torchvision::nms does not exist"), so `torchvision` is stood in for here: `transforms.ToTensor`
(HWC uint8 -> CHW float in [0, 1], what the reader calls on PNG frames) and the names of the v2 transforms
that the reader imports but does not call. Videos are decoded with PyAV, not through the stand-in.
"""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from sedino_jax.cli import main
from sedino_jax.policies.data import DemoDataset, EpisodeWriter

pytest.importorskip("ledataset")
pytest.importorskip("av")

SIZE = 32  # SVT-AV1 needs at least 32 pixels a side (it crashes on 24)
LENGTHS = (7, 5, 12, 1)  # an episode of one frame takes LeRobot's "too few samples" branch
INSTRUCTIONS = ("open the drawer of the cabinet", "close the drawer of the cabinet")


def _fake_torchvision() -> dict[str, types.ModuleType]:
    """`torchvision`, `.transforms` (ToTensor) and `.transforms.v2` (names only) modules."""
    import torch

    tv = types.ModuleType("torchvision")
    transforms = types.ModuleType("torchvision.transforms")
    v2 = types.ModuleType("torchvision.transforms.v2")

    class ToTensor:  # torchvision's: PIL HWC uint8 -> CHW float32 / 255
        def __call__(self, pic):
            return torch.from_numpy(np.array(pic)).permute(2, 0, 1).float().div(255.0)

    class Transform:  # the base class the reader's own transforms subclass
        pass

    v2.Transform = Transform
    v2.functional = types.ModuleType("torchvision.transforms.v2.functional")
    v2.__getattr__ = lambda name: type(name, (Transform,), {})  # ColorJitter, RandomAffine, ...: never called
    transforms.ToTensor, transforms.v2 = ToTensor, v2
    tv.transforms = transforms
    return {"torchvision": tv, "torchvision.transforms": transforms, "torchvision.transforms.v2": v2,
            "torchvision.transforms.v2.functional": v2.functional}


@pytest.fixture(scope="module")
def ledataset():
    import datasets  # noqa: F401  (before the stand-in: it must see that no torchvision is installed)

    saved = {k: sys.modules.get(k) for k in _fake_torchvision()}
    sys.modules.update(_fake_torchvision())
    from ledataset.datasets import compute_stats
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    yield types.SimpleNamespace(LeRobotDataset=LeRobotDataset, stats=compute_stats)
    for k, v in saved.items():
        if v is None:
            sys.modules.pop(k, None)
        else:
            sys.modules[k] = v


def _frames(n: int, phase: int) -> np.ndarray:
    """(n, S, S, 3) smooth frames with a moving square: what a codec keeps well, and each frame differs."""
    yy, xx = np.mgrid[:SIZE, :SIZE]
    out = np.zeros((n, SIZE, SIZE, 3), np.uint8)
    for t in range(n):
        out[t, ..., 0] = (xx * 6 + 10 * t + phase) % 200
        out[t, ..., 1] = (yy * 5 + 40) % 256
        out[t, ..., 2] = 90
        r, c = (3 * t + phase) % (SIZE - 8), (2 * t) % (SIZE - 8)
        out[t, r : r + 8, c : c + 8] = (240, 240, 30)
    return out


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("lerobot") / "demos"
    writer = EpisodeWriter(path, ["agentview", "wrist"], SIZE, 0.05, shard_steps=10)
    for i, n in enumerate(LENGTHS):
        writer.add(
            {
                "proprio": rng.normal(size=(n, 12)).astype(np.float32),
                "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
                "image_agentview": _frames(n, 7 * i),
                "image_wrist": _frames(n, 50 + 3 * i)[:, ::-1],
            },
            suite="goal", task_id=i % 2, instruction=INSTRUCTIONS[i % 2], seed=i, success=True,
        )
    writer.close(collected=len(LENGTHS), kept=len(LENGTHS), failed=0)
    return path


def _episodes(demos):
    ds = DemoDataset(demos)
    a = ds.arrays("proprio", "action", "episode", "image_agentview", "image_wrist")
    return ds, [{k: v[a["episode"] == e] for k, v in a.items()} for e in range(len(ds.episodes))]


def test_png_export_reads_back_frame_for_frame_in_lerobots_reader(demos, tmp_path, ledataset, capsys):
    out = tmp_path / "png"
    assert main(["export", "lerobot", str(demos), str(out), "--images", "png"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == sum(LENGTHS)
    ds = ledataset.LeRobotDataset("sedino/test", root=out)
    src, episodes = _episodes(demos)
    assert ds.fps == 20 and ds.num_episodes == len(LENGTHS) and len(ds) == sum(LENGTHS)
    assert ds.meta.info["codebase_version"] == "v3.0" and ds.meta.image_keys == [
        "observation.images.agentview", "observation.images.wrist"]
    assert list(ds.meta.tasks.index) == list(INSTRUCTIONS)
    i = 0
    for e, ep in enumerate(episodes):
        for t in range(LENGTHS[e]):
            item = ds[i]
            for cam in ("agentview", "wrist"):
                pixels = np.rint(item[f"observation.images.{cam}"].numpy().transpose(1, 2, 0) * 255)
                np.testing.assert_array_equal(pixels.astype(np.uint8), ep[f"image_{cam}"][t])
            np.testing.assert_array_equal(item["observation.state"].numpy(), ep["proprio"][t])
            np.testing.assert_array_equal(item["action"].numpy(), ep["action"][t])
            assert item["task"] == INSTRUCTIONS[e % 2] == src.episodes[e]["instruction"]
            indices = (item["episode_index"].item(), item["frame_index"].item(), item["index"].item())
            assert indices == (e, t, i)
            assert item["task_index"].item() == e % 2
            assert item["timestamp"].item() == pytest.approx(t / 20)
            i += 1


def test_stats_are_lerobots(demos, tmp_path, ledataset):
    """The stats the reader loads against LeRobot's compute_episode_stats per episode (its image path reads
    PNG files) and aggregate_stats episode by episode. Image std is the exception: LeRobot squares uint8
    pixels in uint8 (std 0), ours is the float std of the same sampled frames."""
    from PIL import Image

    from sedino_jax.policies.lerobot import export_lerobot

    out = tmp_path / "png"
    export_lerobot(demos, out, images="png", progress=False)
    ds = ledataset.LeRobotDataset("sedino/test", root=out)
    features = ds.meta.features
    _, episodes = _episodes(demos)
    total, start, true_std = None, 0, {}
    for e, ep in enumerate(episodes):
        n = LENGTHS[e]
        buffer = {
            "observation.state": ep["proprio"], "action": ep["action"],
            "timestamp": np.arange(n) / 20, "frame_index": np.arange(n), "episode_index": np.full(n, e),
            "index": np.arange(start, start + n), "task_index": np.full(n, e % 2),
        }
        for cam in ("agentview", "wrist"):
            paths = []
            for t in range(n):
                p = tmp_path / f"frames/{cam}/{e}/frame-{t:06d}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(ep[f"image_{cam}"][t]).save(p)
                paths.append(str(p))
            buffer[f"observation.images.{cam}"] = paths
            picked = ep[f"image_{cam}"][ledataset.stats.sample_indices(n)].reshape(-1, 3) / 255.0
            true_std.setdefault(cam, []).append((picked.mean(0), picked.var(0), len(picked)))
        ep_stats = ledataset.stats.compute_episode_stats(buffer, features)
        total = ep_stats if total is None else ledataset.stats.aggregate_stats([total, ep_stats])
        start += n
    for key, block in total.items():
        for stat, ref in block.items():
            ours = np.asarray(ds.meta.stats[key][stat])
            if key.startswith("observation.images") and stat == "std":
                # LeRobot's per-episode std is 0 (uint8 overflow, see policies/lerobot.py): what is left of
                # it after aggregation is the spread of the episode means alone, far below the real std
                assert np.all(np.asarray(ref).reshape(3) < 0.5 * ours.reshape(3))
                cam = key.split(".")[-1]
                means = np.array([m for m, _, _ in true_std[cam]])
                var = np.array([v for _, v, _ in true_std[cam]])
                w = np.array([c for _, _, c in true_std[cam]], float)[:, None]
                mean = (means * w).sum(0) / w.sum()
                pooled = ((var + (means - mean) ** 2) * w).sum(0) / w.sum()
                np.testing.assert_allclose(ours.reshape(3), np.sqrt(pooled), rtol=1e-6)
                continue
            np.testing.assert_allclose(ours, np.asarray(ref, np.float64).reshape(ours.shape), rtol=1e-6,
                                       atol=1e-9, err_msg=f"{key}/{stat}")


def test_video_export_decodes_within_the_codecs_error(demos, tmp_path, ledataset):
    import av

    from sedino_jax.policies.lerobot import decode_video, export_lerobot

    out = tmp_path / "video"
    export_lerobot(demos, out, progress=False)  # the default: mp4 videos
    ds = ledataset.LeRobotDataset("sedino/test", root=out, video_backend="pyav")
    assert ds.meta.video_keys == ["observation.images.agentview", "observation.images.wrist"]
    assert ds.meta.features["observation.images.agentview"]["info"]["video.codec"] == "av1"
    _, episodes = _episodes(demos)
    rows = ds.hf_dataset.with_format("numpy")[:]
    np.testing.assert_array_equal(np.stack(rows["action"]), np.concatenate([e["action"] for e in episodes]))
    for cam in ("agentview", "wrist"):
        key = f"observation.images.{cam}"
        path = out / ds.meta.video_path.format(video_key=key, chunk_index=0, file_index=0)
        video = decode_video(path)  # (F, S, S, 3)
        with av.open(str(path)) as f:
            times = [float(fr.time) for fr in f.decode(video=0)]
        assert video.shape == (sum(LENGTHS), SIZE, SIZE, 3)
        for e, ep in enumerate(episodes):
            meta = ds.meta.episodes[e]
            first = int(round(meta[f"videos/{key}/from_timestamp"] * ds.fps))
            assert meta[f"videos/{key}/to_timestamp"] == pytest.approx((first + LENGTHS[e]) / ds.fps)
            np.testing.assert_allclose(times[first : first + LENGTHS[e]],
                                       meta[f"videos/{key}/from_timestamp"] + np.arange(LENGTHS[e]) / 20,
                                       atol=1e-4)
            decoded = video[first : first + LENGTHS[e]].astype(np.float64)
            truth = ep[f"image_{cam}"].astype(np.float64)
            err = np.abs(decoded - truth).mean()
            # CRF 30 with 4:2:0 chroma on 32-pixel frames: ~5 grey levels on average (measured 3.4-5.4)
            assert err < 8.0, (cam, e, err)
            if LENGTHS[e] > 1:  # one frame off is far worse (measured ~15): the frames are where they belong
                assert np.abs(decoded[1:] - truth[:-1]).mean() > 2 * err, (cam, e)


def test_export_errors(demos, tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    assert main(["export", "lerobot", str(demos), str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["export", "lerobot", str(tmp_path), str(tmp_path / "o")]) == 2
    assert "no index.json" in capsys.readouterr().err


def test_export_overwrite_replaces_only_its_own_dataset(demos, tmp_path, capsys):
    """--overwrite replaces an export this command wrote (its owner marker), keeping what a user added
    beside the dataset's folders; a LeRobot dataset made elsewhere (no marker) is refused untouched."""
    out = tmp_path / "ours"
    argv = ["export", "lerobot", str(demos), str(out), "--images", "png"]
    assert main(argv) == 0
    (out / "README.md").write_text("the user's notes")
    (out / "data" / "stale.parquet").write_text("x")  # inside a folder the export writes: replaced
    assert main([*argv, "--overwrite"]) == 0, capsys.readouterr().err
    assert (out / "README.md").read_text() == "the user's notes"
    assert not (out / "data" / "stale.parquet").exists() and (out / "meta" / "info.json").is_file()
    theirs = tmp_path / "theirs"
    (theirs / "meta").mkdir(parents=True)
    (theirs / "meta" / "info.json").write_text("{}")
    capsys.readouterr()
    assert main(["export", "lerobot", str(demos), str(theirs), "--images", "png", "--overwrite"]) == 2
    assert "nothing was deleted" in capsys.readouterr().err
    assert (theirs / "meta" / "info.json").read_text() == "{}"


def test_collect_format_lerobot_exports_what_collect_gathered(
    demos, tmp_path, ledataset, capsys, monkeypatch
):
    """`sedino collect --format lerobot` hands its options to the collection (which writes npz shards to a
    folder beside OUT; test_collect.py runs the real one), exports them to OUT and leaves no shards behind.
    The collection is stood in for by a copy of the synthetic demonstrations."""
    import shutil

    from sedino_jax.policies import collect as collect_module

    seen = {}

    def fake_collect(out, **kwargs):
        seen.update(kwargs, out=out)
        shutil.rmtree(out)
        shutil.copytree(demos, out)
        return {"per_suite": {}, "kept": 4, "collected": 4, "failed": 0, "steps_per_second": 0.0,
                "device": "cpu"}

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    argv = ["collect", "--suite", "goal", "--episodes-per-task", "2", "--cameras", "agentview,wrist",
            "--image-size", str(SIZE), "--out", str(tmp_path / "lr"),
            "--format", "lerobot", "--images", "png"]
    assert main(argv) == 0
    assert seen["episodes_per_task"] == 2 and seen["cameras"] == ["agentview", "wrist"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]  # the shards' folder is gone
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == sum(LENGTHS)
    ds = ledataset.LeRobotDataset("sedino/collect", root=tmp_path / "lr")
    _, episodes = _episodes(demos)
    np.testing.assert_array_equal(ds[sum(LENGTHS) - 1]["action"].numpy(), episodes[-1]["action"][-1])
    assert main([*argv[:-4], "--format", "lerobot"]) == 2  # OUT is not empty now: refused before collecting
    assert "not empty" in capsys.readouterr().err
