"""Image preprocessing for the DINOv2 tower, reproducing Hugging Face's DINOv2 image processor.

`facebook/dinov2-*` ship a `BitImageProcessor` config: convert to RGB, resize the shortest edge to 256
with PIL bicubic, center-crop 224, rescale by 1/255, normalise with the ImageNet mean and std. `preprocess`
follows the PIL path of that processor step by step (PIL for the resize, the same integer crop offsets, the
same float rounding), so it gives the same array for the same input; sizes are parameters (SeDINO uses
448 / 448).
`preprocess_to_patch_multiple` keeps the aspect ratio instead of cropping: each side becomes a multiple of the
patch size.

This is the host reference, kept for parity with the Hugging Face processors (and for lists of images of
different sizes or PIL images). `towers.image.preprocess` is the same computation in `jnp` on the device
(with `round_uint8=True` it gives the same pixels); the normaliser and the size rule are shared with it.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from sedino_jax.errors import ImageError
from sedino_jax.towers import image as image_ops
from sedino_jax.towers.image import IMAGENET_MEAN, IMAGENET_STD, center_crop, normalize, shortest_edge_size

__all__ = [
    "IMAGENET_MEAN", "IMAGENET_STD", "preprocess", "preprocess_to_patch_multiple", "shortest_edge_size",
]


def _to_pil_rgb(image: Any) -> Image.Image:
    if isinstance(image, Image.Image):
        return image if image.mode == "RGB" else image.convert("RGB")
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ImageError(
            f"expected uint8 RGB images (H, W, 3) with values 0..255 or PIL images, got dtype {array.dtype}; "
            "images that are already floats should be normalised directly"
        )
    if array.ndim == 2 or (array.ndim == 3 and array.shape[-1] in (1, 4)):
        mode = {2: "L", 1: "L", 4: "RGBA"}[array.shape[-1] if array.ndim == 3 else 2]
        return Image.fromarray(array.squeeze(-1) if array.ndim == 3 and mode == "L" else array, mode).convert(
            "RGB"
        )
    if array.ndim != 3 or array.shape[-1] != 3:
        raise ImageError(f"expected an image of shape (H, W, 3) (or (H, W), (H, W, 4)), got {array.shape}")
    return Image.fromarray(array, "RGB")


def _as_image_list(images: Any) -> list[Image.Image]:
    if isinstance(images, Image.Image):
        return [_to_pil_rgb(images)]
    if isinstance(images, np.ndarray) and images.ndim == 4:
        return [_to_pil_rgb(image) for image in images]
    if isinstance(images, np.ndarray) and images.ndim in (2, 3):
        return [_to_pil_rgb(images)]
    if isinstance(images, Sequence) and not isinstance(images, str | bytes):
        return [_to_pil_rgb(image) for image in images]
    raise ImageError(
        f"expected a PIL image, a uint8 array (H, W, 3) / (B, H, W, 3) or a list, got {type(images)}"
    )


@functools.partial(jax.jit, static_argnames=("size", "crop", "mean", "std"))
def _on_device(images: jax.Array, size: int, crop: tuple[int, int], mean: tuple, std: tuple) -> jax.Array:
    return image_ops.preprocess(images, size=size, crop=crop, mean=mean, std=std, round_uint8=True)


def preprocess(
    images: Any,
    *,
    shortest_edge: int = 256,
    crop_size: int | tuple[int, int] = 224,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
    device: bool = False,
) -> np.ndarray | jax.Array:
    """Hugging Face's DINOv2 image processor: images -> (B, crop_h, crop_w, 3) float32, normalised.

    `images`: a PIL image, a uint8 array (H, W, 3) or (B, H, W, 3), or a list of those (sizes may differ).
    Defaults are `facebook/dinov2-*`'s (shortest edge 256, crop 224); SeDINO/Talk2DINO use 448 / 448.
    device=False: PIL and numpy on the host -> numpy. device=True: the same pixels from `image.preprocess`
    on the device -> a jax.Array (a uint8 batch goes over in one jitted call; a list, one call per image).
    """
    crop_hw = (crop_size, crop_size) if isinstance(crop_size, int) else tuple(crop_size)
    if device:
        mean, std = tuple(float(m) for m in mean), tuple(float(s) for s in std)
        if isinstance(images, np.ndarray | jax.Array) and images.ndim == 4 and images.dtype == np.uint8:
            if images.shape[-1] != 3:
                raise ImageError(f"expected uint8 RGB images (B, H, W, 3), got {tuple(images.shape)}")
            return _on_device(jnp.asarray(images), shortest_edge, crop_hw, mean, std)
        arrays = [np.asarray(image) for image in _as_image_list(images)]  # (H, W, 3) uint8 each
        return jnp.concatenate([_on_device(jnp.asarray(a)[None], shortest_edge, crop_hw, mean, std)
                                for a in arrays])
    out = []
    for image in _as_image_list(images):
        new_h, new_w = shortest_edge_size(image.height, image.width, shortest_edge)
        resized = np.asarray(image.resize((new_w, new_h), resample=Image.Resampling.BICUBIC))  # (h, w, 3)
        out.append(normalize(center_crop(resized, crop_hw), mean, std))
    return np.stack(out)  # (B, crop_h, crop_w, 3)


def preprocess_to_patch_multiple(
    image: Any,
    *,
    shortest_edge: int | None = None,
    patch_size: int = 14,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
) -> np.ndarray:
    """One image -> (1, H, W, 3) float32 normalised, H and W multiples of `patch_size`, aspect ratio kept.

    With `shortest_edge`, the short side is first scaled to it; each side is then rounded to the nearest
    multiple of the patch size (at least one patch) and the image resized there with PIL bicubic, no crop.
    """
    images = _as_image_list(image)
    if len(images) != 1:
        raise ImageError(f"preprocess_to_patch_multiple takes one image (sizes differ), got {len(images)}")
    (image,) = images
    height, width = image.height, image.width
    if shortest_edge is not None:
        height, width = shortest_edge_size(height, width, shortest_edge)
    new_h = max(patch_size, int(round(height / patch_size)) * patch_size)
    new_w = max(patch_size, int(round(width / patch_size)) * patch_size)
    resized = np.asarray(image.resize((new_w, new_h), resample=Image.Resampling.BICUBIC))
    return normalize(resized, mean, std)[None]  # (1, H, W, 3)
