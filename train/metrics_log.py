"""The aligner trainer's metrics log: OUT/metrics.jsonl written a line at a time (with its TensorBoard
scalars), cut back to a restored step, and drawn as OUT/curves.png."""

from __future__ import annotations

import json
from pathlib import Path


def write_line(metrics_file, writer, line: dict, step: int) -> None:
    """One line to metrics.jsonl (flushed) and its scalars to TensorBoard."""
    metrics_file.write(json.dumps(line, allow_nan=False) + "\n")  # never a bare NaN in the log
    metrics_file.flush()
    for key, value in line.items():
        if key != "step":
            group = "val" if key.startswith(("val", "recall")) else "train"
            writer.add_scalar(f"{group}/{key}", value, step)


def truncate_metrics(path: Path, after_step: int) -> None:
    """Drop metric lines past the restored step (they belong to the interrupted tail)."""
    if not path.is_file():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip()
            and json.loads(line)["step"] <= after_step]
    path.write_text("".join(line + "\n" for line in keep))


def plot_curves(metrics_path: Path, out: Path) -> None:
    """curves.png: training loss and validation loss against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="train", lw=1.2)
    val = [r for r in rows if "val_loss" in r]
    if val:
        ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="validation", lw=1.5,
                ms=3)
    ax.set_xlabel("step")
    ax.set_ylabel("InfoNCE loss")
    ax.set_title("aligner φ training")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
