"""Open-vocabulary segmentation with SeDINO / Talk2DINO: label every pixel with one of a list of classes.

One engine serves `Segmenter` (one image, `sedino segment`) and `eval.segmentation.evaluate` (datasets,
sharded over devices): a batch of images of mixed sizes, padded into one canvas, goes through one compiled
program (`engine`), every size entering as matrices (`encoder.windows`):
    windows: the image resized (whole: size×size; slide: short side `size`, crop×crop windows at `stride`)
    per window, a method's masks in activation space (`encoder.scoring`: sedino, dino-aligner, maskclip;
        sigmoid or softmax; optional background cleaning), bilinear upsampling (align_corners) to the window
    windows averaged where they overlap, upsampled (align_corners) to the image
    optional PAMR refinement (10 iterations, dilations 1, 2, 4, 8, 12, 24) on the image (`encoder.pamr`)
    labels = argmax over [background channel (a constant, 0.55 for sigmoid in Talk2DINO), classes]:
    0 = background, c + 1 = class c (without a background channel, c = class c).
The protocol's resampling: PIL's 8-bit bicubic (`round_uint8`, Talk2DINO's transform, `Segmenter`'s
default) or float bilinear / bicubic matrices (mmseg's `Resize`, the evaluation's default).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from sedino_jax.encoder.pamr import PAMR_DILATIONS, pamr
from sedino_jax.encoder.scoring import METHODS, Method, build_method
from sedino_jax.encoder.windows import Canvas, WindowMatrices, batch_arrays, plan
from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers.image import normalize
from sedino_jax.towers.prompts import parse_class_names
from sedino_jax.towers.resampling import METHODS as RESAMPLING
from sedino_jax.towers.resampling import resize_matrix

_HIGHEST = jax.lax.Precision.HIGHEST
RESCALES = ("shortest-edge", "mmseg")


def resize_bilinear(maps: jax.Array, size: tuple[int, int]) -> jax.Array:
    """(..., h, w) -> (..., H, W), bilinear with align_corners=True (Talk2DINO's `F.interpolate`)."""
    rows = jnp.asarray(resize_matrix(maps.shape[-2], size[0], method="bilinear", antialias=False,
                                     align_corners=True))
    cols = jnp.asarray(resize_matrix(maps.shape[-1], size[1], method="bilinear", antialias=False,
                                     align_corners=True))
    return jnp.einsum("Hh,...hw,Ww->...HW", rows, maps.astype(jnp.float32), cols)


# ---------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class SegmentationConfig:
    """The protocol. Defaults: Talk2DINO's (PIL bicubic, transformers' shortest edge)."""

    size: int = 448  # short side (slide) or square side (whole image)
    slide: bool = False  # slide windows over the image resized to short side `size`
    crop: int | None = None  # slide window side (default: size)
    stride: int | None = None  # slide stride (default crop // 2)
    rescale: str = "shortest-edge"  # slide: "shortest-edge" (long side truncated) or "mmseg" (RESCALES)
    max_long: int = 2048  # mmseg's Resize scale (2048, size): the long side's cap
    resize_method: str = "bicubic"  # "bilinear" (mmseg's Resize, cv2) or "bicubic"
    antialias: bool = True  # True: PIL's filter; False: cv2 / PyTorch sampling
    round_uint8: bool = True  # PIL's 8-bit resampling exactly (each pass rounded; needs antialias)
    activation: str = "sigmoid"  # or "softmax"
    temperature: float = 0.01  # softmax(cos / temperature)
    background: float | None = 0.55  # constant background channel in activation space; None: no background
    bg_clean: bool = False
    lambda_bg: float = 0.2
    pamr: bool = False
    pamr_iterations: int = 10
    pamr_dilations: tuple[int, ...] = PAMR_DILATIONS
    templates: Any = "talk2dino"  # a template-set name or a list of "{}" templates
    threshold: float = 0.0  # sedino: minimum head margin for the selected head's weights
    mode: str = "embedding"  # sedino: head similarity (heads.MODES)

    def __post_init__(self):
        if self.activation not in ("sigmoid", "softmax"):
            raise SedinoError(f"activation must be 'sigmoid' or 'softmax', got {self.activation!r}")
        if self.size <= 0 or (self.crop or 1) <= 0 or (self.stride or 1) <= 0:
            raise SedinoError(f"bad window size {self.size} / crop {self.crop} / stride {self.stride}")
        if self.rescale not in RESCALES or self.resize_method not in RESAMPLING:
            raise SedinoError(f"rescale must be one of {RESCALES} and resize_method one of {RESAMPLING}, got "
                              f"{self.rescale!r}, {self.resize_method!r}")
        if self.round_uint8 and not self.antialias:
            raise SedinoError("round_uint8 (PIL's 8-bit resampling) needs antialias=True: PIL always "
                              "antialiases")

    @property
    def window(self) -> int:
        return (self.crop or self.size) if self.slide else self.size

    @property
    def step(self) -> int:
        return self.stride or self.window // 2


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


# ---------------------------------------------------------------------------------------------- engine
def engine(method: Method, cfg: SegmentationConfig, background: float | None) -> Callable:
    """The engine's device program (pure; the caller jits or shards it): (params, text, arrays of
    `windows.batch_arrays`) -> scores (B, C [+ 1], Hc, Wc) float32, the background channel first."""

    def run(params, text, batch):
        source = batch["source"] if "source" in batch else batch["images"]  # (B, Hs, Ws, 3) uint8
        normalised = normalize(source, method.mean, method.std)  # zero outside = zero padding after it
        src = normalised[batch["win_image"]]  # (N, Hs, Ws, 3)
        tmp = jnp.einsum("nrH,nHWk->nrWk", batch["win_rows"], src, precision=_HIGHEST)
        windows = jnp.einsum("nrWk,ncW->nrck", tmp, batch["win_cols"], precision=_HIGHEST)  # (N, c, c, 3)
        masks = method.fn(params, windows, text).astype(jnp.float32)  # (N, C, h, w)
        per_image = masks[batch["out_window"]]  # (B, K, C, h, w)
        tmp = jnp.einsum("bkHh,bkchw->bkcHw", batch["out_rows"], per_image, precision=_HIGHEST)
        scores = jnp.einsum("bkcHw,bkWw->bcHW", tmp, batch["out_cols"], precision=_HIGHEST)  # (B, C, Hc, Wc)
        if cfg.pamr:
            rgb = batch["images"].astype(jnp.float32).transpose(0, 3, 1, 2)  # (B, 3, Hc, Wc)
            refine = lambda im, m, v: pamr(im, m, cfg.pamr_iterations, tuple(cfg.pamr_dilations),  # noqa: E731
                                           valid=v)
            scores = jax.vmap(refine)(rgb, scores, batch["valid"])
        if background is not None:
            const = jnp.full((scores.shape[0], 1, *scores.shape[2:]), background, scores.dtype)
            scores = jnp.concatenate([const, scores], axis=1)
        return scores

    return run


# -------------------------------------------------------------------------------------------- segmenter
class Segmenter:
    """Segmentation with an encoder's towers (`SedinoEncoder`): `segmenter(image, classes)`. `method`:
    one of METHODS (default dino-aligner, Talk2DINO's); the rest configures the protocol
    (`SegmentationConfig` fields)."""

    def __init__(self, encoder: Any, config: SegmentationConfig | None = None, *,
                 method: str = "dino-aligner", **overrides):
        self.encoder = encoder
        self.config = cfg = dataclasses.replace(config or SegmentationConfig(), **overrides)
        if method not in METHODS:
            raise SedinoError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
        # the encoder's DINOv2 module carries its compute options (preset), so they hold here too
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # maskclip skips background cleaning: said by build_method
            self.method = build_method(method, None, cfg, dinov2=encoder.dinov2, clip=encoder.clip,
                                       aligner=encoder.aligner)
        if cfg.window % self.method.patch_size:
            raise SedinoError(f"window size {cfg.window} is not a multiple of the patch "
                              f"{self.method.patch_size}")
        self._step = jax.jit(engine(self.method, cfg, cfg.background))  # one program per canvas

    def __call__(self, image: np.ndarray, classes: Sequence[str | Sequence[str]] | str) -> SegmentationResult:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ImageError(f"expected a uint8 RGB image (H, W, 3), got {image.dtype} {image.shape}")
        cfg = self.config
        synonyms = parse_class_names(classes)
        check_background_name(synonyms, cfg.background)
        text = self.method.text_of(synonyms)
        p = plan(0, *image.shape[:2], cfg)
        # the evaluation's canvas rule (sides rounded up to 32): images of similar sizes share a program
        canvas = Canvas.of([p], cfg)
        matrices = WindowMatrices(cfg, canvas, cfg.window // self.method.patch_size)
        arrays = batch_arrays([[(p, image)]], matrices, 1, len(p.windows))
        scores = self._step(self.method.params, text, arrays)[0, :, : p.h0, : p.w0]
        scores = np.asarray(scores, np.float32)  # (C [+ 1], H, W)
        names = [s[0] for s in synonyms]
        if cfg.background is not None:
            names = ["background"] + names
        return SegmentationResult(np.argmax(scores, axis=0).astype(np.int32), scores, names)


def segment(encoder: Any, image: np.ndarray, classes: Sequence[str | Sequence[str]] | str,
            **options) -> SegmentationResult:
    """One-shot `Segmenter(encoder, **options)(image, classes)`."""
    return Segmenter(encoder, **options)(image, classes)


# ------------------------------------------------------------------------------------------ image files
# Images larger than this are refused before decoding (--max-pixels): Pillow's own decompression-bomb
# limit (2 x Image.MAX_IMAGE_PIXELS, about 179 MP), which at Pillow's 4 bytes a pixel decodes in ~0.7 GB.
DEFAULT_MAX_PIXELS = 178_956_970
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


def _decode_scaled(image: Image.Image, need: int | None) -> Image.Image:
    """`image` decoded at the smallest scale that keeps its short side >= 2 * `need` (a margin, so the
    model's antialiased resize sees what it would see from the full image): JPEG through `draft` (the
    decoder's DCT scaling: the full image is never decoded), others through `reduce` (box filter by an
    integer factor, right after decoding). None: full size."""
    factor = min(image.size) // (2 * need) if need else 0
    if factor < 2:
        return image
    if image.format == "JPEG" and image.mode in ("RGB", "L", "CMYK", "YCbCr"):
        image.draft(image.mode, (image.width // factor, image.height // factor))
        return image
    try:
        return image.reduce(factor)
    except ValueError:  # a mode reduce does not support (palette, 16-bit): decoded at full size
        return image


def load_image(path: str | os.PathLike, *, min_side: int = 1, need: int | None = None,
               max_pixels: int | None = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Decode an image file to uint8 RGB (H, W, 3); ImageError when it is not an image, holds more than
    `max_pixels` pixels (read from its header, before decoding; None: no limit) or a side is below
    `min_side` (e.g. the patch size: such an image holds less than one patch). `need`: the short side the
    caller resizes to; larger images are decoded at a reduced scale (`_decode_scaled`), so memory follows
    the requested size, not the file's. Conversions (16-bit, palette, grayscale, alpha; see `to_rgb8`)
    are reported with a warning."""
    bomb = Image.MAX_IMAGE_PIXELS
    try:
        Image.MAX_IMAGE_PIXELS = None  # our limit below replaces Pillow's decompression-bomb check
        with Image.open(path) as image:
            image.seek(0)
            pixels = image.width * image.height
            if max_pixels and pixels > max_pixels:
                raise ImageError(f"{path} is {image.width}x{image.height} = {pixels:,} pixels, more than "
                                 f"--max-pixels {max_pixels:,}; pass a larger --max-pixels to read it "
                                 "(decoding takes about 4 bytes a pixel) or shrink the image")
            rgb, note = to_rgb8(_decode_scaled(image, need), name=str(path))
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ImageError(f"{path} is a directory; expected an image file") from None
    except (OSError, ValueError, TypeError, SyntaxError, EOFError, Image.DecompressionBombError) as error:
        raise ImageError(f"cannot decode {path} as an image ({error.__class__.__name__}: {error})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = bomb
    height, width = rgb.shape[:2]
    if min(height, width) < max(1, min_side):
        raise ImageError(f"{path} is {width}x{height} pixels; expected at least {min_side} on each side "
                         f"(one patch of the model)")
    if note:
        warnings.warn(note, stacklevel=2)
    return rgb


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
