"""Bicubic position-embedding resampling vs torch.nn.functional.interpolate, preprocessing vs the HF
DINOv2 image processor, variants and config round-trips."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers.dinov2 import Dinov2Config
from sedino_jax.towers.layers import resize_bicubic
from sedino_jax.towers.preprocessing import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    preprocess,
    preprocess_to_patch_multiple,
)

# a 37×37 grid (518 / 14, the released models) to square and non-square grids, up and down
SIZES = [(16, 16), (32, 32), (37, 37), (17, 23), (22, 14), (40, 50), (5, 7), (13, 42), (74, 30), (1, 1)]


@pytest.fixture(scope="module")
def grid() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(37, 37, 8)).astype(np.float32)  # (M, M, D)


def _torch_resize(grid: np.ndarray, **kwargs) -> np.ndarray:
    x = torch.from_numpy(grid).permute(2, 0, 1)[None]  # (1, D, M, M)
    return F.interpolate(x, mode="bicubic", align_corners=False, **kwargs)[0].permute(1, 2, 0).numpy()


def _rel(a, b) -> float:
    return float(np.abs(np.asarray(a) - b).max() / np.abs(b).max())


@pytest.mark.parametrize("antialias", [False, True])
def test_bicubic_size_matches_torch(grid, antialias):
    for size in SIZES:
        expected = _torch_resize(grid, size=size, antialias=antialias)
        got = resize_bicubic(grid, size, antialias=antialias)
        assert got.shape == expected.shape
        assert _rel(got, expected) < 1e-6, (size, antialias)


@pytest.mark.parametrize("antialias", [False, True])
def test_bicubic_scale_factor_matches_torch(grid, antialias):
    """facebookresearch's (n + 0.1) / M scale factors: same output size as size=n, different numbers."""
    for size in SIZES:
        if antialias and 37 in size:
            continue  # PyTorch's CPU antialias kernel skips an axis whose size does not change; no rule
            # combines antialias with a scale factor, so that corner is never used
        scale = ((size[0] + 0.1) / 37, (size[1] + 0.1) / 37)
        expected = _torch_resize(grid, scale_factor=scale, antialias=antialias)
        assert expected.shape[:2] == size
        got = resize_bicubic(grid, size, scale_factor=scale, antialias=antialias)
        assert _rel(got, expected) < 1e-6, (size, antialias)
        if size != (37, 37):  # the rules really differ, so the config must keep the right one
            assert _rel(resize_bicubic(grid, size, antialias=antialias), expected) > 1e-4


def test_bicubic_antialias_differs_from_plain(grid):
    assert _rel(resize_bicubic(grid, (22, 14), antialias=True), _torch_resize(grid, size=(22, 14))) > 1e-3


@pytest.mark.parametrize("shortest_edge,crop", [(256, 224), (448, 448), (300, (224, 308))])
def test_preprocess_matches_hf_processor(photos, shortest_edge, crop):
    from transformers.models.bit.image_processing_pil_bit import BitImageProcessorPil

    crop_hw = (crop, crop) if isinstance(crop, int) else crop
    processor = BitImageProcessorPil(
        size={"shortest_edge": shortest_edge},
        crop_size={"height": crop_hw[0], "width": crop_hw[1]},
        resample=3,
        image_mean=list(IMAGENET_MEAN),
        image_std=list(IMAGENET_STD),
    )
    images = [*photos.values(), np.ascontiguousarray(photos["coffee"].transpose(1, 0, 2))]  # + a portrait
    expected = np.stack(
        [processor(img, return_tensors="np")["pixel_values"][0].transpose(1, 2, 0) for img in images]
    )
    got = preprocess(images, shortest_edge=shortest_edge, crop_size=crop)
    assert got.shape == (len(images), *crop_hw, 3) and got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)
    # PIL images and a uint8 batch give the same arrays
    np.testing.assert_array_equal(
        preprocess(Image.fromarray(images[0]), shortest_edge=shortest_edge, crop_size=crop)[0], expected[0]
    )


def test_preprocess_to_patch_multiple(photos):
    out = preprocess_to_patch_multiple(photos["chelsea"], shortest_edge=448)  # 300×451 -> 448×673 -> 448×672
    assert out.shape == (1, 448, 672, 3)
    out = preprocess_to_patch_multiple(photos["voc"])  # 375×500 -> 378×504
    assert out.shape == (1, 378, 504, 3)
    expected = np.asarray(Image.fromarray(photos["voc"]).resize((504, 378), Image.Resampling.BICUBIC))
    expected = ((expected / 255.0).astype(np.float32) - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)
    np.testing.assert_allclose(out[0], expected, atol=1e-6)


def test_preprocess_rejects_bad_images():
    with pytest.raises(ImageError, match="uint8"):
        preprocess(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(ImageError, match=r"\(H, W, 3\)"):
        preprocess(np.zeros((32, 32, 5), np.uint8))


def test_variants_and_config_round_trip():
    g = Dinov2Config.from_variant("g/14")
    assert (g.hidden_size, g.num_layers, g.num_heads, g.mlp_dim, g.ffn) == (1536, 40, 24, 4096, "swiglu")
    s = Dinov2Config.from_variant("S/14")
    assert (s.hidden_size, s.num_layers, s.num_heads, s.mlp_dim) == (384, 12, 6, 1536)
    large = Dinov2Config.from_variant("L/14", registers=4)
    assert (large.hidden_size, large.num_layers, large.num_heads, large.num_register_tokens) == (
        1024,
        24,
        16,
        4,
    )
    assert large.interpolate_antialias and large.origin == "hf-registers"
    b = Dinov2Config.from_variant("B/14", origin="facebookresearch")
    assert (b.hidden_size, b.num_heads, b.interpolate_offset, b.interpolate_antialias) == (
        768,
        12,
        0.1,
        False,
    )
    assert Dinov2Config.from_json(b.to_json()) == b
    with pytest.raises(SedinoError, match="B/14"):
        Dinov2Config.from_variant("H/14")
    with pytest.raises(SedinoError, match="unknown DINOv2 config fields"):
        Dinov2Config.from_dict({**b.to_dict(), "bogus": 1})


def test_variant_names_are_decoded_once_for_both_towers():
    from sedino_jax.towers.clip import ClipConfig
    from sedino_jax.towers.variants import decode_variant

    assert Dinov2Config.from_variant("ViT-B/14") == Dinov2Config.from_variant("B/14")
    assert Dinov2Config.from_variant("G/14") == Dinov2Config.from_variant("g/14")
    assert ClipConfig.from_variant("ViT-B/16") == ClipConfig.from_variant("B/16")
    l336 = ClipConfig.from_variant("ViT-L/14-336").vision
    assert (l336.image_size, l336.patch_size, l336.width) == (336, 14, 1024)
    assert tuple(decode_variant("ViT-L/14-336", family="x", sizes=("L",), resolutions=True)) == ("L", 14, 336)
    for bad in ("B/16", "L/14-336", "B14", "", "ViT-/14"):
        with pytest.raises(SedinoError, match="unknown DINOv2 variant"):
            Dinov2Config.from_variant(bad)
    with pytest.raises(SedinoError, match="needs a patch size"):
        ClipConfig.from_variant("B")


def _tiny_dinov2(seed: int = 0):
    """A 2-block DINOv2 with random (non-zero) biases, so folding them away is exercised."""
    import jax

    from sedino_jax.towers.dinov2 import Dinov2Model

    config = Dinov2Config(hidden_size=64, num_layers=2, num_heads=4, mlp_dim=128, pos_grid=4,
                          num_register_tokens=4, origin="hf-registers", interpolate_antialias=True)
    model = Dinov2Model.random(config, seed=seed)
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map_with_path(
        lambda path, a: a + 0.1 * rng.standard_normal(a.shape).astype(np.float32)
        if getattr(path[-1], "key", None) == "bias" else a,
        jax.tree.map(np.asarray, model.params),
    )
    return config, params


def test_split_qkv_applies_to_the_last_block_with_its_logits():
    """split_qkv reaches the last block too; its logits keep k's bias, checked against numpy from the
    hidden state before that block."""
    import jax

    from sedino_jax.towers.dinov2 import Dinov2Model

    config, params = _tiny_dinov2()
    images = np.random.default_rng(1).standard_normal((2, 56, 56, 3)).astype(np.float32)
    split = Dinov2Model(config, params, split_qkv=True)
    plain = Dinov2Model(config, params)
    with jax.default_matmul_precision("highest"):
        out = split(images, hidden_layers=(1,))
        ref = plain(images)
    x = np.asarray(out.hidden_states[1], np.float64)  # (B, T, D) input of the last block
    last = jax.tree.map(lambda a: np.asarray(a[-1], np.float64), params["blocks"])
    h = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + config.layer_norm_eps)
    h = h * last["norm1"]["scale"] + last["norm1"]["bias"]
    qkv = (h @ last["attn"]["qkv"]["kernel"] + last["attn"]["qkv"]["bias"]).reshape(2, -1, 3, 4, 16)
    logits = np.einsum("bqhd,bkhd->bhqk", qkv[:, :, 0], qkv[:, :, 1]) / np.sqrt(16)
    assert _rel(out.attn_logits, logits) < 1e-5
    assert _rel(out.patch_tokens, np.asarray(ref.patch_tokens)) < 1e-5
    assert _rel(out.attn_logits, np.asarray(ref.attn_logits)) < 1e-5
    # b_k shifts each query's row of logits by q·b_k: dropping it, as the inner blocks do, would show
    k_bias = last["attn"]["qkv"]["bias"].reshape(3, 4, 16)[1]  # (H, Dh)
    shift = np.einsum("bqhd,hd->bhq", qkv[:, :, 0], k_bias)[..., None] / np.sqrt(16)
    assert _rel(out.attn_logits, logits - shift) > 1e-2


def test_compute_presets(tmp_path):
    import sedino_jax
    from sedino_jax.checkpoint import save_checkpoint
    from sedino_jax.towers.dinov2 import PRESETS, Dinov2Compute

    assert set(PRESETS) == {"default", "throughput"}
    fast = Dinov2Compute.preset("throughput")
    assert (fast.dtype, fast.residual_dtype, fast.split_qkv) == (jnp.bfloat16, jnp.bfloat16, True)
    assert Dinov2Compute.preset() == Dinov2Compute()
    with pytest.raises(SedinoError, match="expected one of default, throughput"):
        Dinov2Compute.preset("fastest")
    with pytest.raises(SedinoError, match="unknown DINOv2 compute options"):
        Dinov2Compute.preset("default", splitqkv=True)

    config, params = _tiny_dinov2()
    save_checkpoint(tmp_path / "dino", params, config.to_dict())
    model = sedino_jax.load_dinov2(tmp_path / "dino", preset="throughput")
    assert model.compute == fast and model.module.compute == fast
    assert model.params["blocks"]["attn"]["qkv"]["kernel"].dtype == jnp.bfloat16
    # explicit options win over the preset's fields
    mixed = sedino_jax.load_dinov2(tmp_path / "dino", preset="throughput", split_qkv=False,
                                   dtype=jnp.float32)
    assert (mixed.compute.dtype, mixed.compute.residual_dtype, mixed.compute.split_qkv) == (
        jnp.float32, jnp.bfloat16, False)
    images = np.random.default_rng(2).standard_normal((1, 56, 56, 3)).astype(np.float32)
    reference = np.asarray(sedino_jax.load_dinov2(tmp_path / "dino")(images).patch_tokens)
    assert _rel(model(images).patch_tokens, reference) < 3e-2  # bf16 matmuls and residual stream
    with pytest.raises(SedinoError, match="expected one of default, throughput"):
        sedino_jax.load_dinov2(tmp_path / "dino", preset="turbo")
