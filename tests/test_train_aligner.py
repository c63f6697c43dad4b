"""The aligner trainer: loss and head selection against numpy, learning on drawn captions, 8 devices vs 1,
kill-and-resume, the feature cache, unreadable images, the data sources, the config, and the trained φ in
`sedino segment`. Tiny random towers (transformers models, saved and converted) at 56×56."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageDraw
from tiny_towers import hf_towers

from sedino_jax.cli import main as sedino_main

SIZE = 56  # 4 × 4 patches of 14
REPO = Path(__file__).resolve().parents[1]
COLOURS = {"red": (220, 30, 30), "green": (30, 170, 40), "blue": (30, 60, 220), "yellow": (240, 210, 30),
           "purple": (140, 40, 170), "white": (245, 245, 245)}


# --------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def towers(tmp_path_factory):
    """Tiny transformers DINOv2-with-registers and CLIP models, saved and converted with `sedino convert`."""
    root = tmp_path_factory.mktemp("train_towers")
    hf_towers(root, image_size=SIZE, perturb=0.0)
    assert sedino_main(["convert", "dinov2", str(root / "hf_dino"), str(root / "dino")]) == 0
    assert sedino_main(["convert", "clip", str(root / "hf_clip"), str(root / "clip")]) == 0
    return root


def draw_set(folder: Path, n: int, seed: int) -> Path:
    """n images of one coloured square at a random place and size; the caption names its colour."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    lines = []
    for i in range(n):
        colour = list(COLOURS)[rng.integers(len(COLOURS))]
        image = Image.new("RGB", (64, 64), (128, 128, 128))
        r = int(rng.integers(12, 22))
        cx, cy = (int(v) for v in rng.integers(r, 64 - r, 2))
        ImageDraw.Draw(image).rectangle([cx - r, cy - r, cx + r, cy + r], fill=COLOURS[colour])
        image.save(folder / f"{i:04d}.png")
        lines.append(json.dumps({"image": f"{i:04d}.png", "text": f"a {colour} square"}))
    (folder / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return folder / "pairs.jsonl"


@pytest.fixture(scope="module")
def shapes(tmp_path_factory, towers):
    """Train/val JSONL sets and a feature cache already holding their features."""
    from train.config import AlignerTrainConfig
    from train.data import parse_source
    from train.run import _features

    root = tmp_path_factory.mktemp("train_shapes")
    train, val = draw_set(root / "train", 240, 0), draw_set(root / "val", 72, 1)
    config = AlignerTrainConfig(dinov2=str(towers / "dino"), clip=str(towers / "clip"), image_size=SIZE,
                                cache_dir=str(root / "cache"), extract_batch=32, shard_size=64, workers=2)
    for spec in (f"jsonl:{train}", f"jsonl:{val}"):
        _features(parse_source(spec), config, None, False)
    return {"train": train, "val": val, "cache": root / "cache", "root": root}


def _config(towers, shapes, out, **changes):
    from train.config import AlignerTrainConfig

    base = dict(data=f"jsonl:{shapes['train']}", val_data=f"jsonl:{shapes['val']}",
                dinov2=str(towers / "dino"), clip=str(towers / "clip"), out=str(out), image_size=SIZE,
                cache_dir=str(shapes["cache"]),
                batch_size=24, lr=3e-3, steps=40, log_every=10, eval_every=20, save_every=20, workers=2,
                shard_size=64, extract_batch=32)
    return AlignerTrainConfig(**{**base, **changes})


def _metric_losses(out: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


# ------------------------------------------------------------------------------ against numpy by hand
def _numpy_phi(params, text, act):
    x = text @ params["dense_0"]["kernel"] + params["dense_0"]["bias"]
    k = 1
    while f"dense_{k}" in params:
        if act == "gelu":
            x = 0.5 * x * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))
        else:
            x = np.tanh(x)
        x = x @ params[f"dense_{k}"]["kernel"] + params[f"dense_{k}"]["bias"]
        k += 1
    return x


@pytest.mark.parametrize("act", ["gelu", "tanh"])
def test_loss_and_head_selection_match_numpy(act):
    import jax.numpy as jnp

    from sedino_jax.encoder.aligner import Aligner
    from train.aligner import batch_loss, max_score_heads
    from train.config import AlignerTrainConfig

    rng = np.random.default_rng(0)
    batch, heads, dim, text_dim = 5, 3, 6, 4
    e = rng.standard_normal((batch, heads, dim)).astype(np.float32)
    t = rng.standard_normal((batch, text_dim)).astype(np.float32)
    phi = Aligner.random(text_dim, dim, act=act, seed=1)
    params = {k: {n: np.asarray(v, np.float64) for n, v in layer.items()} for k, layer in phi.params.items()}
    config = AlignerTrainConfig(temperature=0.07)
    loss, head = batch_loss({"phi": phi.params}, jnp.asarray(e), jnp.asarray(t), config, phi.config)

    tau = _numpy_phi(params, t.astype(np.float64), act)  # (B, D)
    tau /= np.linalg.norm(tau, axis=1, keepdims=True)
    en = e / np.linalg.norm(e, axis=2, keepdims=True)
    expected_head = [int(np.argmax([en[b, h] @ tau[b] for h in range(heads)])) for b in range(batch)]
    z = np.array([[en[b, expected_head[b]] @ tau[c] for c in range(batch)] for b in range(batch)]) / 0.07
    ce = lambda m: np.mean([np.log(np.exp(m[i]).sum()) - m[i, i] for i in range(batch)])  # noqa: E731
    np.testing.assert_array_equal(np.asarray(head), expected_head)
    np.testing.assert_array_equal(np.asarray(max_score_heads(jnp.asarray(e), jnp.asarray(tau, jnp.float32))),
                                  expected_head)
    assert abs(float(loss) - 0.5 * (ce(z) + ce(z.T))) < 1e-5
    assert len(set(expected_head)) > 1  # the batch really exercises per-pair selection


def test_recall_counts_identical_captions_as_hits():
    from train.aligner import recall_at_k

    # 3 images; captions: image 0 "a", image 1 "b" and "a", image 2 "c"
    pair_image = np.array([0, 1, 1, 2])
    captions = ["a", "b", "a", "c"]
    scores = np.array([[0.1, 0.9, 0.8, 0.0],   # image 0: top caption "b" (miss), then image 1's "a" (hit)
                       [0.9, 0.1, 0.0, 0.2],   # image 1: top caption 0 is "a", which image 1 also has: hit
                       [0.5, 0.4, 0.3, 0.2]])  # image 2: "c" ranked last: miss at 1, hit at 5
    recall = recall_at_k(scores, pair_image, captions, ks=(1, 2, 5))
    assert recall[1]["image_to_text"] == pytest.approx(1 / 3)
    assert recall[2]["image_to_text"] == pytest.approx(2 / 3)
    assert recall[5]["image_to_text"] == 1.0
    # text->image, per caption: 0 "a" -> image 1 (has "a"): hit; 1 "b" -> image 0: miss; 2 "a" -> image 0:
    # hit; 3 "c" -> image 1: miss
    assert recall[1]["text_to_image"] == pytest.approx(2 / 4)


def test_schedule_and_optimizer():
    from train.aligner import make_schedule
    from train.config import AlignerTrainConfig

    cosine = make_schedule(AlignerTrainConfig(lr=1e-3, schedule="cosine", warmup_steps=10), 110)
    assert float(cosine(0)) == 0.0 and float(cosine(10)) == pytest.approx(1e-3)
    assert float(cosine(60)) == pytest.approx(0.5e-3, rel=1e-4) and float(cosine(110)) == pytest.approx(0.0)
    constant = make_schedule(AlignerTrainConfig(lr=1e-4, warmup_steps=4), 100)
    assert float(constant(2)) == pytest.approx(0.5e-4) and float(constant(50)) == pytest.approx(1e-4)


# ---------------------------------------------------------------------------------------- end to end
def test_learns_drawn_captions_and_segment_uses_phi(towers, shapes, tmp_path, capsys):
    from train.run import train_aligner

    out = tmp_path / "run"
    report = train_aligner(_config(towers, shapes, out, steps=300, eval_every=300, save_every=300,
                                   log_every=50), progress=False)
    chance = 1 / len(COLOURS)
    assert report["steps"] == 300 and report["images_skipped"] == 0
    assert report["recall@1"]["image_to_text"] > 3 * chance, report
    assert report["recall@1"]["text_to_image"] > 3 * chance, report
    losses = [loss for _, loss in _metric_losses(out)]
    assert losses[-1] < losses[0] - 0.3
    for name in ("curves.png", "report.json", "aligner/config.json", "aligner_best/config.json"):
        assert (out / name).exists(), name
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    # the final φ is an aligner checkpoint that `sedino segment` takes
    image = tmp_path / "square.png"
    Image.open(shapes["val"].parent / "0000.png").save(image)
    capsys.readouterr()
    rc = sedino_main(["segment", str(image), "--classes", ",".join(f"{c} square" for c in COLOURS),
                      "--out", str(tmp_path / "seg"), "--size", str(SIZE), "--dinov2", str(towers / "dino"),
                      "--clip", str(towers / "clip"), "--aligner", report["checkpoint"]])
    assert rc == 0 and "RANDOM" not in capsys.readouterr().err
    assert (tmp_path / "seg" / "square_labels.png").is_file()


# argv: the config as JSON, "fresh" or "resume", and the step whose checkpoint save SIGKILLs the child right
# after it has been started (-1: none), through the trainer's `after_save` hook
_RUN = """
import json, os, signal, sys
from train.config import AlignerTrainConfig
from train.run import train_aligner
config = AlignerTrainConfig(**json.loads(sys.argv[1]))
kill_at = int(sys.argv[3])
def after_save(step):
    if step == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
report = train_aligner(config, resume=sys.argv[2] == "resume", progress=False, after_save=after_save)
print("REPORT", json.dumps(report))
"""


def _cpu_env(devices: int) -> dict:
    """The environment of a child interpreter on `devices` forced host CPU devices, importing this repo."""
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")


def _subprocess(config, mode="fresh", devices=1, kill_after_save=None):
    import dataclasses

    kill = str(-1 if kill_after_save is None else kill_after_save)
    return subprocess.Popen([sys.executable, "-c", _RUN, json.dumps(dataclasses.asdict(config)), mode, kill],
                            env=_cpu_env(devices), cwd=str(REPO), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait(proc):
    stdout, stderr = proc.communicate(timeout=300)
    return proc.returncode, stdout, stderr


def test_eight_devices_give_the_losses_of_one(towers, shapes, tmp_path):
    one = _config(towers, shapes, tmp_path / "one", steps=20, log_every=1, batch_size=32, eval_every=20)
    eight = _config(towers, shapes, tmp_path / "eight", steps=20, log_every=1, batch_size=32, eval_every=20)
    procs = [_subprocess(one, devices=1), _subprocess(eight, devices=8)]
    for proc in procs:
        rc, _, stderr = _wait(proc)
        assert rc == 0, stderr[-3000:]
    a, b = _metric_losses(tmp_path / "one"), _metric_losses(tmp_path / "eight")
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, 21))
    np.testing.assert_allclose([x for _, x in a], [x for _, x in b], rtol=0, atol=1e-6)


def test_killed_during_a_save_resumes_with_the_same_losses(towers, shapes, tmp_path):
    full = _config(towers, shapes, tmp_path / "full", steps=40, log_every=1, save_every=10)
    killed = _config(towers, shapes, tmp_path / "killed", steps=40, log_every=1, save_every=10)
    procs = [_subprocess(full), _subprocess(killed, kill_after_save=30)]
    (rc_full, _, err_full), (rc_killed, _, _) = _wait(procs[0]), _wait(procs[1])
    assert rc_full == 0, err_full[-3000:]
    assert rc_killed == -signal.SIGKILL
    checkpoints = tmp_path / "killed" / "checkpoints"
    complete = sorted(int(p.name) for p in checkpoints.iterdir() if p.name.isdigit())
    assert complete == [10, 20]  # step 30's save was under way: not a checkpoint
    assert [p.name for p in checkpoints.iterdir() if p.name.startswith("30")]  # its temporary directory
    rc, stdout, stderr = _wait(_subprocess(killed, mode="resume"))
    assert rc == 0, stderr[-3000:]
    assert "resumed from" in stdout and "step 20 of 40" in stdout
    assert _metric_losses(tmp_path / "killed") == _metric_losses(tmp_path / "full")  # step for step, exactly
    full_report = json.loads((tmp_path / "full" / "report.json").read_text())
    resumed_report = json.loads((tmp_path / "killed" / "report.json").read_text())
    assert resumed_report["val_loss"] == full_report["val_loss"]


# ------------------------------------------------------------------------------------------ the cache
def test_cache_reused_and_resumed_at_the_first_missing_shard(towers, shapes, monkeypatch):
    from train.config import AlignerTrainConfig
    from train.data import parse_source
    from train.run import _features

    config = AlignerTrainConfig(dinov2=str(towers / "dino"), clip=str(towers / "clip"), image_size=SIZE,
                                cache_dir=str(shapes["cache"]), extract_batch=32, shard_size=64, workers=2)
    data = parse_source(f"jsonl:{shapes['train']}")
    first = _features(data, config, None, False)
    assert first.reused and first.heads.shape == (240, 4, 32) and first.text.shape == (len(COLOURS), 16)
    shards = sorted(first.directory.glob("images-*.npz"))
    assert len(shards) == 4  # 240 images in shards of 64
    times = {p.name: p.stat().st_mtime_ns for p in shards}
    shards[2].unlink()
    loaded = []
    import train.data as data_module

    original = data_module.image_batches

    def spy(load, indices, **kwargs):
        loaded.extend(indices)
        return original(load, indices, **kwargs)

    monkeypatch.setattr("train.features.image_batches", spy)
    again = _features(data, config, None, False)
    assert not again.reused and loaded == list(range(128, 192))  # only the missing shard's images
    for p in sorted(again.directory.glob("images-*.npz")):
        assert p.name == shards[2].name or p.stat().st_mtime_ns == times[p.name]
    np.testing.assert_array_equal(again.heads, first.heads)
    # the numbers are the towers' own: head embeddings = softmax(CLS logits) @ patch tokens
    import sedino_jax
    from sedino_jax.towers.preprocessing import preprocess

    dino = sedino_jax.load_dinov2(str(towers / "dino"))
    image = np.asarray(Image.open(shapes["train"].parent / "0005.png").convert("RGB"))
    out = dino(preprocess(image, shortest_edge=SIZE, crop_size=SIZE))
    logits = np.asarray(out.attn_logits)[0, :, 0, 5:].astype(np.float64)  # (H, P): CLS row, patches only
    attention = np.exp(logits - logits.max(-1, keepdims=True))
    attention /= attention.sum(-1, keepdims=True)
    expected = attention @ np.asarray(out.patch_tokens, np.float64)[0].reshape(-1, 32)
    np.testing.assert_allclose(first.heads[5].astype(np.float64), expected, rtol=2e-2, atol=2e-3)  # float16


@pytest.fixture(scope="module")
def sized_photos(photos, tmp_path_factory) -> Path:
    """A JSONL of real photos at several sizes (one larger than the canvas, resized on the host by either
    path) and an unreadable file."""
    from train.data import CANVAS

    folder = tmp_path_factory.mktemp("sized_photos")
    sizes = [(300, 451), (480, 640), (40, 90), (CANVAS + 30, 500)]
    lines = []
    for k, (name, (h, w)) in enumerate(zip(sorted(photos), sizes, strict=True)):
        Image.fromarray(photos[name]).resize((w, h), Image.BILINEAR).save(folder / f"{k}.jpg", quality=90)
        lines.append(json.dumps({"image": f"{k}.jpg", "text": f"a photo of {name}"}))
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    lines.append(json.dumps({"image": "broken.jpg", "text": "nothing"}))
    (folder / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return folder / "pairs.jsonl"


def _extract_kwargs(towers, cache_dir, device_resize: bool) -> dict:
    """extract_features' arguments for `sized_photos`, the same in this process and in a child one."""
    return dict(dinov2=str(towers / "dino"), clip=str(towers / "clip"), image_size=SIZE, extract_batch=4,
                workers=2, progress=False, cache_dtype="float32", cache_dir=str(cache_dir),
                device_resize=device_resize)


def _extract(towers, jsonl, cache_dir, device_resize: bool):
    from train.data import parse_source
    from train.features import extract_features

    kwargs = _extract_kwargs(towers, cache_dir, device_resize)
    return extract_features(parse_source(f"jsonl:{jsonl}"), **kwargs)


@pytest.fixture(scope="module")
def host_features(towers, sized_photos, tmp_path_factory):
    """`sized_photos` through the host (PIL) resize on one device: what the device paths must give."""
    host = _extract(towers, sized_photos, tmp_path_factory.mktemp("host_cache"), device_resize=False)
    assert not host.ok[-1] and host.ok[:-1].all()
    return host


def test_device_resize_gives_the_features_of_the_host_resize(towers, sized_photos, host_features, tmp_path):
    """extract_features with the resize on the device (canvases + coefficient bands) and with PIL in the
    decode threads: the same cache, bit for bit, on real photos of several sizes and an unreadable file."""
    host = host_features
    device = _extract(towers, sized_photos, tmp_path / "device", device_resize=True)
    for field in ("heads", "cls", "mean", "ok"):
        np.testing.assert_array_equal(getattr(device, field), getattr(host, field), err_msg=field)


_EXTRACT_ON_EIGHT = """
import json, sys
import jax, numpy as np
from train.data import parse_source
from train.features import extract_features
jsonl, kwargs, out = sys.argv[1:]
assert jax.device_count() == 8, jax.devices()
features = extract_features(parse_source("jsonl:" + jsonl), **json.loads(kwargs))
np.savez(out, heads=features.heads, cls=features.cls, mean=features.mean, ok=features.ok)
"""


def test_device_resize_sharded_over_eight_devices_gives_the_features_of_one(towers, sized_photos,
                                                                            host_features, tmp_path):
    """The multi-accelerator extraction path: canvases and resize tables sharded over 8 forced host devices
    (the batch of 4 padded to 8, one image per device), against the host resize on one device."""
    out = tmp_path / "eight.npz"
    kwargs = json.dumps(_extract_kwargs(towers, tmp_path / "eight", device_resize=True))
    done = subprocess.run([sys.executable, "-c", _EXTRACT_ON_EIGHT, str(sized_photos), kwargs, str(out)],
                          env=_cpu_env(8), cwd=str(REPO), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    eight, host = np.load(out), host_features
    np.testing.assert_array_equal(eight["ok"], host.ok)
    for field in ("heads", "cls", "mean"):  # one image per device: XLA may block the matmuls differently
        np.testing.assert_allclose(eight[field], getattr(host, field), rtol=1e-5, atol=1e-6, err_msg=field)


def test_unreadable_images_are_skipped_counted_and_named(towers, shapes, tmp_path, capsys):
    from train.run import train_aligner

    folder = tmp_path / "broken"
    jsonl = draw_set(folder, 30, 5)
    (folder / "0003.png").write_bytes(b"not a png")
    (folder / "0007.png").write_bytes((folder / "0008.png").read_bytes()[:60])  # truncated
    (folder / "0011.png").unlink()
    report = train_aligner(_config(towers, shapes, tmp_path / "run", data=f"jsonl:{jsonl}", val_data=None,
                                   val_fraction=0.2, batch_size=8, steps=5, eval_every=5, save_every=5),
                           progress=False)
    assert report["images_skipped"] == 3 and report["steps"] == 5
    names = (tmp_path / "run" / "skipped.txt").read_text().split()
    assert sorted(Path(n).name for n in names) == ["0003.png", "0007.png", "0011.png"]
    out = capsys.readouterr().out
    assert "skipped 3 unreadable image(s)" in out and "0011.png" in out


# ------------------------------------------------------------------------------------------- sources
def test_coco_source_layouts_and_jsonl(tmp_path):
    from train.data import parse_source

    for layout in ("flat", "images"):
        root = tmp_path / layout
        folder = root / "val2014" if layout == "flat" else root / "images" / "val2014"
        folder.mkdir(parents=True)
        (root / "annotations").mkdir()
        for name in ("a.jpg", "b.jpg"):
            Image.new("RGB", (40, 30), (200, 10, 10)).save(folder / name)
        captions = {"images": [{"id": 7, "file_name": "a.jpg"}, {"id": 9, "file_name": "b.jpg"}],
                    "annotations": [{"image_id": 9, "caption": "a dog "}, {"image_id": 7, "caption": "a cat"},
                                    {"image_id": 9, "caption": "a brown dog"}]}
        (root / "annotations" / "captions_val2014.json").write_text(json.dumps(captions))
        data = parse_source(f"coco:{root}:val2014")
        assert [Path(n).name for n in data.image_names] == ["a.jpg", "b.jpg"]
        assert data.captions == ["a dog", "a cat", "a brown dog"]  # one pair per caption
        assert data.pair_image.tolist() == [1, 0, 1]
        assert data.load(0).shape == (30, 40, 3)
    jsonl = tmp_path / "pairs.jsonl"
    jsonl.write_text('{"image": "flat/val2014/a.jpg", "text": "a cat"}\n\n'
                     '{"image": "flat/val2014/a.jpg", "text": "a red cat"}\n')
    data = parse_source(f"jsonl:{jsonl}")
    assert data.num_images == 1 and data.captions == ["a cat", "a red cat"]


@pytest.mark.slow  # compiling the env's reset and renderer takes a minute or more on a 2-core CPU
def test_sim_source_captions_objects_from_the_segmentation(monkeypatch):
    from sedino_jax.sim import scene
    from sedino_jax.sim.tasks import suite_tasks
    from train.config import AlignerTrainConfig
    from train.data import parse_source, region_crop, sim_captions

    renders = sim_captions("goal", 2, 64, 0)  # rendered once, shared with parse_source below
    rgb, seg, names = renders
    assert rgb.shape == (2, 64, 64, 3) and seg.shape == (2, 64, 64)
    calls = []
    monkeypatch.setattr("train.data.sim_captions", lambda *a: calls.append(a) or renders)
    config = AlignerTrainConfig(sim_worlds=2, sim_image_size=64, sim_min_pixels=20, seed=0)
    data = parse_source("sim:goal", config)
    assert calls == [("goal", 2, 64, 0)]
    tasks = suite_tasks("goal")
    movable = {f"a {tasks[0].colours[s]} {scene.MOVABLE[s][0]}" for s in scene.MOVABLE}
    assert movable & set(data.captions) and "a wooden cabinet with a drawer" in data.captions
    for k, (name, caption) in enumerate(zip(data.image_names, data.captions, strict=True)):
        world, obj = int(name.split(":")[2].removeprefix("world")), name.split(":")[3]
        assert names[world][obj] == caption
        mask = seg[world] == scene.OBJECT_NAMES.index(obj)
        assert mask.sum() >= 20  # in view, by the renderer's own segmentation
        np.testing.assert_array_equal(data.load(k), region_crop(rgb[world], mask))


@pytest.mark.parametrize("hw", [(480, 640), (427, 640), (640, 427), (375, 500), (333, 500), (448, 448)])
def test_resize_crop_is_torchvisions_resize_and_center_crop(hw):
    """Against the transform written out by hand: PIL bicubic to the shortest edge (long side truncated, as
    torchvision's Resize), then torchvision CenterCrop's offsets int(round(margin / 2.0)) (half to even:
    640x427 at 448 is 671 wide, margin 223, so the crop starts at column 112)."""
    from train.data import resize_crop

    height, width = hw
    rng = np.random.default_rng(height * width)
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    short, long = min(hw), max(hw)
    new_long = int(448 * long / short)
    new_h, new_w = (448, new_long) if height <= width else (new_long, 448)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BICUBIC))
    top, left = int(round((new_h - 448) / 2.0)), int(round((new_w - 448) / 2.0))
    if hw == (427, 640):
        assert (new_w, left) == (671, 112)
    np.testing.assert_array_equal(resize_crop(image, 448), resized[top : top + 448, left : left + 448])


@pytest.mark.parametrize("size", [448, 56])
def test_device_resize_crop_is_pils_resize_and_crop_bit_for_bit(photos, size):
    """The pipeline's canvases and coefficient bands through `device_resize_crop` (jitted) equal PIL
    (`resize_crop`) on real photos and noise: COCO's sizes, downscales, upscales of tiny crops, an image that
    keeps its size, one larger than the canvas (resized on the host) and an unreadable one (zeros)."""
    import jax

    from sedino_jax.towers.image import device_resize_crop
    from train.data import CANVAS, _LoadAndPad, resize_crop

    rng = np.random.default_rng(size)
    shapes = [(480, 640), (640, 427), (375, 500), (640, 640), (448, 448), (12, 30), (100, 7), (2, 3),
              (CANVAS - 50, CANVAS + 60)]
    names = sorted(photos)
    images = [np.asarray(Image.fromarray(photos[names[k % 4]]).resize((w, h), Image.BILINEAR))
              for k, (h, w) in enumerate(shapes)]
    images.append(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))  # noise: every coefficient matters

    def load(k):
        if k == len(images):
            raise OSError("unreadable")
        return images[k]

    pad = _LoadAndPad(load, size)
    items = [pad(k) for k in range(len(images) + 1)]
    batch = {key: np.stack([item[key] for item in items]) for key in items[0]}
    assert batch["image"].shape == (len(items), max(CANVAS, size), max(CANVAS, size), 3)
    out = np.asarray(jax.jit(device_resize_crop)(batch["image"], batch["rows_start"], batch["rows_coef"],
                                                 batch["cols_start"], batch["cols_coef"]))
    assert out.shape == (len(items), size, size, 3) and out.dtype == np.uint8
    for k, image in enumerate(images):
        np.testing.assert_array_equal(out[k], resize_crop(image, size), err_msg=f"{image.shape}")
    assert not batch["ok"][-1] and not out[-1].any()


def test_region_crop_is_the_widened_square_box():
    from train.data import region_crop

    rgb = np.arange(64 * 64 * 3).reshape(64, 64, 3)
    mask = np.zeros((64, 64), bool)
    mask[10:20, 20:30] = True  # a 10 × 10 box centred at (15, 25): half side 10 × 0.75 = 7.5
    np.testing.assert_array_equal(region_crop(rgb, mask), rgb[7:23, 17:33])
    mask[:] = False
    mask[0:4, 60:64] = True  # at the corner: clipped to the image
    np.testing.assert_array_equal(region_crop(rgb, mask), rgb[0:5, 59:64])


# --------------------------------------------------------------------------------------- config, CLI
def test_config_file_set_and_flags(tmp_path):
    from sedino_jax.cli import build_parser
    from sedino_jax.cli.train import build_config
    from train.config import get_config

    assert get_config().batch_size == 128 and get_config().temperature == 0.07 and get_config().lr == 1e-4
    file = tmp_path / "cfg.py"
    file.write_text("def get_config():\n    return {'lr': 5e-4, 'schedule': 'cosine', 'steps': 50}\n")
    args = build_parser().parse_args([
        "train", "aligner", "--data", "sim", "--dinov2", "d", "--clip", "c", "--out", "o",
        "--config", str(file),
        "--set", "learn_temperature=True", "--set", "warmup_steps=5", "--set", "val_data=none",
        "--set", "steps=70", "--lr", "2e-4"])
    config = build_config(args)
    assert (config.lr, config.schedule, config.steps, config.warmup_steps) == (2e-4, "cosine", 70, 5)
    assert config.learn_temperature is True and config.val_data is None


def test_learned_temperature_moves(towers, shapes, tmp_path):
    from train.run import train_aligner

    out = tmp_path / "run"
    config = _config(towers, shapes, out, steps=20, learn_temperature=True, lr=1e-2, log_every=20,
                     optimizer="adamw", schedule="cosine", warmup_steps=5, grad_clip=1.0)
    train_aligner(config, progress=False)
    line = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert line["temperature"] != pytest.approx(0.07, abs=1e-4)


@pytest.mark.parametrize("argv,match", [
    (["--data", "nonsense:x"], "bad data source"),
    (["--data", "jsonl:{tmp}/missing.jsonl"], "no such file"),
    (["--data", "coco:{tmp}"], "no annotations/captions_train2014.json"),
    (["--dinov2", "{clip}"], "expected a 'dinov2' one"),
    (["--clip", "{tmp}/none"], "no such checkpoint"),
    (["--set", "nope=1"], "unknown key"),
    (["--set", "batch_size=many"], "not a valid int"),
    (["--batch-size", "1"], "at least 2"),
])
def test_cli_errors_are_one_line(argv, match, towers, shapes, tmp_path, capsys):
    base = {"--data": f"jsonl:{shapes['train']}", "--dinov2": str(towers / "dino"),
            "--clip": str(towers / "clip"), "--out": str(tmp_path / "out")}
    argv = [a.format(tmp=tmp_path, clip=towers / "clip") for a in argv]
    for flag in list(base):
        if flag in argv:
            base.pop(flag)
    full = ["train", "aligner", *[x for kv in base.items() for x in kv], *argv,
            "--set", f"cache_dir={shapes['cache']}", "--image-size", str(SIZE)]
    capsys.readouterr()
    assert sedino_main(full) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
