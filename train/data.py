"""Image–caption sources for the aligner trainer and the decode/preprocess pipeline that feeds extraction.

Sources (`parse_source(spec)`), each a `CaptionSet` of unique images and (image, caption) pairs:

    coco:ROOT[:split]   COCO captions: ROOT/annotations/captions_{split}.json with the images in ROOT/{split}/
                        (or ROOT/images/{split}/); split train2014 (default; else train2017), val2014, ...;
                        one pair per caption, as Talk2DINO trains
    jsonl:FILE          one {"image": path, "text": caption} object per line, paths relative to FILE
    sim[:suite[:captions]]  captioned renders of the MJX tabletop (suite "goal" by default): each object
                        in view is cropped from the renderer's exact segmentation and captioned by what it
                        is ("a black bowl", "a wooden cabinet with a drawer"), or with `:templates` by its
                        benchmark class name in Talk2DINO's templates ("itap of a bowl."); in memory

`image_batches` decodes images in a grain pipeline with worker threads (PIL releases the GIL), in a
deterministic order, and the Talk2DINO resize (shortest edge to `size`, PIL bicubic, then a center crop).
On a CPU the threads resize with PIL (`resize_crop`). With an accelerator the resize runs there
(`device_resize=True`): on the host it costs twice the decoding, and decoding then bounds the extraction.
Each decoded image is padded into a square canvas and comes with PIL's 8-bit coefficients for the crop's
rows and columns (`towers.image.resize_tables`), which `towers.image.device_resize_crop` applies with PIL's
integer arithmetic, so the result equals `resize_crop` bit for bit; images larger than the canvas are
resized on the host. An image that cannot be read comes out as zeros with `ok = False`: the extraction
counts and names it, and its pairs are dropped, rather than the run stopping.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from sedino_jax.errors import SedinoError
from sedino_jax.towers.image import band_taps, center_crop_offset, resize_tables, shortest_edge_size

SOURCE_SYNTAX = "coco:ROOT[:split], jsonl:FILE or sim[:suite]"
_SPLIT = re.compile(r"^(train|val|test|restval)\d{4}$")


@dataclasses.dataclass
class CaptionSet:
    """Unique images and the (image index, caption) pairs that use them."""

    source: str  # the spec it was parsed from
    image_names: list[str]  # for reports (a path, or sim:suite:world:object)
    pair_image: np.ndarray  # (N,) int index into the images
    captions: list[str]  # (N,)
    identity: str  # what the data is, for the feature-cache key
    load: Callable[[int], np.ndarray]  # image i -> uint8 (H, W, 3); raises on anything unreadable

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def subset(self, images: np.ndarray, tag: str) -> CaptionSet:
        """The pairs of the images `images` (indices kept sorted), re-indexed."""
        images = np.asarray(sorted(set(int(i) for i in images)), np.int64)
        remap = np.full(self.num_images, -1, np.int64)
        remap[images] = np.arange(len(images))
        keep = remap[self.pair_image] >= 0
        parent_load = self.load
        return CaptionSet(
            source=f"{self.source}#{tag}",
            image_names=[self.image_names[i] for i in images],
            pair_image=remap[self.pair_image[keep]],
            captions=[c for c, k in zip(self.captions, keep, strict=True) if k],
            identity=_digest(self.identity, tag, images.tobytes()),
            load=lambda i: parent_load(int(images[i])),
        )


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else str(part).encode())
        h.update(b"\0")
    return h.hexdigest()


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as uint8 RGB (H, W, 3); any failure raises (the pipeline turns it into a skip)."""
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def resize_crop(image: np.ndarray, size: int) -> np.ndarray:
    """Talk2DINO's training transform on uint8 (torchvision `Resize(size, BICUBIC)` + `CenterCrop(size)` on a
    PIL image): shortest edge to `size` (PIL bicubic, the long side truncated), then a center crop at
    torchvision's offsets (`towers.image.center_crop_offset`)."""
    height, width = image.shape[:2]
    new_h, new_w = shortest_edge_size(height, width, size)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BICUBIC))
    top, left = center_crop_offset(new_h, size), center_crop_offset(new_w, size)
    return resized[top : top + size, left : left + size]  # (size, size, 3)


CANVAS = 640  # images up to this on a side (all of COCO) are resized on the device, larger ones on the host


def canvas_side(size: int) -> int:
    return max(CANVAS, size)


def resize_taps(size: int) -> int:
    """Coefficients per output pixel that cover any image fitting the canvas."""
    return band_taps(canvas_side(size), size)


# ------------------------------------------------------------------------------------------- sources
def parse_source(spec: str, config=None) -> CaptionSet:
    """A CaptionSet from `coco:ROOT[:split]`, `jsonl:FILE` or `sim[:suite]` (SedinoError otherwise)."""
    kind, _, rest = spec.partition(":")
    if kind == "coco" and rest:
        return coco_source(spec, rest)
    if kind == "jsonl" and rest:
        return jsonl_source(spec, rest)
    if kind == "sim":
        from train.config import AlignerTrainConfig

        config = config or AlignerTrainConfig()
        suite, _, style = rest.partition(":")
        return sim_source(suite or "goal", worlds=config.sim_worlds, size=config.sim_image_size,
                          min_pixels=config.sim_min_pixels, seed=config.seed, captions=style or "objects")
    raise SedinoError(f"bad data source {spec!r}; expected {SOURCE_SYNTAX}")


def _find_coco(root: Path, split: str | None) -> tuple[Path, Path, str]:
    splits = [split] if split else ["train2014", "train2017"]
    for s in splits:
        annotations = root / "annotations" / f"captions_{s}.json"
        if annotations.is_file():
            for folder in (root / s, root / "images" / s):
                if folder.is_dir():
                    return annotations, folder, s
            raise SedinoError(f"coco:{root}: found {annotations} but no image folder {root / s}/ "
                              f"or {root / 'images' / s}/")
    wanted = " or ".join(f"annotations/captions_{s}.json" for s in splits)
    raise SedinoError(f"coco:{root}: no {wanted} under {root}")


def coco_source(spec: str, rest: str) -> CaptionSet:
    root_text, split = rest, None
    head, sep, tail = rest.rpartition(":")
    if sep and _SPLIT.match(tail):
        root_text, split = head, tail
    root = Path(root_text).expanduser()
    if not root.is_dir():
        raise SedinoError(f"coco:{root}: no such directory (expected a COCO root with annotations/)")
    annotations, folder, split = _find_coco(root, split)
    try:
        data = json.loads(annotations.read_text())
        files = {int(im["id"]): im["file_name"] for im in data["images"]}
        anns = [(int(a["image_id"]), str(a["caption"]).strip()) for a in data["annotations"]]
    except (OSError, ValueError, KeyError, TypeError) as error:
        problem = f"{type(error).__name__}: {error}"
        raise SedinoError(f"{annotations}: not a COCO captions file ({problem})") from None
    ids = sorted({i for i, _ in anns if i in files})
    index = {image_id: k for k, image_id in enumerate(ids)}
    anns = [(i, c) for i, c in anns if i in index]
    paths = [folder / files[i] for i in ids]
    stat = annotations.stat()
    return CaptionSet(
        source=spec,
        image_names=[str(p) for p in paths],
        pair_image=np.asarray([index[i] for i, _ in anns], np.int64),
        captions=[c for _, c in anns],
        identity=_digest("coco", annotations.absolute(), stat.st_size, stat.st_mtime_ns, folder.absolute()),
        load=lambda k: read_image(paths[k]),
    )


def jsonl_source(spec: str, file: str) -> CaptionSet:
    path = Path(file).expanduser()
    if not path.is_file():
        raise SedinoError(f"jsonl:{path}: no such file (expected one {{\"image\": path, \"text\": caption}} "
                          "object per line)")
    images: dict[str, int] = {}
    pair_image, captions = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            image, text = row["image"], row["text"]
            if not isinstance(image, str) or not isinstance(text, str):
                raise TypeError("image and text must be strings")
        except (ValueError, KeyError, TypeError) as error:
            raise SedinoError(f"{path}:{n}: expected {{\"image\": path, \"text\": caption}}, got "
                              f"{line[:80]!r} ({type(error).__name__}: {error})") from None
        full = str((path.parent / image) if not os.path.isabs(image) else Path(image))
        pair_image.append(images.setdefault(full, len(images)))
        captions.append(text.strip())
    if not captions:
        raise SedinoError(f"{path}: no image–caption lines")
    names = list(images)
    content = hashlib.sha256(path.read_bytes()).hexdigest()
    return CaptionSet(
        source=spec,
        image_names=names,
        pair_image=np.asarray(pair_image, np.int64),
        captions=captions,
        identity=_digest("jsonl", path.absolute(), content),
        load=lambda k: read_image(names[k]),
    )


# captions of the scene's objects: movable ones get their world's colour
_SIM_NAMES = {
    "plate": "a white plate",
    "basket": "a wicker basket",
    "cabinet": "a wooden cabinet with a drawer",
    "robot": "a robot arm",
}


def sim_captions(suite: str, worlds: int, size: int, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    """Render `worlds` reset states of the suite from the agent-view camera: world w is
    `reset(PRNGKey(seed + w), task w % tasks)`, as `sim.env.reset_renders` numbers them.

    Returns rgb (W, S, S, 3) uint8, segmentation (W, S, S) int32 (indices of the suite's object names,
    `eval.datasets.sim_vocabulary`) and, per world, {object name: caption} for the objects the world may
    contain (a LIBERO suite's: every instance, captioned by its BDDL category). The arrays are read-only:
    the renders of a setting are made (and their program compiled) once per process."""
    rgb, seg, names = _sim_renders(suite, worlds, size, seed)
    return rgb, seg, [dict(world) for world in names]


@functools.lru_cache(maxsize=4)
def _sim_renders(suite: str, worlds: int, size: int, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    from sedino_jax.sim import libero, scene
    from sedino_jax.sim.env import reset_renders
    from sedino_jax.sim.tasks import SUITES, suite_tasks

    if suite not in SUITES + libero.LIBERO_SUITES:
        raise SedinoError(
            f"sim:{suite}: unknown suite; expected sim:{' | sim:'.join(SUITES + libero.LIBERO_SUITES)}"
        )
    indices = np.arange(worlds)
    out = reset_renders(suite, "agentview", size, seed + indices, indices)  # world w: task w % tasks
    rgb, seg = out["rgb"], out["segmentation"]  # (W, S, S, 3) uint8, (W, S, S) int32
    rgb.flags.writeable = seg.flags.writeable = False
    if suite in libero.LIBERO_SUITES:  # every instance, by its category; the parked ones are out of view
        from sedino_jax.sim import libero_labels

        world = dict(libero_labels.captions(suite), robot=_SIM_NAMES["robot"])
        return rgb, seg, [dict(world) for _ in indices]
    task_list = suite_tasks(suite)
    names = []
    for w in indices:
        colours = task_list[w % len(task_list)].colours
        world = {slot: f"a {colours[slot]} {scene.MOVABLE[slot][0]}" for slot in scene.MOVABLE}
        world.update(_SIM_NAMES)
        names.append(world)
    return rgb, seg, names


def region_crop(rgb: np.ndarray, mask: np.ndarray, margin: float = 0.25) -> np.ndarray:
    """The square crop around a mask's bounding box, widened by `margin` per side, clipped to the image."""
    ys, xs = np.nonzero(mask)
    cy, cx = (ys.min() + ys.max() + 1) / 2, (xs.min() + xs.max() + 1) / 2
    half = max(ys.max() + 1 - ys.min(), xs.max() + 1 - xs.min()) * (0.5 + margin)
    height, width = mask.shape
    top, bottom = int(max(0, np.floor(cy - half))), int(min(height, np.ceil(cy + half)))
    left, right = int(max(0, np.floor(cx - half))), int(min(width, np.ceil(cx + half)))
    return rgb[top:bottom, left:right]


def sim_source(suite: str, *, worlds: int, size: int, min_pixels: int, seed: int,
               renders: tuple | None = None, captions: str = "objects") -> CaptionSet:
    """Region crops of the objects covering at least `min_pixels` pixels; `renders` = `sim_captions`'s
    output, when already rendered. `captions`: "objects" ("a black bowl") or "templates": the object's
    class names in the sim benchmark's class-name file written with Talk2DINO's templates ("itap of a
    bowl."), crop k taking template k % 7 and synonym k // 7 (so that φ learns the text the evaluation
    embeds its classes with: the mean over those templates of each class name)."""
    from eval.datasets import sim_vocabulary

    if captions not in ("objects", "templates"):
        raise SedinoError(f"sim:{suite}:{captions}: unknown captions; expected objects or templates")
    if captions == "templates":
        from sedino_jax.towers.prompts import TALK2DINO_TEMPLATES

    rgb, seg, names = renders if renders is not None else sim_captions(suite, worlds, size, seed)
    object_names, class_names, lut = sim_vocabulary(suite)
    crops, image_names, texts = [], [], []
    for w in range(worlds):
        for obj, caption in names[w].items():
            mask = seg[w] == object_names.index(obj)
            if mask.sum() < min_pixels:  # out of view or hidden behind something
                continue
            if captions == "templates":
                k, names_of = len(crops), class_names[int(lut[object_names.index(obj)])]
                caption = TALK2DINO_TEMPLATES[k % len(TALK2DINO_TEMPLATES)].format(
                    names_of[k // len(TALK2DINO_TEMPLATES) % len(names_of)])
            crops.append(np.array(region_crop(rgb[w], mask)))
            image_names.append(f"sim:{suite}:world{w}:{obj}")
            texts.append(caption)
    if not crops:
        raise SedinoError(f"sim:{suite}: no object covers {min_pixels} pixels in {worlds} renders")
    return CaptionSet(
        source=f"sim:{suite}",
        image_names=image_names,
        pair_image=np.arange(len(crops), dtype=np.int64),
        captions=texts,
        identity=_digest("sim", suite, worlds, size, min_pixels, seed, captions,
                         hashlib.sha256(rgb.tobytes() + seg.tobytes()).hexdigest()),
        load=lambda k: crops[k],
    )


# ------------------------------------------------------------------------------------------ pipeline
class _LoadAndResize:
    """The grain map of the host path: image index -> {"image": (S, S, 3) uint8, "ok": bool}."""

    def __init__(self, load: Callable[[int], np.ndarray], size: int):
        self.load, self.size = load, size

    def __call__(self, index: int) -> dict:
        try:
            image = _checked(self.load(int(index)))
            return {"image": resize_crop(image, self.size), "ok": np.bool_(True)}
        except Exception:  # unreadable, truncated, missing: skipped and counted by the caller
            return {"image": np.zeros((self.size, self.size, 3), np.uint8), "ok": np.bool_(False)}


def _checked(image: np.ndarray) -> np.ndarray:
    if image.ndim != 3 or image.shape[-1] != 3 or min(image.shape[:2]) < 1 or image.dtype != np.uint8:
        raise ValueError(f"shape {image.shape}, dtype {image.dtype}")
    return image


class _LoadAndPad:
    """The grain map: image index -> {"image": (C, C, 3) uint8 canvas, its resize tables, "ok": bool}.
    An image larger than the canvas is resized on the host and given identity tables; failures are zeros."""

    def __init__(self, load: Callable[[int], np.ndarray], size: int):
        self.load, self.size = load, size
        self.side, self.taps = canvas_side(size), resize_taps(size)

    def _item(self, image: np.ndarray, ok: bool) -> dict:
        height, width = image.shape[:2]
        if max(height, width) > self.side:  # (S, S) after the host resize: identity tables, within the band
            return self._item(resize_crop(image, self.size), ok)
        new_h, new_w = shortest_edge_size(height, width, self.size)
        rows = resize_tables(height, new_h, self.size, self.taps, self.side)
        cols = resize_tables(width, new_w, self.size, self.taps, self.side)
        if rows is None or cols is None:
            return self._item(resize_crop(image, self.size), ok)
        canvas = np.zeros((self.side, self.side, 3), np.uint8)
        canvas[:height, :width] = image
        return {"image": canvas, "rows_start": rows[0], "rows_coef": rows[1], "cols_start": cols[0],
                "cols_coef": cols[1], "ok": np.bool_(ok)}

    def __call__(self, index: int) -> dict:
        try:
            return self._item(_checked(self.load(int(index))), True)
        except Exception:  # unreadable, truncated, missing: skipped and counted by the caller
            return self._item(np.zeros((self.size, self.size, 3), np.uint8), False)


def image_batches(
    load: Callable[[int], np.ndarray], indices: Sequence[int], *, size: int, batch_size: int, workers: int,
    device_resize: bool = False,
) -> Iterator[dict]:
    """Batches of `indices`, in order, decoded by `workers` threads ahead of the consumer (grain):
    {"image": (b, S, S, 3) uint8, "ok": (b,) bool}, resized on the host; with `device_resize`,
    {"image": (b, C, C, 3) uint8 canvases, "rows_start"/"cols_start": (b, S) int32,
    "rows_coef"/"cols_coef": (b, S, K) int32, "ok"}, of which `towers.image.device_resize_crop` of the
    first five gives the same (b, S, S, 3) images."""
    import grain

    transform = (_LoadAndPad if device_resize else _LoadAndResize)(load, size)
    dataset = grain.MapDataset.source(list(map(int, indices))).map(transform)
    # per-image parallelism: the threads decode single images ahead, then they are batched in order
    options = grain.ReadOptions(num_threads=workers, prefetch_buffer_size=max(2 * batch_size, 4 * workers))
    return iter(dataset.to_iter_dataset(options).batch(batch_size, drop_remainder=False))
