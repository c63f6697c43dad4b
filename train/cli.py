"""`sedino train ...`: the trainers' subcommands.

`register(subparsers)` adds the `train` parser; each module named in `TRAIN_MODULES` then adds its own
trainer to `train`'s subparsers through a `register_train(train_subparsers)` function (this module adds
`aligner`). To add a trainer, write `register_train` in its module and append the module's name here.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

# modules exposing `register_train(train_subparsers)`, in the order `sedino train --help` lists them
TRAIN_MODULES = ["train.cli", "train.policy"]


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser("train", help="train the aligner φ (and other trainers)",
                                  description="Trainers. `sedino train TRAINER --help` for each.")
    trainers = train.add_subparsers(dest="trainer", metavar="TRAINER", required=True)
    for name in TRAIN_MODULES:
        importlib.import_module(name).register_train(trainers)


def register_train(trainers: argparse._SubParsersAction) -> None:
    p = trainers.add_parser(
        "aligner", help="train φ with symmetric InfoNCE on image–caption pairs (cached tower features)",
        description="Train the aligner φ (CLIP text -> DINOv2) with max-score head selection and symmetric "
        "InfoNCE, on features extracted once and cached. SRC: coco:ROOT[:split] | jsonl:FILE | sim[:suite].")
    p.add_argument("--data", required=True, metavar="SRC", help="training pairs")
    p.add_argument("--val-data", metavar="SRC",
                   help="validation pairs (default: hold out val_fraction of the training images)")
    p.add_argument("--dinov2", metavar="CKPT",
                   help="DINOv2 checkpoint (sedino convert dinov2; default $SEDINO_HOME/dinov2-b14-reg)")
    p.add_argument("--clip", metavar="CKPT",
                   help="CLIP checkpoint (sedino convert clip; default $SEDINO_HOME/clip-b16)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory")
    p.add_argument("--config", metavar="FILE.py", help="a Python file with get_config()")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (repeatable), e.g. --set schedule=cosine")
    p.add_argument("--steps", type=int, help="train steps (default: epochs × pairs // batch size)")
    p.add_argument("--batch-size", type=int, metavar="B", help="pairs per step (default 128)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 1e-4)")
    p.add_argument("--act", choices=("gelu", "tanh"), help="φ's activation (default gelu)")
    p.add_argument("--image-size", type=int, help="DINOv2 input side, a multiple of 14 (default 448)")
    p.add_argument("--seed", type=int, help="data order and φ initialisation (default 123)")
    p.add_argument("--preset", choices=("default", "throughput"),
                   help="tower numerics for extraction (throughput: bf16, split q/k/v, bf16 residual)")
    p.add_argument("--resume", action="store_true", help="continue from OUT's latest complete checkpoint")
    p.add_argument("--json", metavar="FILE", help="write the run's summary as JSON")
    p.set_defaults(func=_train_aligner)


def build_config(args: argparse.Namespace):
    """Defaults <- --config FILE <- --set KEY=VALUE <- flags."""
    import dataclasses

    from train.config import apply_overrides, get_config, load_config_file, validate

    config = load_config_file(args.config) if args.config else get_config()
    config = apply_overrides(config, args.set)
    flags = {"data": args.data, "val_data": args.val_data, "dinov2": args.dinov2, "clip": args.clip,
             "out": args.out, "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
             "act": args.act, "image_size": args.image_size, "seed": args.seed, "preset": args.preset}
    config = dataclasses.replace(config, **{k: v for k, v in flags.items() if v is not None})
    from sedino_jax.home import default_checkpoint

    for family in ("dinov2", "clip"):  # unset by flags and config: the checkpoint installed in $SEDINO_HOME
        if not getattr(config, family) and default_checkpoint(family):
            config = dataclasses.replace(config, **{family: default_checkpoint(family)})
    validate(config)
    return config


def _train_aligner(args: argparse.Namespace) -> int:
    from train.run import train_aligner

    report = train_aligner(build_config(args), resume=args.resume)
    r1, r5 = report["recall@1"], report["recall@5"]
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"{report['steps']} steps in {report['seconds']:.1f} s: final loss {fmt(report['final_loss'])}, "
          f"val loss {fmt(report['val_loss'])}, recall@1 i2t {fmt(r1['image_to_text'])} "
          f"t2i {fmt(r1['text_to_image'])}, recall@5 i2t {fmt(r5['image_to_text'])} "
          f"t2i {fmt(r5['text_to_image'])}; {report['images_skipped']} image(s) skipped")
    print(f"φ written to {report['checkpoint']} (use it as --aligner)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0
