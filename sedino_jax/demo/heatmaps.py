"""Stage 3 of the demo: the SeDINO encoder on one held-out frame, per tag the dense similarity and the weights
of the head it selects."""

from __future__ import annotations

from pathlib import Path

from sedino_jax.demo.inputs import Settings


def stage_heatmaps(
    args,
    settings: Settings,
    out: Path,
    dino,
    clip,
    phi,
    summary: dict,
    figures: dict,
    random_label: bool,
    worlds: dict,
) -> None:
    """SeDINO on one held-out frame for its task's instruction: per tag the dense similarity and the selected
    head's weights (`SedinoEncoder`, trained φ)."""
    import numpy as np

    from sedino_jax.encoder.encoder import SedinoEncoder

    samples, instructions = worlds["samples"], worlds["instructions"]
    # every task's render encoded at once; shown: the first whose tags select the most distinct heads
    encoder = SedinoEncoder(dino, clip, phi, image_size=settings.size)
    count = min(len(samples), len(instructions))
    frames = np.stack([np.asarray(samples[i].image) for i in range(count)])  # (N, S, S, 3) uint8
    batch = encoder(frames, [instructions[i] for i in range(count)])
    distinct = [
        len(set(batch.head[i, : len(batch.tags[i])].tolist())) + 0.5 * (len(batch.tags[i]) >= 2)
        for i in range(count)
    ]
    index = int(np.argmax(distinct))
    task = index % len(instructions)
    frame, instruction = frames[index], instructions[task]
    encoded = encoder(frame[None], [instruction])
    print(f"[3/4] encoder: {instruction!r} on render {samples[index].id}: tags {encoded.tags[0]}")
    rows = []
    for j, tag in enumerate(encoded.tags[0]):
        head, margin = int(encoded.head[0, j]), float(encoded.margin[0, j])
        dense = np.asarray(encoded.dense_similarity[0, j])
        weights = np.asarray(encoded.weights[0, j])
        print(
            f"      {tag!r}: head {head} (margin {margin:.4f}); cos(v_p, φ(t)) in "
            f"[{dense.min():+.3f}, {dense.max():+.3f}]"
        )
        rows.append(
            {
                "tag": tag,
                "head": head,
                "margin": margin,
                "similarities": [float(s) for s in encoded.similarities[0, j]],
                "dense_similarity_range": [float(dense.min()), float(dense.max())],
                "dense_similarity": np.round(dense, 5).tolist(),
                "head_weights": np.round(weights, 5).tolist(),
            }
        )
    summary["heatmaps"] = {
        "render": samples[index].id,
        "task": task,
        "instruction": instruction,
        "tags": rows,
        "features_shape": list(encoded.features.shape),
        "aligner": "trained",
    }
    from sedino_jax.demo import figures as figs

    figures["heatmaps"] = figs.heatmaps_figure(frame, instruction, rows, random_label)
