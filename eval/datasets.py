"""Segmentation benchmark readers: the layouts users have on disk, class names, label handling.

Every reader yields `Sample(id, image uint8 (H, W, 3), label uint8 (H, W))` with the protocol's label
handling already applied: 255 is ignored everywhere; `reduce_zero_label` datasets (voc20, context59,
ade20k) map 0 -> 255 and every other label l -> l - 1, as mmseg's `LoadAnnotations(reduce_zero_label=True)`;
voc21 and context60 keep 0 as their background class. `--root` is the folder holding the dataset's own
top folders (see `LAYOUTS`). The `sim` dataset renders held-out MJX scenes instead of reading files.

Class names live in `eval/classnames/<dataset>.txt` in the one class-name syntax: one class per line
(line i = label i after label handling), ';' between the synonyms of a class.
"""

from __future__ import annotations

import dataclasses
import glob
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.towers.prompts import load_class_names

IGNORE_INDEX = 255
CLASSNAMES_DIR = Path(__file__).parent / "classnames"
DATASETS = ("voc20", "voc21", "context59", "context60", "stuff", "cityscapes", "ade20k", "sim")

# The tree each --root must hold, shown when something is missing.
LAYOUTS = {
    "voc": """VOC2012/                          <- --root (VOCdevkit/VOC2012)
  JPEGImages/<id>.jpg
  SegmentationClass/<id>.png        (palette PNG, 0 = background, 1..20, 255 = boundary)
  ImageSets/Segmentation/val.txt    (one image id per line)""",
    "context": """VOC2010/                          <- --root (VOCdevkit/VOC2010)
  JPEGImages/<id>.jpg
  SegmentationClassContext/<id>.png (0 = background, 1..59; mmseg's Pascal Context conversion)
  ImageSets/SegmentationContext/val.txt""",
    "stuff": """coco_stuff164k/                   <- --root
  images/val2017/<id>.jpg
  annotations/val2017/<id>_labelTrainIds.png   (0..170, 255 = unlabeled; mmseg's conversion)""",
    "cityscapes": """cityscapes/                       <- --root
  leftImg8bit/val/<city>/<id>_leftImg8bit.png
  gtFine/val/<city>/<id>_gtFine_labelTrainIds.png   (0..18, 255 = ignore; cityscapesscripts' trainIds)""",
    "ade20k": """ADEChallengeData2016/             <- --root
  images/validation/<id>.jpg
  annotations/validation/<id>.png   (0 = other, 1..150)""",
}


@dataclasses.dataclass
class Sample:
    id: str
    image: np.ndarray  # (H, W, 3) uint8
    label: np.ndarray  # (H, W) uint8 after label handling; 255 = ignore


def dataset_class_names(name: str) -> list[list[str]]:
    """Synonyms per class of a benchmark, index = label value (`eval/classnames/<name>.txt`, read by
    `towers.prompts.load_class_names`)."""
    return load_class_names(CLASSNAMES_DIR / f"{name}.txt")


def reduce_zero_label(label: np.ndarray) -> np.ndarray:
    """mmseg's reduce_zero_label: 0 -> 255, l -> l - 1 (255 stays 255)."""
    label = np.asarray(label).astype(np.int32)
    out = label - 1
    out[label == 0] = IGNORE_INDEX
    out[label == IGNORE_INDEX] = IGNORE_INDEX
    return out.astype(np.uint8)


def read_image(path: str) -> np.ndarray:
    from sedino_jax.encoder.segmentation import load_image

    return load_image(path)


def read_label(path: str) -> np.ndarray:
    """A label PNG's values (palette indices for 'P' images), (H, W) uint8."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode not in ("P", "L", "I", "I;16"):
                raise SedinoError(f"{path}: a label map must be a single-channel or palette PNG, got mode "
                                  f"{im.mode} (colour-coded maps must be converted to class indices first)")
            label = np.asarray(im)
    except FileNotFoundError:
        raise SedinoError(f"{path}: no such label file") from None
    except OSError as error:
        raise SedinoError(f"cannot decode label map {path} ({error})") from None
    if label.max(initial=0) > 255:
        raise SedinoError(f"{path}: label values up to {label.max()} do not fit the 0..255 protocol")
    return label.astype(np.uint8)


def image_size(path: str) -> tuple[int, int]:
    """(H, W) from the file header, without decoding the pixels."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.height, im.width
    except (OSError, FileNotFoundError) as error:
        raise SedinoError(f"cannot read image {path} ({error})") from None


# --------------------------------------------------------------------------------------------- datasets
class SegDataset:
    """Base: `len`, `ids`, `size(i)` (H, W), `load(i) -> Sample`, `class_names` (synonyms per class),
    `has_background` (class 0 is background: scored by the constant background channel)."""

    name: str
    class_names: list[list[str]]
    has_background: bool = False

    def __len__(self) -> int:
        return len(self.ids)

    def size(self, index: int) -> tuple[int, int]:
        raise NotImplementedError

    def load(self, index: int) -> Sample:
        raise NotImplementedError

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def display_names(self) -> list[str]:
        return [names[0] for names in self.class_names]


class FileDataset(SegDataset):
    """Images and label PNGs listed by path; `label_fn` applies the protocol's label handling."""

    def __init__(self, name: str, ids: Sequence[str], images: Sequence[str], labels: Sequence[str],
                 class_names: list[list[str]], *, reduce_zero: bool, has_background: bool):
        self.name, self.ids = name, list(ids)
        self.images, self.labels = list(images), list(labels)
        self.class_names, self.has_background = class_names, has_background
        self.reduce_zero = reduce_zero
        self._sizes: dict[int, tuple[int, int]] = {}

    def size(self, index: int) -> tuple[int, int]:
        if index not in self._sizes:
            self._sizes[index] = image_size(self.images[index])
        return self._sizes[index]

    def load(self, index: int) -> Sample:
        image = read_image(self.images[index])
        label = read_label(self.labels[index])
        if label.shape != image.shape[:2]:
            raise SedinoError(f"{self.labels[index]}: label map {label.shape} and image "
                              f"{image.shape[:2]} ({self.images[index]}) differ in size")
        if self.reduce_zero:
            label = reduce_zero_label(label)
        return Sample(self.ids[index], image, label)


def _missing(name: str, layout: str, root: str, what: str) -> SedinoError:
    return SedinoError(f"{name}: {what} under --root {root}; expected the layout\n{LAYOUTS[layout]}")


def _check_root(name: str, layout: str, root: str | None) -> Path:
    if not root:
        raise SedinoError(f"{name} needs --root; expected the layout\n{LAYOUTS[layout]}")
    path = Path(root)
    if not path.is_dir():
        raise _missing(name, layout, root, "no such folder")
    return path


def _listed(name: str, layout: str, root: Path, split_file: str, image_dir: str, label_dir: str,
            label_suffix: str = ".png") -> tuple[list[str], list[str], list[str]]:
    split = root / split_file
    if not split.is_file():
        raise _missing(name, layout, str(root), f"no {split_file}")
    ids = [line.split()[0] for line in split.read_text().splitlines() if line.strip()]
    images = [str(root / image_dir / f"{i}.jpg") for i in ids]
    labels = [str(root / label_dir / f"{i}{label_suffix}") for i in ids]
    _check_files(name, layout, root, images, labels)
    return ids, images, labels


def _check_files(name: str, layout: str, root: Path, images: list[str], labels: list[str]) -> None:
    if not images:
        raise _missing(name, layout, str(root), "no images found")
    missing = [p for p in (*images, *labels) if not os.path.isfile(p)]
    if missing:
        shown = ", ".join(os.path.relpath(p, root) for p in missing[:3])
        raise _missing(name, layout, str(root), f"{len(missing)} listed files are missing ({shown}"
                       f"{', ...' if len(missing) > 3 else ''})")


def _globbed(name: str, layout: str, root: Path, image_glob: str, image_suffix: str,
             to_label: Callable[[str], str]) -> tuple[list[str], list[str], list[str]]:
    images = sorted(glob.glob(str(root / image_glob)))
    ids = [os.path.basename(p)[: -len(image_suffix)] for p in images]
    labels = [to_label(p) for p in images]
    _check_files(name, layout, root, images, labels)
    return ids, images, labels


def voc(root: str | None, background: bool) -> FileDataset:
    name = "voc21" if background else "voc20"
    path = _check_root(name, "voc", root)
    ids, images, labels = _listed(name, "voc", path, "ImageSets/Segmentation/val.txt", "JPEGImages",
                                  "SegmentationClass")
    return FileDataset(name, ids, images, labels, dataset_class_names(name), reduce_zero=not background,
                       has_background=background)


def context(root: str | None, background: bool) -> FileDataset:
    name = "context60" if background else "context59"
    path = _check_root(name, "context", root)
    ids, images, labels = _listed(name, "context", path, "ImageSets/SegmentationContext/val.txt",
                                  "JPEGImages", "SegmentationClassContext")
    return FileDataset(name, ids, images, labels, dataset_class_names(name), reduce_zero=not background,
                       has_background=background)


def stuff(root: str | None) -> FileDataset:
    path = _check_root("stuff", "stuff", root)
    ann = path / "annotations" / "val2017"
    ids, images, labels = _globbed(
        "stuff", "stuff", path, "images/val2017/*.jpg", ".jpg",
        lambda p: str(ann / (os.path.basename(p)[:-4] + "_labelTrainIds.png")))
    return FileDataset("stuff", ids, images, labels, dataset_class_names("stuff"), reduce_zero=False,
                       has_background=False)


def cityscapes(root: str | None) -> FileDataset:
    path = _check_root("cityscapes", "cityscapes", root)
    suffix = "_leftImg8bit.png"

    def to_label(p: str) -> str:
        city = os.path.basename(os.path.dirname(p))
        stem = os.path.basename(p)[: -len(suffix)]
        return str(path / "gtFine" / "val" / city / f"{stem}_gtFine_labelTrainIds.png")

    ids, images, labels = _globbed("cityscapes", "cityscapes", path, f"leftImg8bit/val/*/*{suffix}", suffix,
                                   to_label)
    return FileDataset("cityscapes", ids, images, labels, dataset_class_names("cityscapes"),
                       reduce_zero=False, has_background=False)


def ade20k(root: str | None) -> FileDataset:
    path = _check_root("ade20k", "ade20k", root)
    ann = path / "annotations" / "validation"
    ids, images, labels = _globbed("ade20k", "ade20k", path, "images/validation/*.jpg", ".jpg",
                                   lambda p: str(ann / (os.path.basename(p)[:-4] + ".png")))
    return FileDataset("ade20k", ids, images, labels, dataset_class_names("ade20k"), reduce_zero=True,
                       has_background=False)


# -------------------------------------------------------------------------------------------------- sim
SIM_CLASS_OF_OBJECT = {  # scene.OBJECT_NAMES -> a class of sim.txt (instances of one kind share a class)
    "background": "background", "table": "table", "robot": "robot", "bowl_1": "bowl", "bowl_2": "bowl",
    "mug": "mug", "box_1": "box", "box_2": "box", "plate": "plate", "basket": "basket", "cabinet": "cabinet",
}


def sim_object_lut() -> np.ndarray:
    """(len(OBJECT_NAMES),) uint8: renderer object id -> sim class label."""
    from sedino_jax.sim import scene

    names = [n[0] for n in dataset_class_names("sim")]
    unknown = [o for o in scene.OBJECT_NAMES if o not in SIM_CLASS_OF_OBJECT]
    if unknown:
        raise SedinoError(f"sim: scene objects {unknown} have no class in eval/datasets.SIM_CLASS_OF_OBJECT")
    return np.asarray([names.index(SIM_CLASS_OF_OBJECT[o]) for o in scene.OBJECT_NAMES], np.uint8)


def sim_vocabulary(suite: str) -> tuple[tuple[str, ...], list[list[str]], np.ndarray]:
    """(the renderer's object names by id, class names as synonym lists, (objects,) uint8 object id -> class
    label) of a suite's scenes: the hand-written suites' share sim.txt (`sim_object_lut`); a LIBERO suite's
    classes are its BDDL categories (`sim.libero_labels`)."""
    from sedino_jax.sim import libero

    if suite in libero.LIBERO_SUITES:
        from sedino_jax.sim import libero_labels

        return libero_labels.vocabulary(suite)
    from sedino_jax.sim import scene, tasks

    if suite not in tasks.SUITES:
        raise SedinoError(f"sim: unknown suite {suite!r}; expected one of "
                          f"{', '.join(tasks.SUITES + libero.LIBERO_SUITES)}")
    return scene.OBJECT_NAMES, dataset_class_names("sim"), sim_object_lut()


class SimDataset(SegDataset):
    """Held-out MJX renders: image i is `env.reset(PRNGKey(seed + i), task i % tasks)` of `suite`, seen
    from `camera` at size×size; the label is the renderer's per-pixel object id mapped through the suite's
    `sim_vocabulary` (hand-written suites: the scene's object names, the two bowls and the two boxes
    sharing a class each; LIBERO suites: one id per object and fixture instance, classed by its BDDL
    category). Deterministic per seed; the default seed keeps clear of the seeds training data is drawn
    from."""

    name = "sim"
    has_background = True

    def __init__(self, size: int = 224, count: int = 64, seed: int = 1_000_000, suite: str = "object",
                 camera: str = "agentview", chunk: int = 8):
        if count < 1:
            raise SedinoError(f"sim: count must be at least 1, got {count}")
        self.size_px, self.count, self.seed = int(size), int(count), int(seed)
        self.suite, self.camera, self.chunk = suite, camera, chunk
        self.object_names, self.class_names, self.lut = sim_vocabulary(suite)
        self.ids = [f"{suite}_{seed + i:08d}" for i in range(count)]
        self._rendered: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def render_chunk(self, start: int) -> dict[str, np.ndarray]:
        """Renders `chunk` worlds from index `start`: `sim.env.reset_renders`'s {'rgb', 'segmentation'}."""
        from sedino_jax.sim.env import reset_renders

        indices = np.arange(start, start + self.chunk, dtype=np.int32)
        return reset_renders(self.suite, self.camera, self.size_px, self.seed + indices, indices)

    def class_of(self, obj: str) -> str:
        """The class name (first synonym) of a scene object's label."""
        return self.class_names[int(self.lut[self.object_names.index(obj)])][0]

    def size(self, index: int) -> tuple[int, int]:
        return self.size_px, self.size_px

    def load(self, index: int) -> Sample:
        if index not in self._rendered:
            start = index - index % self.chunk
            out = self.render_chunk(start)
            for k in range(self.chunk):
                if start + k < self.count:
                    self._rendered[start + k] = (out["rgb"][k], self.lut[out["segmentation"][k]])
        image, label = self._rendered.pop(index)
        return Sample(self.ids[index], image, label)


def get_dataset(name: str, root: str | None = None, **sim_options) -> SegDataset:
    """A reader by benchmark name (see `DATASETS`); `sim_options` go to `SimDataset`."""
    if name in ("voc20", "voc21"):
        return voc(root, background=name == "voc21")
    if name in ("context59", "context60"):
        return context(root, background=name == "context60")
    if name == "stuff":
        return stuff(root)
    if name == "cityscapes":
        return cityscapes(root)
    if name == "ade20k":
        return ade20k(root)
    if name == "sim":
        return SimDataset(**sim_options)
    raise SedinoError(f"unknown dataset {name!r}; expected one of {', '.join(DATASETS)}")
