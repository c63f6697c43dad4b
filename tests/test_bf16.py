"""bfloat16: the structure of the lowered DINOv2 program (LayerNorm and softmax reduce in float32), and
measured error bounds for CLIP's image tower, the SeDINO encoder, the segmenter and the CLIs' `--bf16`.

Bounds are about twice the error measured on the CPU (written next to each), so a real loss of precision
(a reduction in bf16, a cast in the wrong place) fails them while bf16 rounding passes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from tiny_towers import hf_towers

import sedino_jax
from sedino_jax.cli import main as sedino_main
from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

BF16 = jnp.bfloat16
SIZE = 56


# --------------------------------------------------------------------------------- the lowered program
def _eqns(jaxpr):
    """Every equation of a jaxpr, recursing into sub-jaxprs (pjit, custom_jvp, scan, cond, ...)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, list | tuple) else (value,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    yield from _eqns(inner if hasattr(inner, "eqns") else inner.jaxpr)
                elif hasattr(sub, "eqns"):
                    yield from _eqns(sub)


def _reduces_last_axis(eqn) -> bool:
    aval = eqn.invars[0].aval
    return tuple(int(a) for a in eqn.params["axes"]) == (aval.ndim - 1,)


LAYERS, WIDTH, REGISTERS, GRID = 2, 64, 4, 2


@pytest.fixture(scope="module")
def tiny_dinov2() -> Dinov2Model:
    config = Dinov2Config.from_variant("S/14", registers=REGISTERS, hidden_size=WIDTH, num_layers=LAYERS,
                                       num_heads=2, mlp_dim=128)
    return Dinov2Model.random(config)


@pytest.mark.parametrize("options", [
    dict(),
    dict(residual_dtype=BF16),  # the residual stream in bf16: LayerNorm must upcast it itself
    dict(residual_dtype=BF16, split_qkv=True),
    dict(scan_layers=True),
])
def test_dinov2_bf16_program_reduces_layernorm_and_softmax_in_float32(tiny_dinov2, options):
    layers, width, registers, grid = LAYERS, WIDTH, REGISTERS, GRID
    model = Dinov2Model(tiny_dinov2.config, tiny_dinov2.params, dtype=BF16, **options)
    images = jnp.zeros((1, 14 * grid, 14 * grid, 3), jnp.float32)
    jaxpr = jax.make_jaxpr(lambda p, x: model.module.apply({"params": p}, x))(model.params, images)
    eqns = list(_eqns(jaxpr.jaxpr))
    tokens = 1 + registers + grid * grid
    dtype = lambda e: e.invars[0].aval.dtype  # noqa: E731
    # the program really computes in bf16: the blocks' matmuls take bf16 operands
    bf16_dots = [e for e in eqns if e.primitive.name == "dot_general" and dtype(e) == BF16]
    assert len(bf16_dots) >= (4 if options.get("scan_layers") else 4 * layers)
    # LayerNorm: mean and variance are sums over the width, the variance of squared deviations
    norm_sums = [e for e in eqns if e.primitive.name == "reduce_sum" and _reduces_last_axis(e)
                 and e.invars[0].aval.shape[-1] == width]
    squares = [e for e in eqns if e.primitive.name in ("square", "integer_pow")
               and e.invars[0].aval.shape[-1:] == (width,)]
    norms = 2 + 1 if options.get("scan_layers") else 2 * layers + 1  # two per block and the final norm
    assert len(norm_sums) >= 2 * norms and len(squares) >= norms, (len(norm_sums), len(squares))
    assert {str(dtype(e)) for e in norm_sums + squares} == {"float32"}
    # softmax over keys: the max and the exponent sum over the last (token) axis
    soft_max = [e for e in eqns if e.primitive.name == "reduce_max" and _reduces_last_axis(e)
                and e.invars[0].aval.shape[-1] == tokens]
    exps = [e for e in eqns if e.primitive.name == "exp" and e.invars[0].aval.shape[-1:] == (tokens,)]
    assert len(soft_max) >= (1 if options.get("scan_layers") else layers) and len(exps) >= len(soft_max)
    assert {str(dtype(e)) for e in soft_max + exps} == {"float32"}


# ------------------------------------------------------------------------------------ random towers
@pytest.fixture(scope="module")
def hf_dirs(tmp_path_factory):
    """Tiny random transformers DINOv2-with-registers and CLIP, saved (the package converts them)."""
    root = tmp_path_factory.mktemp("bf16_towers")
    _, clip = hf_towers(root, width=64, image_size=SIZE, clip_text_layers=2, clip_vision_layers=2,
                        clip_patch=8, projection_dim=32, perturb=0.1, names=("dino", "clip"))
    from sedino_jax.encoder.aligner import Aligner

    Aligner.random(32, 64, act="tanh", seed=1).save(root / "phi")
    return root, clip


def _rel(got, expected) -> float:
    got, expected = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    return float(np.abs(got - expected).max() / np.abs(expected).max())


def test_clip_image_tower_bf16(hf_dirs, photos):
    root, hf = hf_dirs
    model = sedino_jax.load_clip(root / "clip", dtype=BF16)
    pixels = model.preprocess([photos["astronaut"], photos["coffee"], photos["voc"]])
    features = model.encode_image(pixels)
    assert features.dtype == jnp.float32
    with torch.no_grad():
        expected = hf.get_image_features(pixel_values=torch.from_numpy(
            np.ascontiguousarray(np.asarray(pixels).transpose(0, 3, 1, 2))))
    expected = getattr(expected, "pooler_output", expected).numpy()
    assert _rel(sedino_jax.load_clip(root / "clip").encode_image(pixels), expected) < 1e-5  # fp32 parity
    assert _rel(features, expected) < 1.3e-2  # measured 6.5e-3


@pytest.fixture(scope="module")
def encoders(hf_dirs):
    root, _ = hf_dirs
    from sedino_jax.encoder.encoder import SedinoEncoder

    def load(dtype):
        dino = sedino_jax.load_dinov2(root / "dino", dtype=dtype)
        clip = sedino_jax.load_clip(root / "clip", dtype=dtype)
        return SedinoEncoder(dino, clip, sedino_jax.load_aligner(root / "phi"), image_size=SIZE)

    return load(None), load(BF16)


def test_encoder_bf16(encoders, photos):
    fp32, bf16 = encoders
    assert bf16.dinov2.params["blocks"]["attn"]["qkv"]["kernel"].dtype == BF16
    images = [photos["astronaut"], photos["chelsea"]]
    instructions = ["put the cup on the plate and the cat in the basket", "pick up the rocket"]
    ref, out = fp32(images, instructions), bf16(images, instructions)
    assert out.features.dtype == jnp.float32
    assert ref.tags == out.tags
    valid = np.asarray(ref.head) >= 0
    # measured: head similarities 2.3e-3 and dense maps 3.7e-3 (absolute, cosines); the per-tag weights
    # 9.7e-3 and the merged features 1.2e-2 (relative)
    assert np.abs(out.similarities - ref.similarities)[valid].max() < 5e-3
    assert np.abs(out.dense_similarity - ref.dense_similarity)[valid].max() < 7.5e-3
    same = (np.asarray(out.head) == np.asarray(ref.head)) & valid
    assert same.sum() >= valid.sum() - 1  # a head may flip only on a near tie
    per_tag_ref, per_tag = np.asarray(ref.weights)[same], np.asarray(out.weights)[same]
    assert _rel(per_tag, per_tag_ref) < 2e-2
    if same.sum() == valid.sum():
        assert _rel(out.features, ref.features) < 2.5e-2


def test_segmenter_bf16(encoders, photos):
    from sedino_jax.encoder.segmentation import Segmenter

    fp32, bf16 = encoders
    image = np.ascontiguousarray(photos["voc"][100:220, 150:300])
    classes = "person;man,bottle,chair"
    options = dict(size=SIZE, slide=True, bg_clean=True, templates=["a photo of a {}."])
    ref = Segmenter(fp32, **options)(image, classes)
    out = Segmenter(bf16, **options)(image, classes)
    err = np.abs(out.scores - ref.scores).max()
    assert err < 1.3e-3, err  # sigmoid scores; measured 6.2e-4
    assert (out.labels == ref.labels).mean() > 0.98  # measured: all equal


@pytest.mark.parametrize("command", ["encode", "segment"])
def test_cli_bf16_flag_runs_the_towers_in_bf16(command, hf_dirs, photos, tmp_path, capsys, monkeypatch):
    """`--bf16` reaches both towers (their compute dtype and DINOv2's matmul weights), and the printed
    numbers stay close to the float32 run's."""
    from PIL import Image

    import sedino_jax.loading

    root, _ = hf_dirs
    Image.fromarray(photos["coffee"]).save(tmp_path / "coffee.png")
    loaded = []
    real = sedino_jax.loading.load_encoder

    def spy(*args, **kwargs):
        loaded.append(real(*args, **kwargs))
        return loaded[-1]

    monkeypatch.setattr(sedino_jax.loading, "load_encoder", spy)  # what the CLIs call
    towers = ["--dinov2", str(root / "dino"), "--clip", str(root / "clip"), "--aligner", str(root / "phi")]
    if command == "encode":
        argv = ["encode", str(tmp_path / "coffee.png"), "--instruction", "put the coffee cup on the saucer",
                "--size", str(SIZE), "--out", str(tmp_path / "enc")]
    else:
        argv = ["segment", str(tmp_path / "coffee.png"), "--classes", "cup;mug,saucer,table", "--size",
                str(SIZE), "--out", str(tmp_path / "seg")]
    outputs, labels = [], []
    for flag in ([], ["--bf16"]):
        assert sedino_main(argv + towers + flag) == 0
        outputs.append(capsys.readouterr().out)
        if command == "segment":
            labels.append(np.asarray(Image.open(tmp_path / "seg" / "coffee_labels.png")))
    fp32, bf16 = loaded
    assert bf16.dinov2.params["blocks"]["attn"]["qkv"]["kernel"].dtype == BF16
    assert fp32.dinov2.params["blocks"]["attn"]["qkv"]["kernel"].dtype == jnp.float32
    assert bf16.clip.dtype == BF16 and fp32.clip.dtype == jnp.float32
    if command == "encode":
        numbers = [np.array([float(s) for line in out.splitlines() if "head similarities" in line
                             for s in line.split(":")[1].split()]) for out in outputs]
        assert numbers[0].size > 0 and numbers[0].shape == numbers[1].shape
        assert np.abs(numbers[0] - numbers[1]).max() <= 6e-3  # 2.3e-3 measured above, + printing
    else:
        assert labels[0].shape == photos["coffee"].shape[:2]
        assert (labels[0] == labels[1]).mean() > 0.9
        assert "cup" in outputs[1] and "saucer" in outputs[1]
