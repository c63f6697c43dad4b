"""Stage 2 of the demo: φ trained briefly on `sim` captions (`train.run.train_aligner`), then `sim`
segmentation of the held-out renders with the φ it started from and the trained one (and an installed φ),
for the `sedino` and `dino-aligner` methods, over two vocabularies."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from sedino_jax.demo.inputs import Settings, Weights

METHODS = ("sedino", "dino-aligner")
# What the summary keeps of the trainer's config.
CONFIG_KEYS = (
    "data", "steps", "batch_size", "lr", "image_size", "sim_worlds", "sim_image_size", "act", "seed"
)


def stage_aligner(
    args,
    settings: Settings,
    out: Path,
    weights: Weights,
    dino,
    clip,
    summary: dict,
    figures: dict,
    random_label: bool,
    worlds: dict,
) -> dict:
    """Train φ on sim captions (train.run.train_aligner), then sim mIoU with the initial and trained φ."""
    config = _aligner_config(args, settings, weights, out)
    phis = _train_phis(config, settings, out, weights, summary)
    dataset = worlds["dataset"]
    vocabularies = segmentation_vocabularies(dataset, config, settings.size)
    seg = {
        f"{phi_name}_aligner": _segment(dataset, phi_name, phi, vocabularies, dino, clip, out)
        for phi_name, phi in phis.items()
    }
    seg.update(_segmentation_facts(dataset, worlds["samples"], vocabularies, out))
    summary["segmentation"] = seg
    from sedino_jax.demo import figures as figs

    figures["aligner_curves"] = figs.aligner_curves(out / "aligner" / "metrics.jsonl", random_label)
    figures["miou"] = figs.miou_bars(seg, METHODS, random_label)
    figures["segmentation"] = figs.segmentation_panels(
        worlds["samples"][:3], dataset, out / "segmentation", list(phis), list(vocabularies), random_label
    )
    return phis


def _aligner_config(args, settings: Settings, weights: Weights, out: Path):
    """The trainer's config: sim captions of the suite, the demo's towers, a short run into OUT/aligner."""
    from train.config import AlignerTrainConfig

    steps = settings.train_steps
    return AlignerTrainConfig(
        # captions = the benchmark's class names in Talk2DINO's templates ("itap of a bowl."): the very text
        # the headline segmentation embeds its classes with, so φ is trained on what it is scored on (with
        # random towers the text tower cannot carry φ from "a black bowl" to the class name "bowl")
        data=f"sim:{args.suite}:templates",
        dinov2=weights.dinov2,
        clip=weights.clip,
        out=str(out / "aligner"),
        steps=steps,
        batch_size=32,
        lr=1e-3,
        image_size=settings.train_crop,
        seed=args.seed,
        preset=args.preset,
        sim_worlds=settings.train_worlds,
        sim_image_size=settings.train_render,
        sim_min_pixels=30,
        cache_dir=str(out / "aligner" / "features"),
        val_fraction=0.15,
        eval_every=max(1, steps // 4),
        log_every=10,
        save_every=steps,
        keep=1,
        workers=2,
        extract_batch=32,
        steps_per_call=50,
    )


def _train_phis(config, settings: Settings, out: Path, weights: Weights, summary: dict) -> dict:
    """φ trained; returns the φs to compare: "random" (the trainer's start), "trained" and "installed"."""
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.loading import load_aligner
    from train.run import train_aligner

    print(
        f"[2/4] aligner: training φ for {config.steps} steps on {config.data} captions "
        f"({settings.train_worlds} renders, object crops at {settings.train_crop}x{settings.train_crop})"
    )
    report = train_aligner(config, progress=True)
    trained = load_aligner(out / "aligner" / "aligner")
    # the trainer starts from Aligner.random(..., seed=config.seed): the "before" of the comparison
    initial = Aligner.random(
        trained.text_dim,
        trained.vision_dim,
        act=config.act,
        hidden_layers=config.hidden_layers,
        seed=config.seed,
    )
    phis = {"random": initial, "trained": trained}
    if weights.aligner:
        phis["installed"] = load_aligner(weights.aligner)
    summary["aligner_training"] = {**report, "config": {k: getattr(config, k) for k in CONFIG_KEYS}}
    print(
        f"      loss {_first_loss(out / 'aligner' / 'metrics.jsonl'):.3f} -> {report['final_loss']:.3f}; "
        f"val recall@1 image->text {report['recall@1']['image_to_text']}"
    )
    return phis


def _segment(dataset, phi_name: str, phi, vocabularies: dict, dino, clip, out: Path) -> dict:
    """One φ's metrics per vocabulary and method (label maps saved under OUT/segmentation), and its
    headline: the benchmark's protocol (its class names, Talk2DINO's templates), sedino method."""
    from eval.segmentation import build_method, evaluate

    block: dict[str, Any] = {"vocabularies": {}}
    for vocab, (classes, cfg) in vocabularies.items():
        results: dict[str, dict] = {}
        for method_name in METHODS:
            method = build_method(method_name, classes, cfg, dinov2=dino, clip=clip, aligner=phi)
            folder = out / "segmentation" / f"{phi_name}_aligner" / vocab / method_name
            result = evaluate(dataset, method, cfg, save_predictions=str(folder), progress=False)
            payload = result.metrics.to_json(dataset.name, method_name, seconds=round(result.seconds, 2))
            payload["predictions"] = str(folder.relative_to(out))
            results[method_name] = payload
        block["vocabularies"][vocab] = results
        print(
            f"      sim mIoU, {phi_name} φ, {vocab.replace('_', ' ')}: "
            + ", ".join(f"{m} {results[m]['mIoU']:.2f}" for m in METHODS)
        )
    block["methods"] = block["vocabularies"]["class_names"]
    block["mIoU"] = block["methods"]["sedino"]["mIoU"]
    block["method"] = "sedino"
    return block


def _segmentation_facts(dataset, samples, vocabularies: dict, out: Path) -> dict:
    """The ground-truth label PNGs (saved), the classes, each vocabulary's names and templates, and the
    protocol."""
    import numpy as np

    from sedino_jax.encoder.segmentation import label_image

    labels = out / "segmentation" / "ground_truth"
    labels.mkdir(parents=True, exist_ok=True)
    for sample in samples:
        label_image(np.asarray(sample.label)).save(labels / f"{sample.id}.png")
    cfg = vocabularies["class_names"][1]
    return {
        "images": len(dataset),
        "classes": dataset.display_names(),
        "ground_truth": str(labels.relative_to(out)),
        "vocabularies": {
            vocab: {
                "classes": classes,
                "templates": c.templates if isinstance(c.templates, str) else list(c.templates),
            }
            for vocab, (classes, c) in vocabularies.items()
        },
        "protocol": {
            "size": cfg.size,
            "slide": cfg.slide,
            "background": cfg.background,
            "activation": cfg.activation,
        },
    }


def segmentation_vocabularies(dataset, config, size: int) -> dict[str, tuple[list[list[str]], Any]]:
    """The classes each segmentation run scores, in the dataset's label order, and its protocol:
    "class_names": the benchmark's class-name file with Talk2DINO's templates (the standard protocol);
    "captions": per class the captions the aligner was trained on (e.g. "a black bowl; a white bowl"),
    as they are. A class the captions never name keeps its class names. The second shows what φ learned
    even where the text tower cannot carry it to new words (random weights)."""
    from eval.segmentation import EvalConfig, scored_classes
    from train.data import parse_source

    names_cfg = EvalConfig(size=size, batch=8)
    data = parse_source(config.data, config)  # the trainer's captions (its renders, compiled once)
    captions: dict[str, set[str]] = {}
    for image, caption in zip(data.pair_image, data.captions, strict=True):
        obj = data.image_names[int(image)].rsplit(":", 1)[1]
        captions.setdefault(dataset.class_of(obj), set()).add(caption)
    classes = scored_classes(dataset, names_cfg)
    caption_classes = [sorted(captions[names[0]]) if names[0] in captions else names for names in classes]
    return {
        "class_names": (classes, names_cfg),
        "captions": (caption_classes, dataclasses.replace(names_cfg, templates=("{}",))),
    }


def _first_loss(metrics_path: Path) -> float:
    first = metrics_path.read_text().splitlines()[0]
    return float(json.loads(first)["loss"])
