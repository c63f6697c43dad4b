"""The SeDINO encoder end to end on small random towers, against the towers + a numpy transcription."""

from __future__ import annotations

import numpy as np
import pytest

from sedino_jax.encoder.aligner import Aligner
from sedino_jax.encoder.encoder import SedinoEncoder
from sedino_jax.errors import ImageError, SedinoError

SIZE = 56  # 4 × 4 patches of 14


@pytest.fixture(scope="module")
def towers():
    from sedino_jax.towers.clip import ClipConfig, ClipModel, ClipTextConfig, ClipVisionConfig, init_params
    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    dino_config = Dinov2Config(hidden_size=32, num_layers=2, num_heads=4, mlp_dim=64, num_register_tokens=4,
                               pos_grid=4, origin="hf-registers", interpolate_antialias=True)
    dinov2 = Dinov2Model.random(dino_config, seed=1)
    clip_config = ClipConfig(
        text=ClipTextConfig(width=32, mlp_dim=64, depth=1, num_heads=2),
        vision=ClipVisionConfig(image_size=32, patch_size=16, width=32, mlp_dim=64, depth=1, num_heads=2),
        projection_dim=16,
    )
    clip = ClipModel(clip_config, init_params(clip_config, 2))
    aligner = Aligner.random(16, 32, act="gelu", seed=3)
    return dinov2, clip, aligner


@pytest.fixture(scope="module")
def encoder(towers):
    return SedinoEncoder(*towers, image_size=SIZE, max_tags=4)


def _reference(towers, images, tags_per_image, threshold):
    """DINOv2 and CLIP called on their own, then the paper's equations in numpy."""
    dinov2, clip, aligner = towers
    out = dinov2(images)
    v_all = np.asarray(out.patch_tokens, np.float64)  # (B, h, w, D)
    logits_all = np.asarray(out.attn_logits)[:, :, 0, 1 + dinov2.config.num_register_tokens :]
    merged, heads = np.zeros_like(v_all), []
    for b, tags in enumerate(tags_per_image):
        v = v_all[b].reshape(-1, v_all.shape[-1])
        tau = np.asarray(aligner(np.asarray(clip.encode_text(tags))), np.float64)  # (T, D)
        attn = np.exp(logits_all[b] - logits_all[b].max(-1, keepdims=True))
        attn = attn / attn.sum(-1, keepdims=True)  # (H, P)
        e = attn @ v
        sims = (e / np.linalg.norm(e, axis=-1, keepdims=True)) @ (tau / np.linalg.norm(tau, axis=-1,
                                                                                          keepdims=True)).T
        row = []
        for j in range(len(tags)):
            order = np.argsort(-sims[:, j])
            confident = sims[order[0], j] - sims[order[1], j] >= threshold
            weight = v.shape[0] * attn[order[0]] if confident else np.ones(v.shape[0])
            merged[b] += (weight[:, None] * v).reshape(v_all.shape[1:])
            row.append(int(order[0]))
        heads.append(row)
    return merged, heads


def test_encoder_matches_towers_and_numpy(towers, encoder, photos):
    images = np.stack([photos["astronaut"][:300, :300], photos["voc"][:300, :300]])
    instructions = ["put the black bowl in the bottom drawer of the cabinet and close it", "open the drawer"]
    out = encoder(images, instructions, threshold=0.0)
    assert out.tags == [["black bowl", "bottom drawer", "cabinet"], ["drawer"]]
    assert out.features.shape == (2, 4, 4, 32)
    assert out.similarities.shape == (2, 4, 4) and out.dense_similarity.shape == (2, 4, 4, 4)
    from sedino_jax.towers.preprocessing import preprocess

    pixels = preprocess(images, shortest_edge=SIZE, crop_size=SIZE)
    ref_merged, ref_heads = _reference(towers, pixels, out.tags, 0.0)
    np.testing.assert_allclose(np.asarray(out.features), ref_merged, rtol=2e-4, atol=2e-4)
    assert out.head[0].tolist() == ref_heads[0] + [-1] and out.head[1].tolist() == ref_heads[1] + [-1] * 3


def test_tag_counts_share_one_compiled_program(encoder, photos):
    image = photos["coffee"][None]
    before = encoder._image_path._cache_size()
    for instruction in ["open the drawer", "put the cup on the plate", "put the cup and the fork in the box",
                        "pick up the red mug, the spoon, the fork and the knife"]:
        out = encoder(image, instruction)
        assert (out.head[0] >= 0).sum() == len(out.tags[0])
    assert encoder._image_path._cache_size() - before <= 1  # one program (batch 1) for every tag count


def test_padding_to_more_tags_changes_nothing(towers, photos):
    image = photos["chelsea"][None]
    small = SedinoEncoder(*towers, image_size=SIZE, max_tags=2)(image, "put the cat on the mat")
    large = SedinoEncoder(*towers, image_size=SIZE, max_tags=6)(image, "put the cat on the mat")
    np.testing.assert_allclose(np.asarray(small.features), np.asarray(large.features), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(small.head[:, :2], large.head[:, :2])


def test_text_tower_runs_once_per_tag(towers, photos):
    dinov2, clip, aligner = towers
    calls = []

    class CountingClip:
        config = clip.config

        def encode_text(self, texts):
            calls.append(list(texts))
            return clip.encode_text(texts)

    encoder = SedinoEncoder(dinov2, CountingClip(), aligner, image_size=SIZE)
    encoder(photos["coffee"][None], "put the cup on the plate")
    encoder(photos["coffee"][None], "put the plate on the cup")
    assert calls == [["cup", "plate"]]


def test_threshold_falls_back_to_plain_features(towers, encoder, photos):
    image = photos["astronaut"][None]
    out = encoder(image, "put the cup on the plate", threshold=5.0)  # cosine margins are < 2
    assert not out.confident.any()
    dinov2 = towers[0]
    from sedino_jax.towers.preprocessing import preprocess

    v = np.asarray(dinov2(preprocess(image, shortest_edge=SIZE, crop_size=SIZE)).patch_tokens)
    np.testing.assert_allclose(np.asarray(out.features), 2 * v, rtol=1e-5, atol=1e-5)


def test_bad_inputs(towers, encoder, photos):
    image = photos["coffee"][None]
    with pytest.raises(SedinoError, match="empty instruction"):
        encoder(image, "  ")
    with pytest.raises(SedinoError, match="one per image"):
        encoder(image, ["open the drawer", "close the drawer"])
    with pytest.raises(ImageError):
        encoder(np.zeros((1, 8, 8), np.uint8), "open the drawer")
    dinov2, clip, _ = towers
    with pytest.raises(SedinoError, match="aligner maps 16->48"):
        SedinoEncoder(dinov2, clip, Aligner.random(16, 48), image_size=SIZE)
    with pytest.raises(SedinoError, match="multiple of the patch"):
        SedinoEncoder(*towers, image_size=50)


@pytest.fixture(scope="module")
def checkpoints(towers, tmp_path_factory):
    from sedino_jax.checkpoint import save_checkpoint

    dinov2, clip, aligner = towers
    root = tmp_path_factory.mktemp("encoder_checkpoints")
    save_checkpoint(root / "dino", dinov2.params, dinov2.config.to_dict())
    # CLIP in the older layout, the model nested under "model": it must still load
    nested = {k: v for k, v in clip.config.to_dict().items() if k != "family"}
    save_checkpoint(root / "clip", clip.params, {"family": "clip", "model": nested, "source": "test"})
    aligner.save(root / "phi")
    return root


def test_load_with_a_preset_reaches_the_segmenter(towers, checkpoints, photos):
    import jax.numpy as jnp

    from sedino_jax.encoder.segmentation import Segmenter
    from sedino_jax.towers.dinov2 import PRESETS

    dinov2, clip, aligner = towers
    paths = (checkpoints / "dino", checkpoints / "clip", checkpoints / "phi")
    fast = SedinoEncoder.load(*paths, preset="throughput", image_size=SIZE, max_tags=4)
    assert fast.dinov2.compute == fast.dinov2.module.compute == PRESETS["throughput"]
    assert fast.clip.config == clip.config and fast.clip.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(fast.aligner.params["dense_0"]["kernel"]),
                                  np.asarray(aligner.params["dense_0"]["kernel"]))
    plain = SedinoEncoder(*towers, image_size=SIZE, max_tags=4)
    image = photos["astronaut"]
    ours, ref = (Segmenter(e, size=SIZE)(image, "person,wall").scores for e in (fast, plain))
    # the segmenter ran DINOv2 in bf16 (different numbers), close to the float32 one
    assert not np.array_equal(ours, ref) and np.abs(ours - ref).max() < 0.05


def test_load_takes_checkpoints_or_models_not_raw_sources(towers, checkpoints, tmp_path):
    dinov2, clip, aligner = towers
    encoder = SedinoEncoder.load(dinov2, checkpoints / "clip", aligner, image_size=SIZE)
    assert encoder.dinov2 is dinov2 and encoder.aligner is aligner
    (tmp_path / "hf").mkdir()
    with pytest.raises(SedinoError, match="not a converted dinov2 checkpoint.*load_encoder"):
        SedinoEncoder.load(tmp_path / "hf", checkpoints / "clip")
    with pytest.raises(SedinoError, match="holds a 'clip' model, expected 'dinov2'"):
        SedinoEncoder.load(checkpoints / "clip", checkpoints / "clip")


def test_cli_presets_are_the_models_presets():
    import argparse

    from sedino_jax.cli.encode import add_preset_argument
    from sedino_jax.towers.dinov2 import PRESETS

    parser = argparse.ArgumentParser()
    add_preset_argument(parser)
    assert parser._actions[-1].choices == tuple(PRESETS)


def test_templates_average_the_prompt_features_before_the_aligner(towers):
    """With `templates`, a tag's text feature is the mean of CLIP's features over the filled templates."""
    dinov2, clip, aligner = towers
    templates = ["a photo of a {}.", "a drawing of the {}.", "{}"]
    encoder = SedinoEncoder(dinov2, clip, aligner, image_size=SIZE, max_tags=4, templates=templates)
    tags = ["black bowl", "drawer"]
    got = encoder.tag_features(tags)
    expected = np.stack([np.asarray(clip.encode_text([t.format(tag) for t in templates]), np.float64).mean(0)
                         for tag in tags])
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    plain = SedinoEncoder(dinov2, clip, aligner, image_size=SIZE, max_tags=4).tag_features(tags)
    assert np.abs(plain - got).max() > 1e-3  # the templates change the features
