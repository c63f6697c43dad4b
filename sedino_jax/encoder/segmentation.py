"""Open-vocabulary segmentation with SeDINO / Talk2DINO: label every pixel with one of a list of classes.

Per window (the whole image resized to size×size, or slide windows of the short-side-resized image):
    v = DINOv2 patch features (h, w, D);  τ_c,s = φ(mean over templates of CLIP(template(synonym s)))
    score_c = max_s cos(v_p, τ_c,s)                       per-class cosine map        (C, h, w)
    mask_c  = sigmoid(score_c)   or  softmax_c(score_c / temperature)
    optional background cleaning (Talk2DINO): mix in head attention maps weighted by softmax over heads of
        the head–text similarity: mask = (mask + λ·attn_c) / (1 + λ), attn_c min-max scaled to mask's range
    bilinear upsampling (align_corners=True) to the window, windows averaged, upsampled to the image
optional PAMR refinement (10 iterations, dilations 1, 2, 4, 8, 12, 24) on the image, then
labels = argmax over [background channel (a constant, 0.55 for sigmoid in Talk2DINO), classes]:
0 = background, c + 1 = class c (without a background channel, c = class c).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from collections.abc import Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from sedino_jax.encoder.aligner import apply_aligner
from sedino_jax.encoder.heads import cls_patch_logits, l2_normalize
from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers.image import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    normalize,
    resize,
    resize_matrix,
    shortest_edge_size,
)
from sedino_jax.towers.prompts import parse_class_names

PAMR_DILATIONS = (1, 2, 4, 8, 12, 24)
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


# --------------------------------------------------------------------------------------------- pieces
def resize_bilinear(maps: jax.Array, size: tuple[int, int]) -> jax.Array:
    """(..., h, w) -> (..., H, W), bilinear with align_corners=True (Talk2DINO's `F.interpolate`)."""
    rows = jnp.asarray(resize_matrix(maps.shape[-2], size[0], method="bilinear", antialias=False,
                                     align_corners=True))
    cols = jnp.asarray(resize_matrix(maps.shape[-1], size[1], method="bilinear", antialias=False,
                                     align_corners=True))
    return jnp.einsum("Hh,...hw,Ww->...HW", rows, maps.astype(jnp.float32), cols)


def _shift(x: jax.Array, dy: int, dx: int, pad: int) -> jax.Array:
    """x padded by `pad` (edge-replicated) on the last two axes -> the value at (y + dy, x + dx)."""
    height, width = x.shape[-2] - 2 * pad, x.shape[-1] - 2 * pad
    return x[..., pad + dy : pad + dy + height, pad + dx : pad + dx + width]


@functools.partial(jax.jit, static_argnames=("iterations", "dilations"))
def pamr(image: jax.Array, masks: jax.Array, iterations: int = 10,
         dilations: tuple[int, ...] = PAMR_DILATIONS) -> jax.Array:
    """Pixel-adaptive mask refinement (Araslanov & Roth, 2020). image (K, H, W), masks (C, H, W).

    Affinity to each of the 8 neighbours at every dilation d: −|x − x_nb| / (1e-8 + 0.1·σ), σ the standard
    deviation (unbiased) of the 3×3 dilated windows of all dilations together; averaged over channels,
    softmax over all neighbours; then `iterations` times mask <- Σ_nb affinity · mask_nb. Edges replicate.
    """
    pad = max(dilations)
    image = jnp.pad(image.astype(jnp.float32), ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    taps = [(dy * d, dx * d) for d in dilations for dy, dx in _NEIGHBOURS]
    windows = jnp.stack([_shift(image, 0, 0, pad)] * len(dilations) + [_shift(image, dy, dx, pad)
                                                                      for dy, dx in taps])  # (9·n, K, H, W)
    std = jnp.std(windows, axis=0, ddof=1)  # (K, H, W)
    center = _shift(image, 0, 0, pad)
    diffs = jnp.stack([jnp.abs(center - _shift(image, dy, dx, pad)) for dy, dx in taps])  # (8·n, K, H, W)
    affinity = jax.nn.softmax((-diffs / (1e-8 + 0.1 * std)).mean(axis=1), axis=0)  # (8·n, H, W)

    def step(m, _):
        padded = jnp.pad(m, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        # a running sum over the neighbours: no (8·n, C, H, W) intermediate
        refined = sum(affinity[k] * _shift(padded, dy, dx, pad) for k, (dy, dx) in enumerate(taps))
        return refined, None

    refined, _ = jax.lax.scan(step, masks.astype(jnp.float32), None, length=iterations)
    return refined


def background_clean(mask: jax.Array, patches: jax.Array, logits: jax.Array, text: jax.Array,
                     lambda_bg: float = 0.2) -> jax.Array:
    """Talk2DINO's background cleaning. mask (C, h, w) after the activation; patches (h, w, D); logits
    (H, P) raw CLS->patch attention logits; text (C, D) unit class embeddings."""
    num_classes, h, w = mask.shape
    v = patches.reshape(h * w, -1).astype(jnp.float32)  # (P, D)
    logits = logits.astype(jnp.float32)
    head_embed = logits @ v / v.shape[0]  # (H, D): raw logits as weights, as Talk2DINO does here
    head_embed = l2_normalize(head_embed)
    head_weights = jax.nn.softmax(text @ head_embed.T, axis=-1)  # (C, H), rows sum to 1
    attn = jax.nn.softmax(head_weights @ logits, axis=-1)  # (C, P) class attention over patches
    lo, hi = attn.min(), attn.max()
    attn = (attn - lo) / jnp.maximum(hi, hi - lo)
    attn = attn * (mask.max() - mask.min()) + mask.min()
    return (mask + lambda_bg * attn.reshape(num_classes, h, w)) / (1 + lambda_bg)


def class_cosines(patches: jax.Array, text: jax.Array, synonym_mask: jax.Array) -> jax.Array:
    """max_s cos(v_p, τ_c,s): patches (h, w, D), text (C, S, D) unit, synonym mask (C, S) -> (C, h, w)."""
    cos = jnp.einsum("hwd,csd->cshw", l2_normalize(patches.astype(jnp.float32)), text)
    return jnp.where(synonym_mask[:, :, None, None], cos, -jnp.inf).max(axis=1)


def class_masks(cos: jax.Array, patches: jax.Array, logits: jax.Array, text: jax.Array,
                synonym_mask: jax.Array, *, activation: str = "sigmoid", temperature: float = 0.01,
                bg_clean: bool = False, lambda_bg: float = 0.2) -> jax.Array:
    """One window's per-class scores (C, h, w) -> masks in activation space (sigmoid, or softmax over
    classes of cos / temperature), then optional background cleaning (text (C, S, D) unit, its synonyms
    averaged; logits (H, P) raw CLS->patch attention)."""
    mask = jax.nn.sigmoid(cos) if activation == "sigmoid" else jax.nn.softmax(cos / temperature, axis=0)
    if bg_clean:
        mean_text = l2_normalize((text * synonym_mask[..., None]).sum(1))
        mask = background_clean(mask, patches, logits, mean_text, lambda_bg)
    return mask


# ---------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class SegmentationConfig:
    size: int = 448  # window side (no slide: the whole image resized to size×size)
    slide: bool = False  # slide windows over the image resized to short side `size`
    stride: int | None = None  # slide stride (default size // 2)
    activation: str = "sigmoid"  # or "softmax"
    temperature: float = 0.01  # softmax(cos / temperature)
    background: float | None = 0.55  # constant background channel in activation space; None: no background
    bg_clean: bool = False
    lambda_bg: float = 0.2
    pamr: bool = False
    pamr_iterations: int = 10
    pamr_dilations: tuple[int, ...] = PAMR_DILATIONS
    templates: Any = "talk2dino"  # a template-set name or a list of "{}" templates

    def __post_init__(self):
        if self.activation not in ("sigmoid", "softmax"):
            raise SedinoError(f"activation must be 'sigmoid' or 'softmax', got {self.activation!r}")
        if self.size <= 0 or (self.stride is not None and self.stride <= 0):
            raise SedinoError(f"bad window size {self.size} / stride {self.stride}")


@flax.struct.dataclass
class SegmentationResult:
    labels: np.ndarray  # (H, W) int32: 0 = background, c + 1 = class c (c without a background channel)
    scores: np.ndarray  # (C [+ 1], H, W) float32, background channel first when present
    class_names: list[str] = flax.struct.field(pytree_node=False)  # label value -> name ("background" first)


def check_background_name(synonyms: Sequence[Sequence[str]], background: float | None) -> None:
    """A class may be called "background" only when no background channel is added (label 0 is that
    channel's, and two classes of one name would make counts by name wrong)."""
    if background is None:
        return
    for i, names in enumerate(synonyms):
        if any(name.strip().lower() == "background" for name in names):
            raise SedinoError(
                f"class {i} is named 'background', but a background channel (threshold {background}) is "
                "added as label 0 under that name; rename the class, or add no background channel "
                "(background=None; sedino segment --background -1)"
            )


def to_rgb8(image: Image.Image, *, name: str = "the image") -> tuple[np.ndarray, str | None]:
    """A decoded PIL image -> (uint8 RGB (H, W, 3), a note saying what was converted, or None).

    16-bit images (PNG "I;16", "I" holding 0..65535) are scaled by 255/65535 (value / 257, rounded), not
    clipped; 32-bit float images in [0, 1] are scaled by 255; palette images go through their palette;
    grayscale is repeated over the three channels; an alpha channel is dropped (as the reference
    processors do: the colours under transparent pixels are kept); CMYK, YCbCr, LAB, HSV are converted by
    PIL. Only the first frame of an animation is read."""
    mode, note = image.mode, None
    sixteen = any(";16" in str(getattr(tile, "args", "")) for tile in (getattr(image, "tile", None) or []))
    if mode == "RGB":
        # Pillow decodes 16-bit RGB(A) PNGs to their high bytes (value // 256: within 1 of value / 257)
        return np.asarray(image, np.uint8), (f"{name} is a 16-bit RGB image: read as 8 bits" if sixteen
                                             else None)
    if mode.startswith("I") or mode == "F":  # 16/32-bit integer or float, single channel
        values = np.asarray(image)  # (H, W) uint16 / int32 / float32
        if mode == "F":
            finite = values[np.isfinite(values)]
            top = float(finite.max()) if finite.size else 0.0
            scale = 255.0 if top <= 1.0 else (255.0 / 65535.0 if top > 255.0 else 1.0)
            gray = np.clip(np.nan_to_num(values.astype(np.float64)) * scale, 0, 255)
            gray = np.round(gray).astype(np.uint8)
            note = f"{name} is a 32-bit float grayscale image: scaled to 8 bits and repeated over RGB"
        else:
            values = values.astype(np.int64)
            eight_bit = mode == "I" and values.size and values.max() <= 255 and values.min() >= 0
            gray = (np.clip(values, 0, 255) if eight_bit else (np.clip(values, 0, 65535) + 128) // 257)
            gray = gray.astype(np.uint8)
            note = (f"{name} is a 16-bit grayscale image: scaled to 8 bits (value / 257) and repeated "
                    "over RGB" if not eight_bit else f"{name} is a grayscale image: repeated over RGB")
        return np.repeat(gray[..., None], 3, axis=-1), note
    if mode == "P":
        has_alpha = "transparency" in image.info or getattr(image.palette, "mode", "") == "RGBA"
        rgb = image.convert("RGBA" if has_alpha else "RGB")
        note = f"{name} is a palette image: colours read through its palette" + (
            ", transparency dropped" if has_alpha else "")
        return np.asarray(rgb.convert("RGB"), np.uint8), note
    if mode in ("L", "1", "LA", "La"):
        note = f"{name} is a grayscale image: repeated over RGB" + (", alpha dropped" if "A" in mode or
                                                                   "a" in mode else "")
    elif mode in ("RGBA", "RGBa", "RGBX"):
        note = None if mode == "RGBX" else f"{name} has an alpha channel: dropped (colours kept)"
        note = f"{note} (16-bit, read as 8 bits)" if note and sixteen else note
    else:
        note = f"{name} is a {mode} image: converted to RGB"
    return np.asarray(image.convert("RGB"), np.uint8), note


def load_image(path: str | os.PathLike, *, min_side: int = 1) -> np.ndarray:
    """Decode an image file to uint8 RGB (H, W, 3); ImageError when it is not an image or a side is below
    `min_side` (e.g. the patch size: such an image holds less than one patch). Conversions (16-bit,
    palette, grayscale, alpha; see `to_rgb8`) are reported with a warning."""
    try:
        with Image.open(path) as image:
            image.seek(0)
            rgb, note = to_rgb8(image, name=str(path))
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ImageError(f"{path} is a directory; expected an image file") from None
    except (OSError, ValueError, TypeError, SyntaxError, EOFError, Image.DecompressionBombError) as error:
        raise ImageError(f"cannot decode {path} as an image ({error.__class__.__name__}: {error})") from None
    height, width = rgb.shape[:2]
    if min(height, width) < max(1, min_side):
        raise ImageError(f"{path} is {width}x{height} pixels; expected at least {min_side} on each side "
                         f"(one patch of the model)")
    if note:
        warnings.warn(note, stacklevel=2)
    return rgb


def _prepare(image: jax.Array, size: tuple[int, int]) -> jax.Array:
    """uint8 (H, W, 3) -> resized to `size` (PIL bicubic, rounded to uint8 as PIL), normalised (h, w, 3)."""
    return normalize(resize(image, size, "bicubic", round_uint8=True), IMAGENET_MEAN, IMAGENET_STD)


def _windows(height: int, width: int, crop: int, stride: int) -> list[tuple[int, int]]:
    """Top-left corners of crop×crop windows covering (height, width), the last ones flush with the edge."""
    def starts(n):
        if n <= crop:
            return [0]
        count = -(-(n - crop) // stride) + 1
        return sorted({min(i * stride, n - crop) for i in range(count)})
    return [(y, x) for y in starts(height) for x in starts(width)]


# -------------------------------------------------------------------------------------------- segmenter
class Segmenter:
    """Segmentation with an encoder's towers (`SedinoEncoder`): `segmenter(image, classes)`."""

    def __init__(self, encoder: Any, config: SegmentationConfig | None = None, **overrides):
        self.encoder = encoder
        self.config = dataclasses.replace(config or SegmentationConfig(), **overrides)
        if self.config.size % encoder.dinov2.config.patch_size:
            raise SedinoError(f"window size {self.config.size} is not a multiple of the patch "
                              f"{encoder.dinov2.config.patch_size}")
        # the encoder's DINOv2 module carries its compute options (preset), so they hold here too
        module, registers = encoder.dinov2.module, encoder.dinov2.config.num_register_tokens
        aligner_config = encoder.aligner.config
        cfg = self.config

        def window_scores(dino_params, aligner_params, window, class_text, synonym_mask):
            """window (1, S, S, 3); class_text (C, Syn, P) raw CLIP -> masks (C, S, S), activation space."""
            out = module.apply({"params": dino_params}, window)
            patches = out.patch_tokens[0].astype(jnp.float32)  # (h, w, D)
            logits = cls_patch_logits(out.attn_logits, registers)[0]  # (H, P)
            text = apply_aligner(aligner_params, class_text, aligner_config)  # (C, Syn, D)
            text = l2_normalize(text)
            cos = class_cosines(patches, text, synonym_mask)  # (C, h, w)
            mask = class_masks(cos, patches, logits, text, synonym_mask, activation=cfg.activation,
                               temperature=cfg.temperature, bg_clean=cfg.bg_clean, lambda_bg=cfg.lambda_bg)
            return resize_bilinear(mask, window.shape[1:3])

        self._window_scores = jax.jit(window_scores)
        self._prepare = jax.jit(_prepare, static_argnums=1)  # on the device; one program per image size

    def class_text(self, classes: Sequence[str | Sequence[str]] | str) -> tuple[list[list[str]], Any]:
        from sedino_jax.towers.prompts import class_text_embeddings

        synonyms = parse_class_names(classes)
        return synonyms, class_text_embeddings(self.encoder.clip, synonyms, self.config.templates)

    def __call__(self, image: np.ndarray, classes: Sequence[str | Sequence[str]] | str) -> SegmentationResult:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ImageError(f"expected a uint8 RGB image (H, W, 3), got {image.dtype} {image.shape}")
        cfg, enc = self.config, self.encoder
        check_background_name(parse_class_names(classes), cfg.background)
        synonyms, text = self.class_text(classes)
        class_text, synonym_mask = jnp.asarray(text.embeddings), jnp.asarray(text.mask)
        height, width = image.shape[:2]
        pixels = jnp.asarray(image)  # (H, W, 3) uint8
        if cfg.slide:
            rh, rw = shortest_edge_size(height, width, cfg.size)
            resized = self._prepare(pixels, (rh, rw))  # (rh, rw, 3)
            crop, stride = cfg.size, cfg.stride or cfg.size // 2
            total = np.zeros((len(synonyms), rh, rw), np.float32)
            count = np.zeros((rh, rw), np.float32)
            for y, x in _windows(rh, rw, crop, stride):
                window = resized[y : y + crop, x : x + crop]
                wh, ww = window.shape[:2]
                if (wh, ww) != (crop, crop):  # an image smaller than a window: zero-pad, as mmseg does
                    window = jnp.pad(window, ((0, crop - wh), (0, crop - ww), (0, 0)))
                scores = np.asarray(self._window_scores(enc.dinov2.params, enc.aligner.params,
                                                        window[None], class_text, synonym_mask))
                total[:, y : y + wh, x : x + ww] += scores[:, :wh, :ww]
                count[y : y + wh, x : x + ww] += 1
            masks = jnp.asarray(total / count)
        else:
            window = self._prepare(pixels, (cfg.size, cfg.size))[None]  # (1, S, S, 3)
            masks = self._window_scores(enc.dinov2.params, enc.aligner.params, window, class_text,
                                        synonym_mask)
        masks = resize_bilinear(masks, (height, width))  # (C, H, W)
        if cfg.pamr:
            rgb = jnp.asarray(image, jnp.float32).transpose(2, 0, 1)
            masks = pamr(rgb, masks, iterations=cfg.pamr_iterations, dilations=tuple(cfg.pamr_dilations))
        names = [s[0] for s in synonyms]
        if cfg.background is not None:
            masks = jnp.concatenate([jnp.full((1, height, width), cfg.background, masks.dtype), masks])
            names = ["background"] + names
        scores = np.asarray(masks, np.float32)
        return SegmentationResult(np.argmax(scores, axis=0).astype(np.int32), scores, names)


def segment(encoder: Any, image: np.ndarray, classes: Sequence[str | Sequence[str]] | str,
            **options) -> SegmentationResult:
    """One-shot `Segmenter(encoder, **options)(image, classes)`."""
    return Segmenter(encoder, **options)(image, classes)


# ------------------------------------------------------------------------------------------------ images
def palette(n: int) -> np.ndarray:
    """The Pascal VOC colour map (n, 3) uint8: label 0 black, then distinct colours."""
    colours = np.zeros((n, 3), np.uint8)
    for label in range(n):
        c, r, g, b = label, 0, 0, 0
        for shift in range(7, -1, -1):
            r |= ((c >> 0) & 1) << shift
            g |= ((c >> 1) & 1) << shift
            b |= ((c >> 2) & 1) << shift
            c >>= 3
        colours[label] = (r, g, b)
    return colours


def label_image(labels: np.ndarray) -> Image.Image:
    """A palette PNG whose pixel values are the labels (readable back as integers)."""
    if labels.max(initial=0) > 255:
        return Image.fromarray(labels.astype(np.uint16))
    image = Image.fromarray(labels.astype(np.uint8))  # mode L; putpalette makes it P, values unchanged
    image.putpalette(palette(256).reshape(-1).tolist())
    return image


def overlay(image: np.ndarray, labels: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    colours = palette(max(256, int(labels.max()) + 1))[labels]
    return (image.astype(np.float32) * (1 - alpha) + colours.astype(np.float32) * alpha).astype(np.uint8)


def heatmap_overlay(image: np.ndarray, values: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """values (h, w), any range -> a blue-to-red heat map blended on the image (H, W, 3)."""
    if not isinstance(image, np.ndarray) or image.ndim != 3:
        raise ImageError(f"expected an RGB image (H, W, 3), got {getattr(image, 'shape', None)}")
    lo, hi = float(np.min(values)), float(np.max(values))
    scaled = (values - lo) / (hi - lo) if hi > lo else np.zeros_like(values)
    big = np.asarray(resize_bilinear(jnp.asarray(scaled[None], jnp.float32), image.shape[:2]))[0]
    anchors = np.array([[0, 0, 128], [0, 128, 255], [0, 255, 128], [255, 255, 0], [255, 64, 0]], np.float32)
    position = np.clip(big, 0, 1) * (len(anchors) - 1)
    low = np.floor(position).astype(int).clip(0, len(anchors) - 2)
    frac = (position - low)[..., None]
    colours = anchors[low] * (1 - frac) + anchors[low + 1] * frac
    return (image.astype(np.float32) * (1 - alpha) + colours * alpha).astype(np.uint8)
