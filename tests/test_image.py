"""The on-device image path (`towers.image`) against independent references: PIL's `Image.resize` and the
host processor on real photos, torch's `F.interpolate`, transformers' `center_crop`, a hand normalisation."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from sedino_jax.errors import ImageError
from sedino_jax.towers import resampling
from sedino_jax.towers.image import (
    CLIP_MEAN,
    CLIP_STD,
    IMAGENET_MEAN,
    IMAGENET_STD,
    center_crop,
    normalize,
    preprocess,
    resize,
    resize_shortest_edge,
)
from sedino_jax.towers.preprocessing import preprocess as host_preprocess

# jitted: one compiled program per shape (op-by-op dispatch compiles every op for every new shape)
_resize = jax.jit(resize, static_argnums=(1, 2),
                  static_argnames=("antialias", "align_corners", "round_uint8"))
_preprocess = jax.jit(preprocess, static_argnames=("size", "crop", "mean", "std", "method", "round_uint8"))
PIL_METHODS = {"bicubic": Image.Resampling.BICUBIC, "bilinear": Image.Resampling.BILINEAR}
# (h, w) targets per photo: down (non-square, and by ~10x), one side unchanged (PIL skips that pass); the
# photos' top-left 100x150 corners are enlarged to 230x170
TARGETS = [(224, 300), (47, 43), (None, 100)]
UP = (230, 170)


def _pil_resize(photo: np.ndarray, hw: tuple[int, int], method: str) -> np.ndarray:
    return np.asarray(Image.fromarray(photo).resize(hw[::-1], resample=PIL_METHODS[method]))


@pytest.mark.parametrize("method", ["bicubic", "bilinear"])
def test_resize_matches_pil_on_photos(photos, method):
    means = []
    for name, photo in photos.items():
        for h, w in TARGETS + [UP]:
            if (h, w) == UP:
                photo = np.ascontiguousarray(photo[:100, :150])
            hw = (h or photo.shape[0], w)
            batch = jnp.asarray(photo)[None]  # (1, H, W, 3) uint8
            ref = _pil_resize(photo, hw, method)  # (h, w, 3) uint8
            exact = np.asarray(_resize(batch, hw, method, round_uint8=True))[0]
            assert exact.dtype == np.uint8 and exact.shape == ref.shape
            # PIL's 8-bit resampling reproduced: measured max difference 0 on every photo and size
            np.testing.assert_array_equal(exact, ref, err_msg=f"{name} {hw} {method}")
            smooth = np.clip(np.asarray(_resize(batch, hw, method))[0], 0, 255)  # float, no rounding
            diff = np.abs(smooth - ref) / 255  # in [0, 1] units
            means.append(diff.mean())
            assert diff.mean() <= 1 / 255, (name, hw, method, diff.mean() * 255)
    # Float path (no uint8 rounding): the largest mean absolute difference measured over these photos and
    # sizes is 0.300/255 for bicubic and 0.294/255 for bilinear (PIL rounds twice); single pixels differ by
    # up to ~8/255 for bicubic, where PIL clips the ringing of its first (horizontal) pass to 0..255.
    assert 0.1 / 255 < max(means) <= 1 / 255


def test_resize_matches_pil_on_noise_extreme_scales():
    """Noise (the most ringing) downscaled up to 150x and upscaled 9x: still PIL's pixels exactly."""
    noise = np.random.default_rng(0).integers(0, 256, (150, 261, 3), dtype=np.uint8)
    for method in PIL_METHODS:
        for hw in [(7, 13), (1, 2), (150, 31), (17, 261)]:
            got = np.asarray(_resize(jnp.asarray(noise), hw, method, round_uint8=True))  # (H, W, C) input
            np.testing.assert_array_equal(got, _pil_resize(noise, hw, method), err_msg=f"{hw} {method}")
        small = noise[:40, :29]
        got = np.asarray(_resize(jnp.asarray(small), (360, 261), method, round_uint8=True))
        np.testing.assert_array_equal(got, _pil_resize(small, (360, 261), method))


@pytest.mark.parametrize(("size", "crop"), [(224, 224), (56, (56, 70))])
def test_preprocess_matches_host_processor(photos, size, crop):
    """Shortest edge, center crop (with zero padding when the crop is larger), normalise: device vs PIL."""
    portrait = np.ascontiguousarray(photos["coffee"].transpose(1, 0, 2))  # (600, 400): crop 70 > 56 pads
    means = []
    for name, image_hwc in [*photos.items(), ("portrait", portrait)]:
        host = host_preprocess(image_hwc, shortest_edge=size, crop_size=crop)  # (1, h, w, 3)
        exact = np.asarray(_preprocess(jnp.asarray(image_hwc)[None], size=size, crop=crop))
        np.testing.assert_array_equal(exact, host, err_msg=name)  # measured max difference 0
        smooth = np.asarray(_preprocess(jnp.asarray(image_hwc)[None], size=size, crop=crop,
                                        round_uint8=False))
        diff = np.abs(smooth - host) * np.float32(IMAGENET_STD)  # back to [0, 1] units
        means.append(diff.mean())
        assert diff.mean() <= 1 / 255, (name, size, crop, diff.mean() * 255)
    # float path, largest mean absolute difference measured: 0.300/255 (size 224), 0.266/255 (size 56)
    assert max(means) > 0.1 / 255  # the float path really is a different computation
    # float input in [0, 1] takes the float path
    as_float = jnp.asarray(photos["voc"][None], jnp.float32) / 255
    from_uint8 = _preprocess(jnp.asarray(photos["voc"][None]), size=56, crop=56, round_uint8=False)
    got = _preprocess(as_float, size=56, crop=56, round_uint8=False)
    np.testing.assert_allclose(got, from_uint8, atol=1e-5)


def test_device_options_of_the_processors_equal_the_host(photos):
    from sedino_jax.encoder.segmentation import SegmentationConfig
    from sedino_jax.encoder.windows import plan, source_image
    from sedino_jax.towers.clip import preprocess_images

    images = [photos["chelsea"], photos["coffee"]]  # different sizes: one device call each
    clip_host = preprocess_images(images, 64)
    clip_device = preprocess_images(images, 64, device=True)
    assert isinstance(clip_device, jax.Array)
    np.testing.assert_array_equal(np.asarray(clip_device), clip_host)
    batch = np.stack([photos["astronaut"], photos["astronaut"][::-1]])  # one uint8 batch, one call
    on_device = host_preprocess(batch, shortest_edge=70, crop_size=56, device=True)
    on_host = host_preprocess(batch, shortest_edge=70, crop_size=56)
    np.testing.assert_array_equal(np.asarray(on_device), on_host)
    # the segmenter's window source (whole image, 56): PIL's bicubic on the host, the device's exact path
    cfg = SegmentationConfig(size=56)
    source = source_image(photos["voc"], plan(0, *photos["voc"].shape[:2], cfg), cfg)
    on_device = resize(jnp.asarray(photos["voc"]), (56, 56), "bicubic", round_uint8=True)
    np.testing.assert_array_equal(source, np.asarray(on_device))


# ------------------------------------------------------------------------------------------ vs PyTorch
def _torch(x: np.ndarray, size, method, **kwargs) -> np.ndarray:
    t = torch.from_numpy(x).permute(0, 3, 1, 2)  # (B, C, H, W)
    return F.interpolate(t, size=size, mode=method, **kwargs).permute(0, 2, 3, 1).numpy()


@pytest.mark.parametrize("method", ["bilinear", "bicubic"])
@pytest.mark.parametrize("antialias", [False, True])
def test_resize_matches_torch_interpolate(method, antialias):
    x = np.random.default_rng(1).standard_normal((2, 23, 37, 3)).astype(np.float32)
    for size in [(11, 16), (5, 37), (23, 90), (64, 47), (1, 1), (40, 8)]:
        got = np.asarray(resize(x, size, method, antialias=antialias))
        ref = _torch(x, size, method, align_corners=False, antialias=antialias)
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5, err_msg=f"{size}")
    if not antialias:
        for size in [(11, 16), (64, 47), (1, 5)]:
            got = np.asarray(resize(x, size, method, antialias=False, align_corners=True))
            np.testing.assert_allclose(got, _torch(x, size, method, align_corners=True), rtol=1e-5, atol=1e-5)
    # the conventions really differ (the test can tell them apart)
    other = np.asarray(resize(x, (11, 16), method, antialias=not antialias))
    assert np.abs(other - _torch(x, (11, 16), method, align_corners=False, antialias=antialias)).max() > 1e-3


def test_jit_and_shapes(photos):
    batch = jnp.asarray(np.stack([photos["voc"], photos["voc"][:, ::-1]]))  # (2, 375, 500, 3)
    jitted = jax.jit(functools.partial(preprocess, size=84, crop=(56, 70), mean=CLIP_MEAN, std=CLIP_STD))
    out = jitted(batch)
    assert out.shape == (2, 56, 70, 3) and out.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(out), np.asarray(preprocess(batch, size=84, crop=(56, 70),
                                                                         mean=CLIP_MEAN, std=CLIP_STD)))
    # inside a scan, as a policy evaluated in one compiled program would run it
    frames = jnp.stack([batch, batch[:, ::-1]])  # (T, B, H, W, 3)
    _, prepared = jax.lax.scan(lambda c, f: (c, preprocess(f, size=56, crop=56)), 0, frames)
    assert prepared.shape == (2, 2, 56, 56, 3)
    assert resize_shortest_edge(batch, 56).shape == (2, 56, 74, 3)  # 56 * 500 / 375 = 74.67, truncated
    assert resize_shortest_edge(batch.transpose(0, 2, 1, 3), 56).shape == (2, 74, 56, 3)


def test_center_crop_matches_transformers():
    from transformers.image_transforms import center_crop as hf_center_crop

    x = np.random.default_rng(2).integers(0, 256, (9, 14, 3), dtype=np.uint8)
    for crop in [(5, 6), (9, 14), (4, 13), (12, 10), (15, 17), (1, 1)]:  # incl. larger than the image
        ref = hf_center_crop(x, crop, data_format="channels_last", input_data_format="channels_last")
        np.testing.assert_array_equal(np.asarray(center_crop(jnp.asarray(x)[None], crop))[0], ref, str(crop))
        np.testing.assert_array_equal(center_crop(x, crop), ref)  # numpy in, numpy out


def test_normalize_matches_transformers_rescale():
    values = np.arange(256, dtype=np.uint8).reshape(1, 256, 1).repeat(3, axis=2)  # every uint8 value
    # transformers: float64 * (1/255) -> float32, then (x - mean) / std in float32
    scaled = (values.astype(np.float64) * (1 / 255)).astype(np.float32)
    ref = (scaled - np.asarray(CLIP_MEAN, np.float32)) / np.asarray(CLIP_STD, np.float32)
    host = normalize(values, CLIP_MEAN, CLIP_STD)
    assert isinstance(host, np.ndarray) and host.dtype == np.float32
    np.testing.assert_array_equal(host, ref)
    # on the device too, bit for bit (uint8 values are looked up, not divided)
    np.testing.assert_array_equal(np.asarray(jax.jit(normalize)(jnp.asarray(values))),
                                  (scaled - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD))
    np.testing.assert_array_equal(normalize(scaled, CLIP_MEAN, CLIP_STD), ref)  # floats are read as 0..1


@pytest.mark.parametrize(("call", "match"), [
    (lambda: resize(jnp.zeros((4, 4)), (2, 2)), r"\(B, H, W, C\)"),
    (lambda: resize(jnp.zeros((1, 1, 4, 4, 3)), (2, 2)), r"\(B, H, W, C\)"),
    (lambda: resize(jnp.zeros((1, 4, 4, 3)), (0, 2)), "positive"),
    (lambda: resize(jnp.zeros((1, 4, 4, 3)), (2, 2), "lanczos"), "unknown resize method"),
    (lambda: resize(jnp.zeros((1, 4, 4, 3)), (2, 2), round_uint8=True), "uint8"),
    (lambda: resize(jnp.zeros((1, 4, 4, 3)), (2, 2), align_corners=True), "align_corners"),
    (lambda: resize(jnp.zeros((1, 0, 4, 3)), (2, 2)), "empty"),
    (lambda: resize_shortest_edge(jnp.zeros((1, 4, 4, 3)), -3), "positive"),
    (lambda: center_crop(jnp.zeros((1, 4, 4, 3)), (2, 0)), "positive"),
    (lambda: preprocess(jnp.zeros((4, 4, 3), jnp.uint8), size=2, crop=2), r"batch \(B, H, W, 3\)"),
    (lambda: preprocess(jnp.zeros((1, 4, 4, 4), jnp.uint8), size=2, crop=2), "3 channels"),
    (lambda: preprocess(jnp.zeros((1, 4, 4, 3), jnp.int32), size=2, crop=2), "uint8"),
    (lambda: preprocess(jnp.zeros((1, 4, 4, 3), jnp.uint8), size=0, crop=2), "positive"),
    (lambda: normalize(jnp.zeros((1, 4, 4, 3)), (0.5, 0.5), (0.5, 0.5)), "one value per channel"),
    (lambda: normalize(jnp.zeros((1, 4, 4, 3)), IMAGENET_MEAN, (0.2, 0.0, 0.2)), "positive"),
    (lambda: resampling.resize_matrix(5, 0), "positive"),
])
def test_bad_input_is_an_image_error(call, match):
    with pytest.raises(ImageError, match=match):
        call()
