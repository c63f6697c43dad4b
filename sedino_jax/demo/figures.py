"""The demo's pictures (matplotlib, Agg): each returns PNG (or GIF) bytes, with a legend or colour bar, and
says "random weights" on the picture when the towers have them."""

from __future__ import annotations

import io
import json
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

RANDOM_NOTE = "random weights: untrained towers (no converted checkpoints)"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    plt = _plt()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()


def _stamp(fig, random_label: bool, top: bool = False, note: str = RANDOM_NOTE) -> None:
    """A red line at the foot (or the top) of the figure when the towers have random weights."""
    if random_label:
        fig.text(
            0.5,
            0.995 if top else 0.005,
            note,
            ha="center",
            va="top" if top else "bottom",
            color="#b00020",
            fontsize=10,
            fontweight="bold",
        )


def _legend_handles(colours: np.ndarray, names: Sequence[str], present: Sequence[int]):
    from matplotlib.patches import Patch

    return [Patch(facecolor=colours[c] / 255.0, edgecolor="k", lw=0.3, label=names[c]) for c in present]


# ------------------------------------------------------------------------------------------ worlds
def worlds_figure(samples, instructions: Sequence[str], tags: Sequence[Sequence[str]], dataset) -> bytes:
    """Renders (top) and their ground-truth object labels (bottom), titled with instruction and tags."""
    from eval.metrics import class_colours, colourise

    plt = _plt()
    n = len(samples)
    cols = min(4, n)
    rows = 2 * int(np.ceil(n / cols))
    names = dataset.display_names()
    colours = class_colours(len(names))
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 3.0 * rows + 0.8), squeeze=False)
    present: set[int] = set()
    for k, sample in enumerate(samples):
        r, c = 2 * (k // cols), k % cols
        task = k % len(instructions)
        axes[r, c].imshow(sample.image)
        title = "\n".join(textwrap.wrap(instructions[task], 34))
        axes[r, c].set_title(f"task {task}: {title}", fontsize=8)
        axes[r + 1, c].imshow(colourise(sample.label, len(names)))
        axes[r + 1, c].set_title("tags: " + " | ".join(tags[task]), fontsize=8)
        present |= {int(v) for v in np.unique(sample.label) if v < len(names)}
    for ax in axes.ravel():
        ax.axis("off")
    fig.legend(
        handles=_legend_handles(colours, names, sorted(present)),
        loc="lower center",
        ncol=min(9, len(present)),
        fontsize=8,
        frameon=False,
        title="ground-truth classes",
    )
    fig.suptitle(
        "held-out MJX worlds: agent-view render (top), renderer's object labels (bottom)", fontsize=11
    )
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    return _png(fig)


# ------------------------------------------------------------------------------------------ aligner
def aligner_curves(metrics_path: Path, random_label: bool) -> bytes:
    """Training and validation InfoNCE loss, and validation recall@1, against steps."""
    plt = _plt()
    rows = [json.loads(line) for line in Path(metrics_path).read_text().splitlines() if line.strip()]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="train", lw=1.3)
    val = [r for r in rows if "val_loss" in r]
    if val:
        ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="validation", ms=4)
        bx.plot([r["step"] for r in val], [r["recall@1_i2t"] for r in val], "o-", label="image → text")
        bx.plot([r["step"] for r in val], [r["recall@1_t2i"] for r in val], "s-", label="text → image")
    ax.set(xlabel="step", ylabel="InfoNCE loss", title="aligner φ: loss")
    bx.set(xlabel="step", ylabel="recall@1", title="aligner φ: validation retrieval", ylim=(0, 1.02))
    for a in (ax, bx):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    _stamp(fig, random_label)
    fig.tight_layout(rect=(0, 0.05 if random_label else 0, 1, 1))
    return _png(fig)


VOCAB_TITLES = {"class_names": "class names", "captions": "training captions"}


def miou_bars(seg: dict, methods: Sequence[str], random_label: bool) -> bytes:
    """mIoU per vocabulary and method (groups) and aligner (bars)."""
    plt = _plt()
    phis = [k for k in seg if k.endswith("_aligner")]
    vocabs = list(seg[phis[0]]["vocabularies"])
    groups = [(v, m) for v in vocabs for m in methods]
    fig, ax = plt.subplots(figsize=(8, 3.9))
    width = 0.8 / len(phis)
    for i, phi in enumerate(phis):
        values = [seg[phi]["vocabularies"][v][m]["mIoU"] or 0.0 for v, m in groups]
        xs = np.arange(len(groups)) + (i - (len(phis) - 1) / 2) * width
        bars = ax.bar(xs, values, width, label=phi.replace("_aligner", " φ"))
        ax.bar_label(bars, fmt="%.1f", fontsize=8)
    ax.set_xticks(range(len(groups)), [f"{m}\n{VOCAB_TITLES.get(v, v)}" for v, m in groups], fontsize=9)
    ax.set_ylabel("mIoU (%)")
    ax.set_title(f"sim segmentation, {seg['images']} held-out renders")
    ax.legend(fontsize=8, title="aligner")
    ax.grid(axis="y", alpha=0.3)
    _stamp(fig, random_label)
    fig.tight_layout(rect=(0, 0.05 if random_label else 0, 1, 1))
    return _png(fig)


def segmentation_panels(
    samples, dataset, predictions: Path, phis: Sequence[str], vocabs: Sequence[str], random_label: bool
) -> bytes:
    """Per render: image | ground truth | the sedino method's labels for each vocabulary and φ."""
    from PIL import Image

    from eval.metrics import class_colours, colourise

    plt = _plt()
    names = dataset.display_names()
    colours = class_colours(len(names))
    cols = 2 + len(phis) * len(vocabs)
    fig, axes = plt.subplots(
        len(samples), cols, figsize=(2.5 * cols, 2.9 * len(samples) + 1.2), squeeze=False
    )
    present: set[int] = set()
    for r, sample in enumerate(samples):
        panels = [("image", sample.image), ("ground truth", colourise(sample.label, len(names)))]
        present |= {int(v) for v in np.unique(sample.label) if v < len(names)}
        for vocab in vocabs:
            for phi in phis:
                path = predictions / f"{phi}_aligner" / vocab / "sedino" / f"{sample.id}.png"
                pred = np.asarray(Image.open(path))
                present |= {int(v) for v in np.unique(pred) if v < len(names)}
                panels.append((f"{phi} φ, {VOCAB_TITLES.get(vocab, vocab)}", colourise(pred, len(names))))
        for c, (title, picture) in enumerate(panels):
            axes[r, c].imshow(picture)
            axes[r, c].set_title(title, fontsize=8)
            axes[r, c].axis("off")
    fig.legend(
        handles=_legend_handles(colours, names, sorted(present)),
        loc="lower center",
        ncol=min(9, len(present)),
        fontsize=8,
        frameon=False,
    )
    fig.suptitle("sedino segmentation of held-out renders", fontsize=11, y=0.97)
    _stamp(fig, random_label, top=True)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95), h_pad=1.5)
    return _png(fig)


# ------------------------------------------------------------------------------------------ heat maps
def heatmaps_figure(frame: np.ndarray, instruction: str, rows: Sequence[dict], random_label: bool) -> bytes:
    """Per tag: the frame, cos(v_p, φ(t)) over the patches and the selected head's weights, with bars."""
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 3.4 * len(rows) + 0.6), squeeze=False)
    h, w = frame.shape[:2]
    for r, row in enumerate(rows):
        dense, weights = np.asarray(row["dense_similarity"]), np.asarray(row["head_weights"])
        axes[r, 0].imshow(frame)
        axes[r, 0].set_title(f"tag {r}: {row['tag']!r}", fontsize=10)
        im = axes[r, 1].imshow(dense, cmap="coolwarm", extent=(0, w, h, 0), interpolation="nearest")
        axes[r, 1].imshow(frame, alpha=0.25, extent=(0, w, h, 0))
        axes[r, 1].set_title(f"cos(v_p, φ({row['tag']}))", fontsize=10)
        fig.colorbar(im, ax=axes[r, 1], fraction=0.046, pad=0.04, label="cosine")
        im = axes[r, 2].imshow(weights, cmap="magma", extent=(0, w, h, 0), interpolation="nearest")
        axes[r, 2].imshow(frame, alpha=0.25, extent=(0, w, h, 0))
        axes[r, 2].set_title(
            f"selected head {row['head']} (margin {row['margin']:.3f}): weights", fontsize=10
        )
        fig.colorbar(im, ax=axes[r, 2], fraction=0.046, pad=0.04, label="weight (mean 1)")
        for ax in axes[r]:
            ax.axis("off")
    fig.suptitle(
        "\n".join(textwrap.wrap(f"SeDINO per-tag head selection for {instruction!r}", 90)), fontsize=11
    )
    _stamp(fig, random_label)
    fig.tight_layout(rect=(0, 0.04 if random_label else 0, 1, 0.95))
    return _png(fig)


# ------------------------------------------------------------------------------------------ policies
def success_bars(results: dict[str, dict], random_label: bool) -> bytes:
    """Success rate per policy with its 95% Wilson interval."""
    plt = _plt()
    names = list(results)
    rates = [results[n]["success_rate"] for n in names]
    # whiskers: the interval around the rate (clipped at 0 against rounding at rates of 0 or 1)
    lo = [max(0.0, results[n]["success_rate"] - results[n]["ci95"][0]) for n in names]
    hi = [max(0.0, results[n]["ci95"][1] - results[n]["success_rate"]) for n in names]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    four = len(names) == 4  # expert, cloned, state, random: the state bar green
    colours = ["#4c72b0", "#dd8452", "#55a868", "#8c8c8c"] if four else ["#4c72b0", "#dd8452", "#8c8c8c"]
    ticks = [f"{n}\n(privileged)" if results[n].get("privileged") else n for n in names]
    bars = ax.bar(ticks, rates, yerr=[lo, hi], capsize=5, color=colours[: len(names)])
    ax.bar_label(
        bars,
        labels=[f"{results[n]['successes']}/{results[n]['episodes']}" for n in names],
        fontsize=9,
        padding=2,
    )
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title("held-out episodes, every task")
    ax.grid(axis="y", alpha=0.3)
    _stamp(fig, random_label, note="cloned policy on random-weight towers")
    fig.tight_layout(rect=(0, 0.05 if random_label else 0, 1, 1))
    return _png(fig)


def bc_curve(losses_path: Path, random_label: bool) -> bytes:
    plt = _plt()
    rows = [json.loads(line) for line in Path(losses_path).read_text().splitlines() if line.strip()]
    steps, losses = [r["step"] for r in rows], [r["loss"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, losses, lw=0.8, alpha=0.5, label="per step")
    k = max(1, len(losses) // 20)
    smooth = np.convolve(losses, np.ones(k) / k, mode="valid")
    ax.plot(steps[k - 1 :], smooth, lw=1.8, label=f"mean of {k}")
    ax.set(xlabel="step", ylabel="masked MSE of action chunks", title="behaviour cloning", yscale="log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _stamp(fig, random_label, note="random-weight towers")
    fig.tight_layout(rect=(0, 0.05 if random_label else 0, 1, 1))
    return _png(fig)


def rollout_gif(
    runs: dict[str, dict], random_label: bool, worlds: int = 4, scale: int = 3, every: int = 2
) -> bytes:
    """One row per policy of its first `worlds` episodes (agent view, every `every`-th step, upscaled), each
    tile marked with its task and, once the episode is over, SUCCESS or FAIL."""
    from PIL import Image, ImageDraw

    first = next(iter(runs.values()))
    n = min(worlds, len(first["success"]))
    t_len, s = first["image"].shape[1], first["image"].shape[2] * scale
    label_w, strip = 70, 14
    width, height = label_w + n * s, len(runs) * (s + strip) + (16 if random_label else 0)
    frames = []
    for t in range(0, t_len, every):
        canvas = Image.new("RGB", (width, height), (255, 255, 255))
        draw = ImageDraw.Draw(canvas)
        for r, (name, run) in enumerate(runs.items()):
            top = r * (s + strip)
            draw.text((4, top + s // 2 - 6), name, fill=(0, 0, 0))
            for i in range(n):
                length = int(run["length"][i])
                image = run["image"][i, min(t, max(length - 1, 0))]
                tile = Image.fromarray(image).resize((s, s), Image.NEAREST)
                canvas.paste(tile, (label_w + i * s, top))
                status = f"task {int(run['task_id'][i])}"
                colour = (0, 0, 0)
                if t >= length:
                    status += " SUCCESS" if run["success"][i] else " FAIL"
                    colour = (0, 128, 0) if run["success"][i] else (176, 0, 32)
                draw.text((label_w + i * s + 2, top + s), status, fill=colour)
        if random_label:
            draw.text((4, height - 14), "cloned policy on random-weight towers", fill=(176, 0, 32))
        frames.append(canvas.quantize(colors=128, method=Image.Quantize.MEDIANCUT))
    buffer = io.BytesIO()
    frames[0].save(buffer, format="GIF", save_all=True, append_images=frames[1:], duration=100, loop=0)
    return buffer.getvalue()
