"""Segmentation metrics exactly as mmseg's `IoUMetric` computes them, tables and qualitative panels.

Per image, over the pixels whose label is not the ignore index (255):
    area_intersect[c] = #{pred == label == c}      area_pred[c]  = #{pred == c}
    area_label[c]     = #{label == c}              area_union[c] = area_pred + area_label - area_intersect
(values outside 0..C-1 fall out of every histogram, as `torch.histc(min=0, max=C-1)` drops them).
Summed over the dataset, then IoU = I / U, Acc = I / label per class; mIoU and mAcc are the means over
classes with NaN (a class absent from both prediction and ground truth, 0 / 0) skipped; aAcc = ΣI / Σlabel.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import numpy as np

IGNORE_INDEX = 255


@dataclasses.dataclass
class Areas:
    """Per-class pixel counts summed over images: intersect, union, pred, label (each (C,) int64)."""

    intersect: np.ndarray
    union: np.ndarray
    pred: np.ndarray
    label: np.ndarray

    @classmethod
    def zeros(cls, num_classes: int) -> Areas:
        return cls(*(np.zeros(num_classes, np.int64) for _ in range(4)))

    def __iadd__(self, other: Areas) -> Areas:
        for f in ("intersect", "union", "pred", "label"):
            setattr(self, f, getattr(self, f) + np.asarray(getattr(other, f), np.int64))
        return self

    @classmethod
    def from_stacked(cls, stacked: np.ndarray) -> Areas:
        """(4, C) rows intersect, union, pred, label -> Areas."""
        stacked = np.asarray(stacked, np.int64)
        return cls(stacked[0], stacked[1], stacked[2], stacked[3])


def intersect_and_union(pred: np.ndarray, label: np.ndarray, num_classes: int,
                        ignore_index: int = IGNORE_INDEX) -> Areas:
    """mmseg's `intersect_and_union` for one image (pred and label integer arrays of the same shape)."""
    pred, label = np.asarray(pred).reshape(-1), np.asarray(label).reshape(-1)
    if pred.shape != label.shape:
        raise ValueError(f"prediction {pred.shape} and label {label.shape} differ in size")
    keep = label != ignore_index
    pred, label = pred[keep].astype(np.int64), label[keep].astype(np.int64)

    def hist(x: np.ndarray) -> np.ndarray:
        x = x[(x >= 0) & (x < num_classes)]
        return np.bincount(x, minlength=num_classes)[:num_classes].astype(np.int64)

    inter = hist(pred[pred == label])
    area_pred, area_label = hist(pred), hist(label)
    return Areas(inter, area_pred + area_label - inter, area_pred, area_label)


@dataclasses.dataclass
class SegMetrics:
    """Dataset-level figures as fractions (0..1); `to_json` gives percent."""

    class_names: list[str]
    iou: np.ndarray  # (C,) NaN where U == 0
    acc: np.ndarray  # (C,) NaN where label == 0
    miou: float
    macc: float
    aacc: float
    images: int

    def to_json(self, dataset: str, method: str, **extra) -> dict:
        pct = lambda x: None if np.isnan(x) else round(float(x) * 100, 4)  # noqa: E731
        return {
            "dataset": dataset, "method": method, "images": int(self.images),
            "mIoU": pct(self.miou), "aAcc": pct(self.aacc), "mAcc": pct(self.macc),
            "per_class": {name: {"IoU": pct(i), "Acc": pct(a)}
                          for name, i, a in zip(self.class_names, self.iou, self.acc, strict=True)},
            **extra,
        }


def compute_metrics(areas: Areas, class_names: Sequence[str], images: int = 0) -> SegMetrics:
    """IoU / Acc per class, mIoU, mAcc (nan-means) and aAcc from summed areas, as mmseg."""
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = areas.intersect / areas.union.astype(np.float64)
        acc = areas.intersect / areas.label.astype(np.float64)
        aacc = areas.intersect.sum() / float(areas.label.sum()) if areas.label.sum() else float("nan")
    nanmean = lambda x: float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")  # noqa: E731
    return SegMetrics(list(class_names), iou, acc, nanmean(iou), nanmean(acc), float(aacc), images)


# --------------------------------------------------------------------------------------------- tables
def markdown_table(results: Sequence[tuple[str, SegMetrics]], dataset: str, per_class: bool = True) -> str:
    """One summary row per method (mIoU, aAcc, mAcc), then a per-class IoU table with a column per method;
    percentages with two decimals, "nan" for a class absent from both maps."""
    from eval.tables import fmt, markdown

    percent = lambda x: fmt(x, ".2f", scale=100, missing="nan")  # noqa: E731
    parts = [f"### {dataset}", "", markdown(
        ["method", "images", "mIoU", "aAcc", "mAcc"],
        [[method, m.images, percent(m.miou), percent(m.aacc), percent(m.macc)] for method, m in results],
        [False, True, True, True, True])]
    if per_class and results:
        names = results[0][1].class_names
        rows = [[name, *(percent(m.iou[c]) for _, m in results)] for c, name in enumerate(names)]
        parts += ["", markdown(["class", *(f"{method} IoU" for method, _ in results)], rows,
                               [False, *[True] * len(results)])]
    return "\n".join(parts) + "\n"


def write_json(path: str | os.PathLike, payload: dict | list) -> None:
    from sedino_jax.io import atomic_write_text

    atomic_write_text(path, json.dumps(payload, indent=2), what="results")


# --------------------------------------------------------------------------------------------- panels
def class_colours(num_classes: int) -> np.ndarray:
    """(num_classes + 1, 3) uint8: label c -> the VOC colour map of c + 1 (so class 0 is not black);
    the last row (index num_classes) is white for ignored pixels."""
    from sedino_jax.encoder.segmentation import palette

    colours = palette(num_classes + 2)[1 : num_classes + 2].copy()
    colours[num_classes] = 255
    return colours


def colourise(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """(H, W) labels (255 = ignore) -> (H, W, 3) uint8 colours."""
    labels = np.asarray(labels).astype(np.int64)
    index = np.where((labels >= 0) & (labels < num_classes), labels, num_classes)
    return class_colours(num_classes)[index]


def save_panel(path: str | os.PathLike, image: np.ndarray, label: np.ndarray, pred: np.ndarray,
               class_names: Sequence[str], title: str = "") -> None:
    """image | ground truth | prediction, with a legend of the classes present in either map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    num = len(class_names)
    colours = class_colours(num)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, picture, name in zip(axes, (image, colourise(label, num), colourise(pred, num)),
                                 ("image", "ground truth", "prediction"), strict=True):
        ax.imshow(picture)
        ax.set_title(name)
        ax.axis("off")
    present = sorted({int(c) for c in np.unique(np.concatenate([np.ravel(label), np.ravel(pred)]))
                      if 0 <= c < num})
    handles = [Patch(color=colours[c] / 255.0, label=class_names[c]) for c in present]
    handles.append(Patch(color=(1, 1, 1), label="ignored", ec="k"))
    fig.legend(handles=handles, loc="lower center", ncol=min(8, len(handles)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)
