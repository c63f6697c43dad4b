"""Bad input and accidents: every case is one line `sedino CMD: error: ...` with exit status 2 and nothing
at OUT changed; --overwrite replaces checkpoints only; verified checkpoints; images read right; a writer
killed mid-write loses nothing; random bytes and shapes raise only SedinoError."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sedino_jax.checkpoint import (
    CHECKPOINT_KIND,
    MANIFEST_FILE,
    load_checkpoint,
    read_model_checkpoint,
    save_checkpoint,
)
from sedino_jax.cli import main as sedino_main
from sedino_jax.errors import (
    CheckpointError,
    ConversionError,
    ImageError,
    OutputError,
    SedinoError,
    UnverifiedCheckpointWarning,
)
from sedino_jax.io import OWNER_FILE, claim_output_dir, read_owner, write_owner

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------ helpers
def snapshot(path: Path) -> dict:
    """Every entry under `path` (and `path` itself) with its kind, size and mtime: equal means untouched."""
    path = Path(path)
    if not path.exists():
        return {}
    entries = [path, *sorted(path.rglob("*"))] if path.is_dir() else [path]
    out = {}
    for p in entries:
        st = p.lstat()
        out[str(p.relative_to(path.parent))] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


def write_safetensors(path: Path, tensors: dict[str, np.ndarray]) -> None:
    """A .safetensors file written by hand (the format: u64 header length, JSON header, raw bytes)."""
    header, blobs, offset = {}, [], 0
    for name, array in tensors.items():
        data = np.ascontiguousarray(array, np.float32).tobytes()
        header[name] = {"dtype": "F32", "shape": list(array.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + b"".join(blobs))


def raw_safetensors(path: Path, header, body: bytes = b"") -> None:
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + body)


def tiny_fb_state(width: int = 32) -> dict[str, np.ndarray]:
    """A facebookresearch DINOv2 state dict of random tensors with the shapes of a tiny variant."""
    from sedino_jax.towers.dinov2 import Dinov2Config
    from weights_conversion.dinov2_formats import facebookresearch_expected

    config = Dinov2Config(hidden_size=width, num_layers=1, num_heads=2, mlp_dim=2 * width, pos_grid=2)
    rng = np.random.default_rng(0)
    return {k: rng.standard_normal(s).astype(np.float32) * 0.1
            for k, s in facebookresearch_expected(config).items()}


def talk2dino_state(text_dim: int = 8, vision_dim: int = 16) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {"linear_layer.weight": rng.standard_normal((vision_dim, text_dim)).astype(np.float32),
            "linear_layer.bias": rng.standard_normal(vision_dim).astype(np.float32),
            "hidden_layers.0.weight": rng.standard_normal((vision_dim, vision_dim)).astype(np.float32),
            "hidden_layers.0.bias": rng.standard_normal(vision_dim).astype(np.float32)}


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = sedino_main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_one_line_error(rc: int, err: str, command: str, match: str) -> None:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if not line.startswith(f"sedino {command}: warning")]
    assert lines and lines[0].startswith(f"sedino {command}: error: "), err
    assert len(lines) == 1, err
    assert match.lower() in lines[0].lower(), err


@pytest.fixture(scope="module")
def towers(tmp_path_factory):
    """Tiny DINOv2 and CLIP checkpoints (random weights) and an aligner that fits them."""
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.towers.clip import ClipConfig, ClipTextConfig, ClipVisionConfig, init_params
    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    root = tmp_path_factory.mktemp("towers")
    dino = Dinov2Model.random(Dinov2Config(hidden_size=32, num_layers=2, num_heads=4, mlp_dim=64, pos_grid=4))
    save_checkpoint(root / "dino", dino.params, dino.config.to_dict())
    clip_config = ClipConfig(
        text=ClipTextConfig(vocab_size=49408, width=32, mlp_dim=64, depth=1, num_heads=2),
        vision=ClipVisionConfig(image_size=32, patch_size=16, width=32, mlp_dim=64, depth=1, num_heads=2),
        projection_dim=16)
    save_checkpoint(root / "clip", init_params(clip_config, 1), clip_config.to_dict())
    Aligner.random(16, 32, act="tanh").save(root / "phi")
    return root


# ------------------------------------------------------------------------------------------ convert
def _convert_case(name: str, tmp: Path) -> tuple[list[str], Path, str]:
    """(argv, the path that must not change, expected message) for one bad `sedino convert`."""
    src = tmp / "t2d.safetensors"
    write_safetensors(src, talk2dino_state())
    fb = tmp / "fb.safetensors"
    write_safetensors(fb, tiny_fb_state())
    out = tmp / "out"
    if name == "overwrite-not-a-checkpoint":
        out.mkdir()
        (out / "precious.txt").write_text("keep me")
        return ["convert", "aligner", src, out, "--overwrite"], out, "not a sedino-jax checkpoint"
    if name == "overwrite-cwd":
        (tmp / "precious.txt").write_text("keep me")
        return ["convert", "aligner", src, ".", "--overwrite"], tmp, "not a sedino-jax checkpoint"
    if name == "overwrite-checkpoint-with-extra-files":
        save_checkpoint(out, {"w": np.ones(3, np.float32)}, {"family": "aligner"})
        (out / "notes.txt").write_text("mine")
        return ["convert", "aligner", src, out, "--overwrite"], out, "not a sedino-jax checkpoint"
    if name == "exists-without-overwrite":
        save_checkpoint(out, {"w": np.ones(3, np.float32)}, {"family": "aligner"})
        return ["convert", "aligner", src, out], out, "already exists"
    if name == "out-is-a-file":
        out.write_text("a file")
        return ["convert", "aligner", src, out, "--overwrite"], out, "is a file"
    if name == "out-under-a-file":
        (tmp / "blocker").write_text("a file")
        return ["convert", "aligner", src, tmp / "blocker" / "x"], tmp / "blocker", "is a file"
    if name == "truncated-safetensors":
        src.write_bytes(src.read_bytes()[:100])
        return ["convert", "aligner", src, out], out, "truncated"
    if name == "header-a-list":
        raw_safetensors(src, [1, 2, 3])
        return ["convert", "aligner", src, out], out, "header is a JSON list"
    if name == "header-no-dtype":
        raw_safetensors(src, {"linear_layer.weight": {"shape": [2], "data_offsets": [0, 8]}}, b"\0" * 8)
        return ["convert", "aligner", src, out], out, "lacks dtype"
    if name == "offsets-outside-the-file":
        raw_safetensors(src, {"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}, b"\0" * 8)
        return ["convert", "aligner", src, out], out, "data_offsets"
    if name == "empty-file":
        src.write_bytes(b"")
        return ["convert", "aligner", src, out], out, "shorter than the 8-byte header"
    if name == "corrupt-dinov2-config":
        hf = tmp / "hf"
        hf.mkdir()
        write_safetensors(hf / "model.safetensors", {"embeddings.cls_token": np.zeros((1, 1, 8))})
        (hf / "config.json").write_bytes(b"{\"model_type\": \"dinov2\", \x00\xff")
        return ["convert", "dinov2", hf, out], out, "config.json is corrupt"
    if name == "dinov2-config-wrong-type":
        hf = tmp / "hf"
        hf.mkdir()
        write_safetensors(hf / "model.safetensors", {"embeddings.cls_token": np.zeros((1, 1, 8))})
        (hf / "config.json").write_text(json.dumps({"model_type": "dinov2", "hidden_size": "big"}))
        return ["convert", "dinov2", hf, out], out, "config.json"
    if name == "corrupt-clip-config":
        hf = tmp / "hf"
        hf.mkdir()
        (hf / "config.json").write_text("[1, 2")
        return ["convert", "clip", hf, out], out, "config.json is corrupt"
    if name == "fb-2d-patch-embed":
        state = tiny_fb_state()
        state["patch_embed.proj.weight"] = state["patch_embed.proj.weight"].reshape(32, -1)
        write_safetensors(fb, state)
        return ["convert", "dinov2", fb, out], out, "expected 4 dimensions"
    if name == "fb-scalar-cls-token":
        state = tiny_fb_state()
        state["cls_token"] = np.float32(1.0).reshape(())
        write_safetensors(fb, state)
        return ["convert", "dinov2", fb, out], out, "expected 3 dimensions"
    if name == "num-heads-0":
        return ["convert", "dinov2", fb, out, "--num-heads", "0"], out, "--num-heads 0"
    if name == "num-heads-negative":
        return ["convert", "dinov2", fb, out, "--num-heads", "-1"], out, "--num-heads -1"
    if name == "num-heads-not-a-divisor":
        return ["convert", "dinov2", fb, out, "--num-heads", "5"], out, "positive divisor of 32"
    raise AssertionError(name)


CONVERT_CASES = [
    "overwrite-not-a-checkpoint", "overwrite-cwd", "overwrite-checkpoint-with-extra-files",
    "exists-without-overwrite", "out-is-a-file", "out-under-a-file", "truncated-safetensors", "header-a-list",
    "header-no-dtype", "offsets-outside-the-file", "empty-file", "corrupt-dinov2-config",
    "dinov2-config-wrong-type", "corrupt-clip-config", "fb-2d-patch-embed", "fb-scalar-cls-token",
    "num-heads-0", "num-heads-negative", "num-heads-not-a-divisor",
]


@pytest.mark.parametrize("case", CONVERT_CASES)
def test_convert_bad_input_is_one_line_and_changes_nothing(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv, guarded, match = _convert_case(case, tmp_path)
    before, siblings = snapshot(guarded), sorted(os.listdir(tmp_path))
    rc, _, err = run_cli(argv, capsys)
    assert_one_line_error(rc, err, "convert", match)
    assert snapshot(guarded) == before
    assert sorted(os.listdir(tmp_path)) == siblings  # no temp folder left either


def test_convert_good_sources_still_work(tmp_path, capsys):
    write_safetensors(tmp_path / "fb.safetensors", tiny_fb_state())
    rc, out, err = run_cli(["convert", "dinov2", tmp_path / "fb.safetensors", tmp_path / "dino",
                            "--num-heads", "2"], capsys)
    assert rc == 0, err
    from sedino_jax.towers.dinov2 import Dinov2Model

    model = Dinov2Model.from_checkpoint(tmp_path / "dino")
    assert model.config.num_heads == 2 and model.config.hidden_size == 32


def test_overwrite_replaces_a_checkpoint_atomically_with_umask_permissions(tmp_path, capsys):
    write_safetensors(tmp_path / "t2d.safetensors", talk2dino_state())
    out = tmp_path / "phi"
    save_checkpoint(out, {"w": np.ones(3, np.float32)}, {"family": "aligner"})
    # leftovers of killed writers (their pid gone) are removed by the next write to the same OUT
    # (only those carrying the checkpoint owner marker, or empty: a user's look-alike folder stays)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for kind in ("tmp", "old"):
        (tmp_path / f".phi.{kind}-{dead.pid}-abc").mkdir()
        (tmp_path / f".phi.{kind}-{dead.pid}-abc" / "junk").write_text("x")
        write_owner(tmp_path / f".phi.{kind}-{dead.pid}-abc", CHECKPOINT_KIND)
    (tmp_path / f".phi.old-{dead.pid}-empty").mkdir()
    (tmp_path / f".phi.old-{dead.pid}-mine").mkdir()  # the user's: no marker
    (tmp_path / f".phi.old-{dead.pid}-mine" / "notes.txt").write_text("keep")
    (tmp_path / ".phi.old-backup").mkdir()  # the user's backup
    (tmp_path / ".phi.old-backup" / "notes.txt").write_text("keep")
    (tmp_path / ".other.tmp-1-x").mkdir()  # another OUT's: not ours to touch
    old_umask = os.umask(0o027)
    try:
        rc, _, err = run_cli(["convert", "aligner", tmp_path / "t2d.safetensors", out, "--overwrite"], capsys)
    finally:
        os.umask(old_umask)
    assert rc == 0, err
    assert sorted(os.listdir(tmp_path)) == [".other.tmp-1-x", f".phi.old-{dead.pid}-mine", ".phi.old-backup",
                                            "phi", "t2d.safetensors"]
    assert sorted(os.listdir(out)) == [OWNER_FILE, "config.json", MANIFEST_FILE, "params"]
    assert (out.stat().st_mode & 0o777) == 0o750 and ((out / "params").stat().st_mode & 0o777) == 0o750
    from sedino_jax.encoder.aligner import Aligner

    phi = Aligner.from_checkpoint(out)
    expected = talk2dino_state()["linear_layer.weight"].T
    np.testing.assert_array_equal(np.asarray(phi.params["dense_0"]["kernel"]), expected)


def test_a_full_disk_leaves_the_old_checkpoint(tmp_path, capsys, monkeypatch):
    import errno

    import orbax.checkpoint as ocp

    write_safetensors(tmp_path / "t2d.safetensors", talk2dino_state())
    out = tmp_path / "phi"
    save_checkpoint(out, {"w": np.ones(3, np.float32)}, {"family": "aligner"})
    before = snapshot(out)

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ocp.StandardCheckpointer, "save", full)
    rc, _, err = run_cli(["convert", "aligner", tmp_path / "t2d.safetensors", out, "--overwrite"], capsys)
    assert_one_line_error(rc, err, "convert", "No space left on device")
    assert snapshot(out) == before
    assert sorted(os.listdir(tmp_path)) == ["phi", "t2d.safetensors"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_parent_is_refused_before_work(tmp_path, capsys):
    write_safetensors(tmp_path / "t2d.safetensors", talk2dino_state())
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        rc, _, err = run_cli(["convert", "aligner", tmp_path / "t2d.safetensors", locked / "phi"], capsys)
        assert_one_line_error(rc, err, "convert", "not writable")
        assert os.listdir(locked) == []
    finally:
        locked.chmod(0o755)


# ------------------------------------------------------------------------------------------ loading
def _damage(kind: str, ckpt: Path) -> str:
    """Damage a checkpoint; returns the expected message."""
    files = sorted((p for p in (ckpt / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    biggest = files[-1]
    if kind == "flipped-byte":
        data = bytearray(biggest.read_bytes())
        data[len(data) // 2] ^= 0x55
        biggest.write_bytes(bytes(data))
        return "sha256"
    if kind == "truncated":
        biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 2])
        return "truncated"
    if kind == "missing-file":
        biggest.unlink()
        return "missing"
    if kind == "edited-num-heads":
        config = json.loads((ckpt / "config.json").read_text())
        config["num_heads"] = 8  # still divides the width 32: only the manifest can tell
        (ckpt / "config.json").write_text(json.dumps(config))
        return "num_heads is 8, written as 4"
    if kind == "heads-do-not-divide":
        config = json.loads((ckpt / "config.json").read_text())
        config["num_heads"] = 5
        (ckpt / "config.json").write_text(json.dumps(config))
        return "num_heads 5"
    if kind == "zero-heads":
        config = json.loads((ckpt / "config.json").read_text())
        config["num_heads"] = 0
        (ckpt / "config.json").write_text(json.dumps(config))
        return "'num_heads' is 0"
    if kind == "corrupt-config":
        (ckpt / "config.json").write_bytes(b"\x89PNG garbage")
        return "config.json is corrupt"
    if kind == "corrupt-manifest":
        (ckpt / MANIFEST_FILE).write_text("{")
        return "manifest.json is corrupt"
    raise AssertionError(kind)


LOAD_CASES = ["flipped-byte", "truncated", "missing-file", "edited-num-heads", "heads-do-not-divide",
              "zero-heads", "corrupt-config", "corrupt-manifest"]


@pytest.mark.parametrize("case", LOAD_CASES)
def test_a_damaged_checkpoint_is_one_line(case, towers, tmp_path, capsys, photos):
    import shutil

    shutil.copytree(towers / "dino", tmp_path / "dino")
    match = _damage(case, tmp_path / "dino")
    Image.fromarray(photos["chelsea"]).save(tmp_path / "cat.png")
    out = tmp_path / "enc"
    rc, _, err = run_cli(["encode", tmp_path / "cat.png", "--instruction", "pick up the cat", "--size", "56",
                          "--out", out, "--dinov2", tmp_path / "dino", "--clip", towers / "clip",
                          "--aligner", towers / "phi"], capsys)
    assert_one_line_error(rc, err, "encode", match)
    assert not out.exists()


def test_library_raises_checkpoint_errors_and_verify_false_opts_out(towers, tmp_path):
    import shutil

    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    shutil.copytree(towers / "dino", tmp_path / "dino")
    _damage("flipped-byte", tmp_path / "dino")
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(tmp_path / "dino")
    with pytest.raises(CheckpointError, match="sha256"):
        Dinov2Model.from_checkpoint(tmp_path / "dino")
    try:  # without verification the damaged bytes may decode; anything raised is still a SedinoError
        read_model_checkpoint(tmp_path / "dino", Dinov2Config, verify=False)
    except SedinoError:
        pass


def test_non_finite_params_are_an_error(tmp_path):
    from sedino_jax.encoder.aligner import Aligner

    phi = Aligner.random(4, 8)
    params = {k: {n: np.array(a) for n, a in v.items()} for k, v in phi.params.items()}
    params["dense_1"]["kernel"][2, 3] = np.nan
    save_checkpoint(tmp_path / "phi", params, phi.config.to_dict())
    with pytest.raises(CheckpointError, match="dense_1/kernel holds 1 non-finite"):
        Aligner.from_checkpoint(tmp_path / "phi")
    loaded = Aligner.from_checkpoint(tmp_path / "phi", verify=False)
    assert np.isnan(np.asarray(loaded.params["dense_1"]["kernel"])[2, 3])


def test_shapes_that_do_not_fit_the_config_name_the_field(towers, tmp_path):
    import shutil

    from sedino_jax.towers.dinov2 import Dinov2Model

    shutil.copytree(towers / "dino", tmp_path / "dino")
    (tmp_path / "dino" / MANIFEST_FILE).unlink()  # an older checkpoint: only the shapes can tell
    config = json.loads((tmp_path / "dino" / "config.json").read_text())
    config["num_layers"] = 3
    (tmp_path / "dino" / "config.json").write_text(json.dumps(config))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnverifiedCheckpointWarning)
        with pytest.raises(CheckpointError, match="num_layers"):
            Dinov2Model.from_checkpoint(tmp_path / "dino")


def test_an_older_checkpoint_loads_with_a_warning(towers, tmp_path, capsys, photos):
    import shutil

    from sedino_jax.encoder.aligner import Aligner

    shutil.copytree(towers / "phi", tmp_path / "phi")
    (tmp_path / "phi" / MANIFEST_FILE).unlink()
    with pytest.warns(UnverifiedCheckpointWarning, match="not verified"):
        phi = Aligner.from_checkpoint(tmp_path / "phi")
    reference = Aligner.from_checkpoint(towers / "phi")
    np.testing.assert_array_equal(np.asarray(phi.params["dense_0"]["kernel"]),
                                  np.asarray(reference.params["dense_0"]["kernel"]))
    # the warning says what was checked and what could not be; strict refuses such a checkpoint
    with pytest.warns(UnverifiedCheckpointWarning, match="checked against the parameter shapes.*sha256"):
        Aligner.from_checkpoint(tmp_path / "phi")
    with pytest.raises(CheckpointError, match="no manifest.json.*strict"):
        Aligner.from_checkpoint(tmp_path / "phi", strict=True)
    # without a manifest the shapes are still compared with the config
    config = json.loads((tmp_path / "phi" / "config.json").read_text())
    config["vision_dim"] += 1
    (tmp_path / "phi" / "config.json").write_text(json.dumps(config))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnverifiedCheckpointWarning)
        with pytest.raises(CheckpointError, match="does not fit the params"):
            Aligner.from_checkpoint(tmp_path / "phi")


def test_a_config_edited_in_both_config_and_manifest_is_caught(towers, tmp_path):
    import shutil

    from sedino_jax.towers.dinov2 import Dinov2Model

    shutil.copytree(towers / "dino", tmp_path / "dino")
    for name in ("config.json", MANIFEST_FILE):
        data = json.loads((tmp_path / "dino" / name).read_text())
        # 8 divides the width 32: the param shapes stay the same
        (data["config"] if name == MANIFEST_FILE else data)["num_heads"] = 8
        (tmp_path / "dino" / name).write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="manifest.json was edited"):
        Dinov2Model.from_checkpoint(tmp_path / "dino")


def test_overwrite_refuses_a_checkpoint_without_the_owner_marker(tmp_path):
    out = tmp_path / "ckpt"
    save_checkpoint(out, {"w": np.ones(3, np.float32)}, {"family": "aligner", "run": "old"})
    (out / OWNER_FILE).unlink()  # a copy, or an older version's: not known to be ours
    with pytest.raises(CheckpointError, match="no .sedino-owner.json marker.*nothing was deleted"):
        save_checkpoint(out, {"w": np.zeros(3, np.float32)}, {"family": "aligner"}, overwrite=True)
    assert load_checkpoint(out)[1]["run"] == "old"


def test_claimed_output_dirs_replace_only_what_the_command_wrote(tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "thesis.tex").write_text("mine")
    for flags in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(OutputError, match="no .sedino-owner.json marker.*nothing was deleted"):
            claim_output_dir(user, "train-aligner", **flags)
    assert sorted(os.listdir(user)) == ["thesis.tex"]
    run = claim_output_dir(tmp_path / "run", "train-aligner")
    assert read_owner(run)["kind"] == "train-aligner" and read_owner(run)["pid"] == os.getpid()
    (run / "metrics.jsonl").write_text("{}")
    (run / "notes.txt").write_text("the user's")
    with pytest.raises(OutputError, match="--overwrite"):
        claim_output_dir(run, "train-aligner")
    with pytest.raises(OutputError, match="'train-aligner' output"):
        claim_output_dir(run, "collect", overwrite=True)  # another command's folder
    claim_output_dir(run, "train-aligner", overwrite=True, outputs=("metrics.jsonl", "report.json"))
    assert sorted(os.listdir(run)) == [OWNER_FILE, "notes.txt"]


# ------------------------------------------------------------------------------------------ encode, segment
def _encode_case(name: str, tmp: Path, towers: Path) -> tuple[list[str], Path, str]:
    image = tmp / "cat.png"
    weights = ["--dinov2", towers / "dino", "--clip", towers / "clip", "--aligner", towers / "phi"]
    out = tmp / "o"
    base = ["encode", image, "--instruction", "pick up the cat", "--out", out]
    if name == "size-0":
        return base + ["--size", "0", *weights], out, "--size 0"
    if name == "size-negative":
        return base + ["--size", "-56", *weights], out, "--size -56"
    if name == "size-not-a-multiple":
        return base + ["--size", "50", *weights], out, "multiple of the patch size 14"
    if name == "threshold-nan":
        return base + ["--threshold", "nan", *weights], out, "--threshold nan"
    if name == "max-tags-0":
        return base + ["--max-tags", "0", *weights], out, "--max-tags 0"
    if name == "out-is-a-file":
        out.write_text("a file")
        return base + weights, out, "is a file"
    if name == "image-smaller-than-a-patch":
        Image.fromarray(np.zeros((10, 40, 3), np.uint8)).save(image)
        return base + ["--size", "56", *weights], out, "40x10 pixels"
    if name == "segment-binary-classes-file":
        (tmp / "classes.bin").write_bytes(bytes(range(256)))
        return (["segment", image, "--classes-file", tmp / "classes.bin", "--out", out, *weights], out,
                "not a UTF-8 text file")
    if name == "segment-nul-classes-file":
        (tmp / "classes.txt").write_bytes(b"cat\x00dog\n")
        return (["segment", image, "--classes-file", tmp / "classes.txt", "--out", out, *weights], out,
                "NUL bytes")
    if name == "segment-background-class":
        return (["segment", image, "--classes", "cat,background", "--out", out, *weights], out,
                "named 'background'")
    if name == "segment-background-nan":
        return (["segment", image, "--classes", "cat", "--background", "nan", "--out", out, *weights], out,
                "--background nan")
    if name == "segment-stride-0":
        return (["segment", image, "--classes", "cat", "--slide", "--stride", "0", "--out", out, *weights],
                out, "--stride 0")
    if name == "segment-out-under-a-file":
        (tmp / "blocker").write_text("x")
        return (["segment", image, "--classes", "cat", "--out", tmp / "blocker" / "o", *weights],
                tmp / "blocker", "is a file")
    raise AssertionError(name)


ENCODE_CASES = ["size-0", "size-negative", "size-not-a-multiple", "threshold-nan", "max-tags-0",
                "out-is-a-file", "image-smaller-than-a-patch", "segment-binary-classes-file",
                "segment-nul-classes-file", "segment-background-class", "segment-background-nan",
                "segment-stride-0", "segment-out-under-a-file"]


@pytest.mark.parametrize("case", ENCODE_CASES)
def test_encode_segment_bad_input_is_one_line_before_work(case, towers, tmp_path, capsys, photos,
                                                          monkeypatch):
    import sedino_jax.loading

    Image.fromarray(photos["chelsea"]).save(tmp_path / "cat.png")
    argv, guarded, match = _encode_case(case, tmp_path, towers)
    before = snapshot(guarded)

    def no_towers(*args, **kwargs):
        raise AssertionError("the towers were loaded before the input was checked")

    monkeypatch.setattr(sedino_jax.loading, "load_encoder", no_towers)
    rc, _, err = run_cli(argv, capsys)
    assert_one_line_error(rc, err, argv[0], match)
    assert snapshot(guarded) == before


def test_a_long_tag_gives_short_distinct_file_names(towers, tmp_path, capsys, photos):
    Image.fromarray(photos["chelsea"]).save(tmp_path / "cat.png")
    word = "x" * 2000
    rc, out, err = run_cli(["encode", tmp_path / "cat.png", "--instruction", f"pick up the {word}",
                            "--size", "56", "--out", tmp_path / "enc", "--dinov2", towers / "dino",
                            "--clip", towers / "clip", "--aligner", towers / "phi"], capsys)
    assert rc == 0, err
    names = sorted(os.listdir(tmp_path / "enc"))
    assert len(names) == 3 and all(len(n.encode()) <= 255 for n in names)
    assert any(n.startswith("tag0_xxx") and n.endswith("_similarity.png") for n in names)


def test_background_as_a_class_without_a_background_channel(towers, tmp_path, capsys, photos):
    Image.fromarray(photos["chelsea"]).save(tmp_path / "cat.png")
    rc, out, err = run_cli(["segment", tmp_path / "cat.png", "--classes", "cat,background", "--background",
                            "-1", "--size", "56", "--out", tmp_path / "seg", "--dinov2", towers / "dino",
                            "--clip", towers / "clip", "--aligner", towers / "phi"], capsys)
    assert rc == 0, err
    labels = np.asarray(Image.open(tmp_path / "seg" / "cat_labels.png"))
    rows = [line.split() for line in out.splitlines()[1:3]]
    assert [r[1] for r in rows] == ["cat", "background"]
    assert [int(r[2]) for r in rows] == [int((labels == 0).sum()), int((labels == 1).sum())]


# ------------------------------------------------------------------------------------------ images
def _png16(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array.astype(np.uint16)).save(path)  # mode I;16


def test_16_bit_grayscale_is_scaled_not_clipped(tmp_path):
    from sedino_jax.encoder.segmentation import load_image

    values = np.random.default_rng(0).integers(0, 65536, (30, 40)).astype(np.uint16)
    _png16(tmp_path / "g16.png", values)
    with pytest.warns(UserWarning, match="16-bit"):
        rgb = load_image(tmp_path / "g16.png")
    expected = np.floor(values / 257.0 + 0.5).astype(np.uint8)  # the nearest 8-bit level
    assert rgb.shape == (30, 40, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, np.repeat(expected[..., None], 3, -1))


def test_palette_grayscale_and_rgba_are_converted_with_a_note(tmp_path):
    from sedino_jax.encoder.segmentation import load_image

    rng = np.random.default_rng(0)
    palette = rng.integers(0, 256, (256, 3)).astype(np.uint8)
    index = rng.integers(0, 256, (20, 24)).astype(np.uint8)
    image = Image.fromarray(index, mode="P")
    image.putpalette(palette.ravel().tolist())
    image.save(tmp_path / "p.png")
    with pytest.warns(UserWarning, match="palette"):
        np.testing.assert_array_equal(load_image(tmp_path / "p.png"), palette[index])
    gray = rng.integers(0, 256, (20, 24)).astype(np.uint8)
    Image.fromarray(gray).save(tmp_path / "l.png")
    with pytest.warns(UserWarning, match="grayscale"):
        np.testing.assert_array_equal(load_image(tmp_path / "l.png"), np.repeat(gray[..., None], 3, -1))
    rgba = rng.integers(0, 256, (20, 24, 4)).astype(np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "a.png")
    with pytest.warns(UserWarning, match="alpha"):
        np.testing.assert_array_equal(load_image(tmp_path / "a.png"), rgba[..., :3])
    rgb = rng.integers(0, 256, (20, 24, 3)).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a plain RGB image: no note
        np.testing.assert_array_equal(load_image(tmp_path / "rgb.png"), rgb)


def test_an_image_smaller_than_a_patch_is_refused(tmp_path):
    from sedino_jax.encoder.segmentation import load_image

    Image.fromarray(np.zeros((13, 100, 3), np.uint8)).save(tmp_path / "thin.png")
    with pytest.raises(ImageError, match="100x13 pixels; expected at least 14"):
        load_image(tmp_path / "thin.png", min_side=14)
    assert load_image(tmp_path / "thin.png").shape == (13, 100, 3)


# ------------------------------------------------------------------------------------------ the CLI itself
def test_unexpected_errors_are_one_line_with_a_hint_and_debug_shows_the_traceback(monkeypatch, capsys):
    import sedino_jax.encoder.tags as tags

    def broken(*args, **kwargs):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(tags, "extract_tags", broken)
    monkeypatch.delenv("SEDINO_DEBUG", raising=False)
    rc, _, err = run_cli(["tags", "pick up the cup"], capsys)
    assert rc == 1 and err.count("\n") == 1 and "SEDINO_DEBUG=1" in err and "RuntimeError: boom" in err
    monkeypatch.setenv("SEDINO_DEBUG", "1")
    with pytest.raises(RuntimeError, match="boom"):
        sedino_main(["tags", "pick up the cup"])


def test_os_errors_are_one_line(monkeypatch, capsys):
    import errno

    import sedino_jax.encoder.tags as tags

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", "/some/file")

    monkeypatch.setattr(tags, "extract_tags", denied)
    monkeypatch.delenv("SEDINO_DEBUG", raising=False)
    rc, _, err = run_cli(["tags", "x"], capsys)
    assert rc == 2 and err == "sedino tags: error: Permission denied: /some/file\n"


def test_check_writable_and_safe_filename(tmp_path):
    from sedino_jax.errors import OutputError
    from sedino_jax.io import atomic_write_text, check_writable, safe_filename

    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a directory"):
        check_writable(tmp_path, "--json")
    with pytest.raises(OutputError, match="is a file"):
        check_writable(tmp_path / "f" / "x.json", "--json")
    with pytest.raises(OutputError, match="is a file"):
        check_writable(tmp_path / "f", "--out", directory=True)
    assert check_writable(tmp_path / "new" / "deep" / "x.json", "--json") == tmp_path / "new/deep/x.json"
    try:  # sysfs refuses new files even to root: a real read-only place whatever the permission bits
        open("/sys/sedino-probe.json", "w").close()
    except OSError:
        with pytest.raises(OutputError, match="cannot create it in /sys"):
            check_writable("/sys/sedino-probe.json", "--json")
    assert not (tmp_path / "new").exists()
    long_a, long_b = "ä" * 1000 + "a", "ä" * 1000 + "b"
    a, b = safe_filename(long_a, suffix=".png"), safe_filename(long_b, suffix=".png")
    assert a != b and len(a.encode()) <= 120 and a.endswith(".png") and a.startswith("ää")
    assert safe_filename("../etc/passwd") == "_._etc_passwd" and safe_filename("cup") == "cup"
    import stat

    if stat.S_ISCHR(os.stat("/dev/full").st_mode):  # a device is written into, never renamed over
        with pytest.raises(OutputError, match="No space left"):
            atomic_write_text("/dev/full", "x" * 10)
        assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    atomic_write_text(tmp_path / "r.json", "{}")
    assert (tmp_path / "r.json").read_text() == "{}" and sorted(os.listdir(tmp_path)) == ["f", "r.json"]


# ------------------------------------------------------------------------------------------ kill mid-write
KILL_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from sedino_jax.checkpoint import save_checkpoint
    params = {f"w{i}": np.full((1024, 1024), float(i), np.float32) for i in range(24)}  # 96 MB
    while True:
        save_checkpoint(sys.argv[1], params, {"family": "aligner", "run": "killed"}, overwrite=True)
""")


@pytest.mark.slow
def test_a_writer_killed_mid_write_loses_nothing(tmp_path):
    out = tmp_path / "ckpt"
    save_checkpoint(out, {"w": np.arange(6, dtype=np.float32)}, {"family": "aligner", "run": "old"})
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(out)], env=env, cwd=ROOT)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not any(p.name.startswith(".ckpt.tmp-") for p in tmp_path.iterdir()):
            time.sleep(0.005)
        time.sleep(0.05)  # inside the write of the params
        assert proc.poll() is None, "the writer ended on its own"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    left = [p.name for p in tmp_path.iterdir() if p.name != "ckpt"]
    assert left and all(n.startswith((".ckpt.tmp-", ".ckpt.old-")) for n in left)
    params, config = load_checkpoint(out)  # verified: either the old or a complete new checkpoint
    assert config["run"] in ("old", "killed")
    if config["run"] == "old":
        np.testing.assert_array_equal(params["w"], np.arange(6, dtype=np.float32))
    save_checkpoint(out, {"w": np.ones(2, np.float32)}, {"family": "aligner", "run": "next"}, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    assert load_checkpoint(out)[1]["run"] == "next"


# ------------------------------------------------------------------------------------------ properties
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

PROPERTY = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@PROPERTY
@given(data=st.binary(max_size=600))
def test_random_bytes_as_safetensors_raise_only_conversion_errors(tmp_path, data):
    from weights_conversion.state_dict import read_safetensors

    path = tmp_path / "x.safetensors"
    path.write_bytes(data)
    try:
        read_safetensors(path)
    except ConversionError:
        pass


@PROPERTY
@given(header=st.recursive(st.none() | st.booleans() | st.integers(-5, 50) | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
                               st.sampled_from(["dtype", "shape", "data_offsets", "w", "__metadata__"]),
                               inner, max_size=4), max_leaves=12),
       body=st.binary(max_size=64))
def test_random_headers_raise_only_conversion_errors(tmp_path, header, body):
    from weights_conversion.state_dict import read_safetensors

    path = tmp_path / "x.safetensors"
    raw_safetensors(path, {"w": header} if not isinstance(header, dict) else header, body)
    try:
        read_safetensors(path)
    except ConversionError:
        pass


@PROPERTY
@given(data=st.binary(max_size=400),
       prefix=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"GIF89a", b"\xff\xd8"]))
def test_random_bytes_as_an_image_raise_only_image_errors(tmp_path, data, prefix):
    from sedino_jax.encoder.segmentation import load_image

    path = tmp_path / "x.png"
    path.write_bytes(prefix + data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image = load_image(path)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[-1] == 3
    except ImageError:
        pass


@PROPERTY
@given(height=st.integers(1, 20), width=st.integers(1, 20),
       mode=st.sampled_from(["L", "LA", "RGB", "RGBA", "P", "I;16", "I", "F", "1", "CMYK"]),
       seed=st.integers(0, 3))
def test_random_shapes_and_modes_decode_to_uint8_rgb(tmp_path, height, width, mode, seed):
    from sedino_jax.encoder.segmentation import load_image

    image = Image.effect_noise((width, height), 60 + 10 * seed).convert(mode)
    suffix = ".tiff" if mode in ("F", "CMYK", "I") else ".png"
    image.save(tmp_path / f"x{suffix}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rgb = load_image(tmp_path / f"x{suffix}", min_side=4)
        assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8
    except ImageError:
        assert min(height, width) < 4


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    params = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.ones(5, np.float32)}
    save_checkpoint(root / "c", params, {"family": "aligner"})
    return root / "c"


@PROPERTY
@given(choice=st.integers(0, 10_000), position=st.floats(0, 1), byte=st.integers(1, 255),
       truncate=st.booleans())
def test_random_corruptions_of_a_checkpoint_are_caught(tmp_path, small_checkpoint, choice, position, byte,
                                                       truncate):
    import shutil

    target = tmp_path / f"c{choice}"
    shutil.copytree(small_checkpoint, target)
    files = sorted(p for p in target.rglob("*") if p.is_file())
    victim = files[choice % len(files)]
    data = bytearray(victim.read_bytes())
    at = min(int(position * len(data)), max(len(data) - 1, 0))
    if truncate or not data:
        data = data[:at]
    else:
        data[at] ^= byte
    victim.write_bytes(bytes(data))
    try:
        params, config = load_checkpoint(target)
    except SedinoError:
        pass
    else:  # only a change that means nothing (JSON whitespace) may load, and then it loads the same thing
        assert victim.suffix == ".json" and config == {"family": "aligner"}
        np.testing.assert_array_equal(params["a"], np.arange(12, dtype=np.float32).reshape(3, 4))
    shutil.rmtree(target)


# ------------------------------------------------------------------------------------------ command outputs
def _user_folder(path: Path, *names: str) -> Path:
    """A user's folder (no owner marker) holding sub-folders and files named like a command's outputs."""
    path.mkdir(parents=True, exist_ok=True)
    for name in names:
        if "." in name:
            (path / name).write_text("the user's")
        else:
            (path / name).mkdir()
            (path / name / "thesis.tex").write_text("the user's")
    return path


def _no_work(*args, **kwargs):
    """Stands in for a command's work: reached only when its --out checks let it through."""
    raise AssertionError("the work started although --out should have been refused")


def test_demo_never_deletes_folders_it_did_not_make(tmp_path, capsys, monkeypatch):
    import sedino_jax.demo.run

    monkeypatch.setenv("SEDINO_HOME", str(tmp_path / "home"))
    monkeypatch.setattr(sedino_jax.demo.run, "_run", _no_work)  # a check that lets it through fails at once
    user = _user_folder(tmp_path / "user", "aligner", "policy", "demos", "summary.json")
    before = snapshot(user)
    rc, _, err = run_cli(["demo", "--quick", "--out", user], capsys)
    assert_one_line_error(rc, err, "demo", "no .sedino-owner.json marker")
    assert snapshot(user) == before
    # an earlier demo's folder (marked) whose 'policy' the user replaced by a folder of their own
    demo = tmp_path / "demo"
    claim_output_dir(demo, "demo")
    claim_output_dir(demo / "aligner", "train-aligner")
    _user_folder(demo, "policy")
    before = snapshot(demo)
    rc, _, err = run_cli(["demo", "--quick", "--out", demo], capsys)
    assert_one_line_error(rc, err, "demo", "'policy'")
    assert snapshot(demo) == before  # checked first: not even the demo's own aligner is gone


def test_collect_never_deletes_shards_of_an_unmarked_folder(tmp_path, capsys, monkeypatch):
    import sedino_jax.sim.rollout

    monkeypatch.setattr(sedino_jax.sim.rollout, "check_cameras", _no_work)  # the first step after the claim
    user = _user_folder(tmp_path / "user", "episodes-00000.npz")
    before = snapshot(user)
    for extra in ([], ["--overwrite"]):
        rc, _, err = run_cli(["collect", "--suite", "spatial", "--out", user, "--episodes-per-task", "1",
                              *extra], capsys)
        assert_one_line_error(rc, err, "collect", "no .sedino-owner.json marker")
        assert snapshot(user) == before
    rc, _, err = run_cli(["collect", "--suite", "spatial", "--out", tmp_path / "new", "--num-envs", "0"],
                         capsys)
    assert_one_line_error(rc, err, "collect", "--num-envs must be >= 1")
    assert not (tmp_path / "new").exists()


def test_trainers_never_replace_metrics_they_did_not_write(towers, tmp_path, capsys):
    weights = ["--dinov2", towers / "dino", "--clip", towers / "clip"]
    user = _user_folder(tmp_path / "user", "metrics.jsonl", "report.json")
    before = snapshot(user)
    rc, _, err = run_cli(["train", "aligner", "--data", tmp_path / "none.jsonl", "--out", user, *weights],
                         capsys)
    assert_one_line_error(rc, err, "train", "no .sedino-owner.json marker")
    rc, _, err = run_cli(["train", "aligner", "--data", tmp_path / "none.jsonl", "--out", user, "--resume",
                          *weights], capsys)
    assert_one_line_error(rc, err, "train", "no .sedino-owner.json marker")
    rc, _, err = run_cli(["train", "policy", "--demos", tmp_path / "d", "--encoder", "state", "--out", user,
                          *weights], capsys)
    assert_one_line_error(rc, err, "train", "no .sedino-owner.json marker")
    assert snapshot(user) == before
    # another command's output is not this one's either
    other = claim_output_dir(tmp_path / "other", "train-policy")
    (other / "metrics.jsonl").write_text("{}")
    rc, _, err = run_cli(["train", "aligner", "--data", tmp_path / "none.jsonl", "--out", other, *weights],
                         capsys)
    assert_one_line_error(rc, err, "train", "'train-policy' output")


def test_the_cli_names_its_command_in_the_markers(tmp_path, capsys):
    import sedino_jax.io as io

    before = io._command
    try:
        run_cli(["collect", "--suite", "spatial", "--out", tmp_path / "d", "--num-envs", "0"], capsys)
        assert io.owner_record("x")["command"] == "sedino collect"
    finally:
        io.set_command(before)
    from sedino_jax._version import __version__

    assert io.owner_record("x")["version"] == __version__


def test_a_demo_rerun_replaces_only_its_marked_parts(tmp_path):
    from sedino_jax.demo.inputs import claim_demo_dir

    demo = claim_demo_dir(tmp_path / "demo")
    for name, kind in (("aligner", "train-aligner"), ("policy", "train-policy"), ("demos", "collect")):
        (claim_output_dir(demo / name, kind) / "metrics.jsonl").write_text("{}")
    (demo / "summary.json").write_text("{}")
    (demo / "notes.txt").write_text("the user's")
    claim_demo_dir(demo)
    assert sorted(os.listdir(demo)) == [OWNER_FILE, "notes.txt"]
    assert read_owner(demo)["kind"] == "demo"


# ------------------------------------------------------------------------------------------ train states
def _state_manager(root: Path):
    """An Orbax CheckpointManager as the trainers make theirs, with steps 10 and 20 saved and sealed."""
    import orbax.checkpoint as ocp

    from train.train_state import seal

    manager = ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(max_to_keep=5, create=True))
    for step in (10, 20):
        state = {"params": {"w": np.full((64,), float(step), np.float32)},
                 "step": np.full((1,), step, np.int32)}
        manager.save(step, args=ocp.args.StandardSave(state), force=True)
        seal(manager, step)
    return manager


def _restore_latest(manager):
    import orbax.checkpoint as ocp

    from train.train_state import restore_verified

    target = {"params": {"w": np.zeros((64,), np.float32)}, "step": np.zeros((1,), np.int32)}
    return restore_verified(manager, lambda s: manager.restore(s, args=ocp.args.StandardRestore(target)),
                            params_of=lambda state: state["params"])


def _largest_file(step_dir: Path) -> Path:
    from train.train_state import STATE_MANIFEST

    return max((p for p in step_dir.rglob("*") if p.is_file() and p.name != STATE_MANIFEST),
               key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("damage", ["flip", "delete", "no-manifest"])
def test_a_damaged_train_state_falls_back_to_the_previous_step(tmp_path, damage, caplog):
    from train.train_state import DAMAGED_DIR, STATE_MANIFEST

    manager = _state_manager(tmp_path / "run" / "state")
    step, state = _restore_latest(manager)
    assert step == 20 and float(state["params"]["w"][0]) == 20.0  # undamaged: the latest
    target = _largest_file(tmp_path / "run" / "state" / "20")
    if damage == "flip":
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0x01
        target.write_bytes(bytes(data))
    elif damage == "delete":
        target.unlink()
    else:
        (tmp_path / "run" / "state" / "20" / STATE_MANIFEST).unlink()
    with caplog.at_level("WARNING"):
        step, state = _restore_latest(manager)
    assert step == 10 and float(state["params"]["w"][0]) == 10.0
    assert "step 20 is damaged" in caplog.text and "resumed from step 10" in caplog.text
    expected = {"flip": "changed after it was saved", "delete": f"{target} is missing",
                "no-manifest": f"{STATE_MANIFEST} is missing"}[damage]
    assert expected in caplog.text  # found by the manifest, before any read
    assert [p.name.startswith("state-20-") for p in (tmp_path / "run" / DAMAGED_DIR).iterdir()] == [True]
    assert manager.all_steps() == [10]  # kept aside, not deleted, and step 20 can be saved again


def test_a_train_state_with_no_complete_step_is_one_line(tmp_path):
    manager = _state_manager(tmp_path / "state")
    for step in (10, 20):
        target = _largest_file(tmp_path / "state" / str(step))
        data = bytearray(target.read_bytes())
        data[-1] ^= 0x80
        target.write_bytes(bytes(data))
    with pytest.raises(SedinoError, match=r"train state at step 20 is damaged .*20/.* changed after it was "
                       r"saved.*no earlier step is complete") as error:
        _restore_latest(manager)
    assert "\n" not in str(error.value)
    assert manager.all_steps() == [10, 20]  # nothing moved or deleted


def test_a_run_that_never_finished_a_save_starts_anew(tmp_path, caplog):
    from train.train_state import STATE_MANIFEST

    manager = _state_manager(tmp_path / "run" / "state")
    for step in (10, 20):
        (tmp_path / "run" / "state" / str(step) / STATE_MANIFEST).unlink()
    with caplog.at_level("WARNING"):
        assert _restore_latest(manager) is None
    assert "starting the run from step 0" in caplog.text and manager.all_steps() == []


# ------------------------------------------------------------------------------------------ diverged runs
@pytest.fixture(scope="module")
def image_pairs(tmp_path_factory):
    """16 random 56 x 56 images with captions (a JSONL source); its features are cached in ROOT/cache by the
    first run that extracts them."""
    root = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(0)
    lines = []
    for i in range(16):
        Image.fromarray(rng.integers(0, 256, (56, 56, 3), dtype=np.uint8)).save(root / f"{i:02d}.png")
        lines.append(json.dumps({"image": f"{i:02d}.png", "text": f"a thing number {i % 5}"}))
    (root / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def state_demos(tmp_path_factory):
    """Demonstrations of two tasks with privileged states (ROOT/demos), and a copy with one NaN in an
    action (ROOT/poisoned): what a broken recording gives."""
    from sedino_jax.policies import encoders
    from sedino_jax.policies.data import EpisodeWriter

    root = tmp_path_factory.mktemp("state_demos")
    for name in ("demos", "poisoned"):
        rng = np.random.default_rng(0)
        writer = EpisodeWriter(root / name, [], 0, 0.05, shard_steps=12)
        for i, n in enumerate((9, 6, 8, 7, 10, 5)):
            steps = {"proprio": rng.normal(size=(n, 12)).astype(np.float32),
                     "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
                     "state": rng.normal(size=(n, encoders.STATE_TOKENS, encoders.STATE_FIELDS)).astype(
                         np.float32)}
            if name == "poisoned" and i == 2:
                steps["action"][3, 1] = np.nan
            instruction = ["open the drawer", "close the drawer"][i % 2]
            writer.add(steps, suite="goal", task_id=i % 2, instruction=instruction, seed=i, success=True)
        writer.close(collected=6, kept=6, failed=0)
    return root


def _strict_json_lines(path: Path) -> list:
    """The JSON values of each line of `path`; a bare NaN or Infinity (not JSON) fails the test."""
    def bare(name):
        raise AssertionError(f"{path.name} holds a bare {name}")

    if not path.exists():
        return []
    return [json.loads(line, parse_constant=bare) for line in path.read_text().splitlines() if line.strip()]


def _steps_saved(manager_dir: Path) -> list[str]:
    """Every entry of an Orbax manager's folder: saved steps and unfinished ones alike."""
    return sorted(os.listdir(manager_dir)) if manager_dir.is_dir() else []


def _aligner_argv(towers: Path, pairs: Path, out: Path, lr: str, steps: int) -> list:
    return ["-q", "train", "aligner", "--data", f"jsonl:{pairs / 'pairs.jsonl'}", "--dinov2", towers / "dino",
            "--clip", towers / "clip", "--out", out, "--image-size", "56", "--steps", str(steps),
            "--batch-size", "4", "--lr", lr, "--set", f"cache_dir={pairs / 'cache'}", "--set", "log_every=2",
            "--set", "eval_every=2", "--set", "save_every=2", "--set", "val_fraction=0.25", "--set",
            "workers=1", "--set", "extract_batch=8"]


# (--lr, --steps, the error): 1e30 makes the weights huge after one Adam step, so the next loss is NaN (or,
# with one step, the validation loss, from finite weights); 1e39 is finite as a flag but inf in float32, so
# the weights are NaN after the first step while its loss is still finite
ALIGNER_DIVERGENCES = {
    "loss": ("1e30", 4, "the loss is not finite (NaN or inf) at step 2"),
    "weights": ("1e39", 1, "the weights are not finite after step 1"),
    "validation": ("1e30", 1, "the validation loss is not finite (NaN or inf) at step 1"),
}


@pytest.mark.parametrize("case", list(ALIGNER_DIVERGENCES))
def test_train_aligner_stops_on_divergence_and_writes_no_nan(case, towers, image_pairs, tmp_path, capsys):
    lr, steps, message = ALIGNER_DIVERGENCES[case]
    out, report = tmp_path / "run", tmp_path / "report.json"
    rc, _, err = run_cli([*_aligner_argv(towers, image_pairs, out, lr, steps), "--json", report], capsys)
    assert_one_line_error(rc, err, "train", message)
    assert "lower --lr" in err
    # nothing of the diverged steps saved: no train state, no best φ, no aligner, no report
    assert _steps_saved(out / "checkpoints") == [] and _steps_saved(out / "best") == []
    for name in ("aligner", "aligner_best", "report.json"):
        assert not (out / name).exists(), name
    assert not report.exists()
    lines = _strict_json_lines(out / "metrics.jsonl")
    assert all(np.isfinite(v) for line in lines for v in line.values() if isinstance(v, float))


def _policy_argv(towers: Path, demos: Path, out: Path, *flags) -> list:
    return ["-q", "train", "policy", "--demos", demos, "--encoder", "state", "--clip", towers / "clip",
            "--out", out, "--batch-size", "8", "--horizon", "2", "--width", "16", "--mlp-dim", "16", *flags]


# (demonstrations, flags, the error): a NaN action makes the normalisation and so the first loss NaN; --lr
# 1e39 (inf in float32) makes the weights NaN after step 1, caught before its save; --lr 1e30 gives finite
# weights whose validation loss (evaluated every step) overflows at step 2, before the save of step 2
POLICY_DIVERGENCES = {
    "loss": ("poisoned", ["--steps", "4", "--save-every", "2", "--val-fraction", "0"],
             "the loss is not finite (NaN or inf) at step 1"),
    "weights": ("demos", ["--steps", "4", "--save-every", "1", "--val-fraction", "0", "--lr", "1e39"],
                "train policy at step 1: param "),
    "validation": ("demos", ["--steps", "6", "--save-every", "2", "--val-fraction", "0.34", "--lr", "1e30"],
                   "the validation loss is not finite (NaN or inf) at step 2"),
}


@pytest.mark.parametrize("case", list(POLICY_DIVERGENCES))
def test_train_policy_stops_on_divergence_and_writes_no_nan(case, towers, state_demos, tmp_path, capsys):
    demos, flags, message = POLICY_DIVERGENCES[case]
    out, report = tmp_path / "run", tmp_path / "report.json"
    rc, _, err = run_cli([*_policy_argv(towers, state_demos / demos, out, *flags), "--json", report], capsys)
    assert_one_line_error(rc, err, "train", message)
    assert _steps_saved(out / "state") == []  # no train state of a diverged step
    assert not (out / "policy").exists() and not (out / "policy_best").exists() and not report.exists()
    losses = _strict_json_lines(out / "losses.jsonl")
    assert all(np.isfinite(r["loss"]) for r in losses)
    lines = _strict_json_lines(out / "metrics.jsonl")
    assert all(np.isfinite(v) for line in lines for k, v in line.items() if k != "step")
    if case == "validation":  # the finite validation loss of step 1 is kept, and the losses before step 2
        assert [r["step"] for r in lines] == [1] and [r["step"] for r in losses] == [0, 1]


def test_train_policy_resume_with_a_deleted_train_state_file(towers, state_demos, tmp_path, capsys):
    """--resume on a train state missing a file: the previous complete step is resumed with a warning and
    gives the losses and policy of the run that was never damaged; with no complete step left, one line
    naming the step and the file, and the train states untouched."""
    import jax

    out, report = tmp_path / "run", tmp_path / "report.json"
    argv = [*_policy_argv(towers, state_demos / "demos", out, "--steps", "4", "--save-every", "2",
                          "--val-fraction", "0"), "--json", report]
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    first = [r["loss"] for r in _strict_json_lines(out / "losses.jsonl")]
    weights = load_checkpoint(out / "policy")[0]
    assert _steps_saved(out / "state") == ["2", "4"]
    victim = _largest_file(out / "state" / "4")
    victim.unlink()
    rc, _, err = run_cli([*argv, "--resume"], capsys)
    assert rc == 0, err
    assert "sedino train: warning: the train state at step 4 is damaged" in err
    assert f"{victim} is missing" in err and "resumed from step 2" in err
    assert json.loads(report.read_text())["start_step"] == 2
    again = _strict_json_lines(out / "losses.jsonl")
    assert [r["step"] for r in again] == [0, 1, 2, 3]  # steps 2 and 3 trained again, once each
    np.testing.assert_allclose([r["loss"] for r in again], first, rtol=1e-6)
    resumed = load_checkpoint(out / "policy")[0]
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(weights), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    # every step damaged: one line naming the latest step and its missing file
    victims = [_largest_file(out / "state" / s) for s in ("4", "2")]
    for path in victims:
        path.unlink()
    before = snapshot(out / "state")
    rc, _, err = run_cli([*argv, "--resume"], capsys)
    assert_one_line_error(rc, err, "train", f"the train state at step 4 is damaged ({victims[0]} is missing)")
    assert "no earlier step is complete" in err
    assert snapshot(out / "state") == before


def test_train_aligner_resume_with_a_deleted_train_state_file(towers, image_pairs, tmp_path, capsys):
    """The same through `sedino train aligner --resume`: step 4 missing a file, step 2 is resumed with a
    warning, and the losses and φ are those of the run that was never damaged."""
    import jax

    out, report = tmp_path / "run", tmp_path / "report.json"
    argv = [*_aligner_argv(towers, image_pairs, out, "1e-3", 4), "--set", "val_fraction=0", "--json", report]
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    first, phi = _strict_json_lines(out / "metrics.jsonl"), load_checkpoint(out / "aligner")[0]
    assert [r["step"] for r in first] == [2, 4] and _steps_saved(out / "checkpoints") == ["2", "4"]
    victim = _largest_file(out / "checkpoints" / "4")
    victim.unlink()
    rc, _, err = run_cli([*argv, "--resume"], capsys)
    assert rc == 0, err
    assert "the train state at step 4 is damaged" in err and f"{victim} is missing" in err
    assert "resumed from step 2" in err and json.loads(report.read_text())["steps"] == 4
    again = _strict_json_lines(out / "metrics.jsonl")
    assert [r["step"] for r in again] == [2, 4]
    np.testing.assert_allclose([r["loss"] for r in again], [r["loss"] for r in first], rtol=1e-6)
    for a, b in zip(jax.tree.leaves(load_checkpoint(out / "aligner")[0]), jax.tree.leaves(phi), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_a_run_without_an_owner_marker_is_refused_with_the_command_that_adopts_it(towers, state_demos,
                                                                                  tmp_path, capsys):
    """A run folder holding train states but no marker (an older sedino-jax's, or copied without its hidden
    files): both trainers refuse it, with or without --resume, naming the steps and the exact command that
    marks it; nothing in it changes. Run, that command makes --resume continue it."""
    import shlex
    import shutil

    from train.train_state import STATE_MANIFEST

    aligner_run = tmp_path / "aligner-run"
    _state_manager(aligner_run / "checkpoints")
    for step in (10, 20):  # an older sedino-jax sealed nothing
        (aligner_run / "checkpoints" / str(step) / STATE_MANIFEST).unlink()
    (aligner_run / "metrics.jsonl").write_text('{"step": 10, "loss": 1.0}\n')
    before = snapshot(aligner_run)
    for extra in ([], ["--resume"]):
        rc, _, err = run_cli(["train", "aligner", "--data", tmp_path / "none.jsonl", "--out", aligner_run,
                              "--dinov2", towers / "dino", "--clip", towers / "clip", *extra], capsys)
        assert_one_line_error(rc, err, "train", f"holds train states (steps 10, 20 in "
                              f"{aligner_run / 'checkpoints'}) but no {OWNER_FILE} marker")
        assert "adopt_run" in err and "from step 0" in err  # no manifest: --resume will start again
        assert snapshot(aligner_run) == before
    # a user's folder that merely has a numbered folder where train states go: the plain refusal
    user = _user_folder(tmp_path / "user", "state")
    (user / "state" / "5").mkdir()
    rc, _, err = run_cli(_policy_argv(towers, state_demos / "demos", user), capsys)
    assert_one_line_error(rc, err, "train", "it has no .sedino-owner.json marker, so it is not a folder")
    # a policy run whose marker was lost (copied without its hidden files)
    run = tmp_path / "policy-run"
    argv = _policy_argv(towers, state_demos / "demos", run, "--steps", "2", "--save-every", "2",
                        "--val-fraction", "0")
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns(".*"))
    assert not (copy / OWNER_FILE).exists()
    argv = [a if a != run else copy for a in argv]
    before = snapshot(copy)
    rc, _, err = run_cli([*argv, "--resume"], capsys)
    assert_one_line_error(rc, err, "train", f"holds train states (steps 2 in {copy / 'state'})")
    assert "from step 0" not in err  # these carry their manifests: --resume will continue them
    assert snapshot(copy) == before
    command = err.split("mark it with: ", 1)[1].split(" and pass --resume again", 1)[0]
    subprocess.run(shlex.split(command), check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert read_owner(copy)["kind"] == "train-policy" and read_owner(copy / "policy")["kind"] == "checkpoint"
    rc, _, err = run_cli([*argv, "--resume", "--json", tmp_path / "r.json"], capsys)
    assert rc == 0, err
    assert json.loads((tmp_path / "r.json").read_text())["start_step"] == 2  # continued, not started again
    from train.train_state import adopt_run

    with pytest.raises(OutputError, match="is a 'train-policy' output"):  # another trainer's run: refused
        adopt_run(copy, "train-aligner")


# ------------------------------------------------------------------------------------------ checks first
def _late_case(name: str, tmp: Path, towers: Path) -> tuple[list[str], str, str]:
    """(argv, the command's name, expected message) of a flag that must be refused before any work."""
    weights = ["--dinov2", towers / "dino", "--clip", towers / "clip"]
    aligner = ["train", "aligner", "--data", tmp / "none.jsonl", "--out", tmp / "run", *weights]
    policy = ["train", "policy", "--demos", tmp / "none", "--encoder", "state", "--out", tmp / "run",
              *weights]
    seg = ["eval", "seg", "--dataset", "sim", "--method", "maskclip", *weights]
    read_only = tmp / "ro"
    read_only.mkdir(exist_ok=True)
    read_only.chmod(0o555)
    cases = {
        "aligner-lr-inf": (aligner + ["--lr", "inf"], "lr inf"),
        "aligner-lr-negative": (aligner + ["--lr", "-1"], "lr -1"),
        "aligner-warmup-negative": (aligner + ["--set", "warmup_steps=-5"], "warmup_steps -5"),
        "aligner-json-missing-folder": (aligner + ["--json", tmp / "missing" / "deeper" / "r.json"],
                                        "--json"),
        "aligner-json-a-directory": (aligner + ["--json", tmp], "is a directory"),
        "policy-lr-inf": (policy + ["--lr", "inf"], "--lr must be a finite number > 0"),
        "policy-horizon-0": (policy + ["--horizon", "0"], "--horizon >= 1"),
        "policy-json-a-directory": (policy + ["--json", tmp], "is a directory"),
        "seg-stride-0": (seg + ["--slide", "--stride", "0"], "--stride must be at least 1"),
        "seg-background-nan": (seg + ["--background", "nan"], "--background must be a finite number"),
        "rollout-video-proc": (["env", "rollout", "--suite", "spatial", "--video", "/proc/x.gif"],
                               "/proc/x.gif"),
        "eval-policy-plots-read-only": (["eval", "policy", "--suite", "spatial", "--policy", "expert",
                                         "--plots", read_only / "plots"], "not writable"),
    }
    argv, match = cases[name]
    return argv, argv[0], match


LATE_CASES = ["aligner-lr-inf", "aligner-lr-negative", "aligner-warmup-negative",
              "aligner-json-missing-folder", "aligner-json-a-directory", "policy-lr-inf", "policy-horizon-0",
              "policy-json-a-directory",
              "seg-stride-0", "seg-background-nan", "rollout-video-proc", "eval-policy-plots-read-only"]


@pytest.mark.parametrize("case", LATE_CASES)
def test_bad_flags_and_unwritable_outputs_fail_before_any_work(case, towers, tmp_path, capsys, monkeypatch):
    if case == "eval-policy-plots-read-only" and os.geteuid() == 0:
        pytest.skip("root writes into a 0555 folder")
    if case == "aligner-json-missing-folder":
        (tmp_path / "missing").write_text("a file where a folder is expected")
    import train.run

    def no_work(*args, **kwargs):  # reached only when the checks let a bad flag through
        raise AssertionError("the work started before the flags were checked")

    monkeypatch.setattr(train.run, "_load_splits", no_work)
    argv, command, match = _late_case(case, tmp_path, towers)
    rc, _, err = run_cli(argv, capsys)
    assert_one_line_error(rc, err, command, match)
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_corrupt_demonstrations_name_the_file(tmp_path):
    from sedino_jax.policies.data import DemoDataset, EpisodeWriter

    writer = EpisodeWriter(tmp_path / "d", [], 0, 0.05, shard_steps=4)
    for i in range(3):
        writer.add({"proprio": np.zeros((3, 2), np.float32), "action": np.zeros((3, 2), np.float32)},
                   suite="goal", task_id=0, instruction="open it", success=True, seed=i)
    writer.close()
    shard = tmp_path / "d" / "episodes-00000.npz"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(SedinoError, match="episodes-00000.npz is corrupt or truncated"):
        DemoDataset(tmp_path / "d").arrays("action")
    shard.unlink()
    with pytest.raises(SedinoError, match="episodes-00000.npz is missing"):
        DemoDataset(tmp_path / "d").arrays("action")
    (tmp_path / "d" / "index.json").write_bytes(b'{"format": 1, "episodes": [')
    with pytest.raises(SedinoError, match="index.json is corrupt"):
        DemoDataset(tmp_path / "d")


# ------------------------------------------------------------------------------------------ bounded decode
def _giant_png(path: Path, width: int, height: int) -> Path:
    """An RGB PNG of width x height written by hand, streamed (a few MB on disk: one gradient row repeated
    compresses well), so the test itself never holds the pixels."""
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    packer = zlib.compressobj(1)
    row = b"\x00" + (np.arange(width, dtype=np.uint8)[:, None].repeat(3, 1)).tobytes()  # filter 0 + RGB
    body = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", body)
                     + chunk(b"IEND", b""))
    return path


_PEAK = """
import resource, subprocess, sys
rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
print(rc.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, repr(rc.stderr[-500:]))
"""


@pytest.mark.slow
def test_a_giant_png_is_decoded_at_the_size_asked_for(towers, tmp_path):
    big = _giant_png(tmp_path / "big.png", 15000, 10000)
    assert big.stat().st_size < 20e6
    command = [sys.executable, "-m", "sedino_jax.cli", "encode", big, "--instruction", "pick up the cat",
               "--size", "112", "--out", tmp_path / "o", "--dinov2", towers / "dino", "--clip",
               towers / "clip", "--aligner", towers / "phi"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-c", _PEAK, *map(str, command)], capture_output=True,
                            text=True, env=env, timeout=600)
    rc, peak_kb, stderr = result.stdout.split(" ", 2)
    assert rc == "0", stderr
    assert int(peak_kb) < 1_000_000, f"peak memory {int(peak_kb) / 1e6:.2f} GB"  # ru_maxrss is in KB
    # the limit: refused from the header, before decoding
    result = subprocess.run([sys.executable, "-c", _PEAK, *map(str, command), "--max-pixels", "100000000"],
                            capture_output=True, text=True, env=env, timeout=600)
    rc, peak_kb, stderr = result.stdout.split(" ", 2)
    assert rc == "2" and "15000x10000 = 150,000,000 pixels, more than --max-pixels 100,000,000" in stderr
    assert int(peak_kb) < 1_000_000


def test_decoding_at_a_reduced_scale_matches_the_full_decode(tmp_path):
    from sedino_jax.encoder.segmentation import load_image

    rng = np.random.default_rng(0)
    blocks = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    pixels = np.repeat(np.repeat(blocks, 8, 0), 8, 1)  # (240, 320, 3): blocks of 8 x 8
    Image.fromarray(pixels).save(tmp_path / "a.png")
    full = load_image(tmp_path / "a.png")
    np.testing.assert_array_equal(full, pixels)
    small = load_image(tmp_path / "a.png", need=28)  # short side 240 // (2 * 28) = 4: reduced by 4
    assert small.shape == (60, 80, 3)
    np.testing.assert_array_equal(small, pixels[::4, ::4])  # blocks of 8: a box filter of 4 keeps them
    Image.fromarray(pixels).save(tmp_path / "a.jpg", quality=95)
    jpeg = load_image(tmp_path / "a.jpg", need=28)
    assert min(jpeg.shape[:2]) >= 56 and jpeg.shape[0] < 240  # DCT-scaled: never below 2 x need
    with pytest.raises(ImageError, match="320x240 = 76,800 pixels, more than --max-pixels 1,000"):
        load_image(tmp_path / "a.png", max_pixels=1000)


def test_strict_refuses_a_checkpoint_without_a_manifest(towers, tmp_path, capsys):
    import shutil

    phi = tmp_path / "phi"
    shutil.copytree(towers / "phi", phi)
    (phi / MANIFEST_FILE).unlink()
    Image.fromarray(np.zeros((56, 56, 3), np.uint8)).save(tmp_path / "cat.png")
    argv = ["encode", tmp_path / "cat.png", "--instruction", "pick up the cat", "--size", "56", "--out",
            tmp_path / "o", "--dinov2", towers / "dino", "--clip", towers / "clip", "--aligner", phi]
    rc, _, err = run_cli([*argv, "--strict"], capsys)
    assert_one_line_error(rc, err, "encode", "refused under --strict")
    rc, _, err = run_cli(argv, capsys)  # without it: a warning naming what was not verified
    assert rc == 0 and "no manifest.json" in err and "not verified" in err


def test_eval_seg_never_writes_predictions_into_a_users_folder(tmp_path, capsys):
    """--save-predictions / --panels into a non-empty folder sedino-jax did not make is refused before any
    work (no towers are even loaded here), and nothing in it changes; a new folder is claimed and reusable."""
    user = tmp_path / "photos"
    user.mkdir()
    (user / "000001.png").write_bytes(b"the user's")
    for flag in ("--save-predictions", "--panels"):
        rc = sedino_main(["eval", "seg", "--dataset", "sim", flag, str(user)])
        assert rc == 2 and "no .sedino-owner.json marker" in capsys.readouterr().err
    assert sorted(os.listdir(user)) == ["000001.png"] and (user / "000001.png").read_bytes() == b"the user's"
    ours = tmp_path / "pred"
    claim_output_dir(ours, "eval-seg", resume=True)
    (ours / "a.png").write_bytes(b"x")
    claim_output_dir(ours, "eval-seg", resume=True)  # a second evaluation writes into its own folder again
    assert (ours / "a.png").read_bytes() == b"x"
