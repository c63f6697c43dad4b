"""`sedino train aligner` and `sedino train policy`: the trainers' parsers (the training is train/)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# = sedino_jax.policies.encoders.NAMES, written out so that `sedino --help` does not import jax
ENCODER_CHOICES = ("clip", "dino", "sedino", "none", "state", "cnn")


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser("train", help="train the aligner φ (and other trainers)",
                                  description="Trainers. `sedino train TRAINER --help` for each.")
    trainers = train.add_subparsers(dest="trainer", metavar="TRAINER", required=True)
    _register_aligner(trainers)
    _register_policy(trainers)


def _register_aligner(trainers: argparse._SubParsersAction) -> None:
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

    from sedino_jax.home import default_checkpoint
    from train.config import apply_overrides, get_config, load_config_file, validate

    config = load_config_file(args.config) if args.config else get_config()
    config = apply_overrides(config, args.set)
    flags = {"data": args.data, "val_data": args.val_data, "dinov2": args.dinov2, "clip": args.clip,
             "out": args.out, "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
             "act": args.act, "image_size": args.image_size, "seed": args.seed, "preset": args.preset}
    config = dataclasses.replace(config, **{k: v for k, v in flags.items() if v is not None})
    for family in ("dinov2", "clip"):  # unset by flags and config: the checkpoint installed in $SEDINO_HOME
        if not getattr(config, family) and default_checkpoint(family):
            config = dataclasses.replace(config, **{family: default_checkpoint(family)})
    validate(config)
    return config


def _train_aligner(args: argparse.Namespace) -> int:
    from sedino_jax.io import check_writable
    from train.run import train_aligner

    if args.json:  # before any work, not after the training
        check_writable(args.json, "--json")
    report = train_aligner(build_config(args), resume=args.resume, progress=not args.quiet)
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


def _register_policy(trainers: argparse._SubParsersAction) -> None:
    p = trainers.add_parser(
        "policy",
        help="behaviour-clone a policy on CLIP / DINOv2 / SeDINO features from demonstrations",
        description="Behaviour cloning with action chunking on features of frozen towers, cached once.",
    )
    p.add_argument("--demos", required=True, metavar="DIR", help="`sedino collect` output")
    p.add_argument(
        "--encoder",
        choices=ENCODER_CHOICES,
        required=True,
        help="what the policy sees: frozen towers (clip, dino, sedino), none (proprioception and "
        "instruction only), state (PRIVILEGED simulator state: every object's position and yaw, the "
        "drawer), cnn (a convolutional encoder trained with the head)",
    )
    p.add_argument("--dinov2", metavar="CKPT", help="DINOv2 checkpoint (dino, sedino)")
    p.add_argument(
        "--clip", metavar="CKPT", help="CLIP checkpoint (text; clip images; default $SEDINO_HOME/clip-b16)"
    )
    p.add_argument("--aligner", metavar="CKPT", help="aligner φ (sedino; random φ with a warning without)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--resume", action="store_true", help="continue from OUT/state's latest checkpoint")
    p.add_argument("--json", metavar="FILE", help="write the run's report as JSON")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--horizon", type=int, default=8, help="actions per predicted chunk (H)")
    p.add_argument(
        "--execution",
        choices=("first", "ensemble"),
        default="ensemble",
        help="a temporal ensemble of the last H chunks (ACT's; the default), or each chunk's first action",
    )
    p.add_argument("--grid", type=int, default=4, help="patch tokens pooled to GRID x GRID")
    p.add_argument("--tower-size", type=int, default=224, help="DINOv2 input side (multiple of 14)")
    p.add_argument("--camera", default="agentview")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--bf16", action="store_true", help="towers in bfloat16 for the feature extraction")
    p.add_argument("--ema", type=float, default=0.999,
                   help="EMA decay of the weights that are saved and evaluated (0: off)")
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of each task's episodes held out for the validation loss (OUT/policy_best)")
    p.add_argument("--width", type=int, default=256, help="head width")
    p.add_argument("--mlp-dim", type=int, default=512, help="head MLP width")
    p.add_argument("--noise", type=float, default=0.0,
                   help="training input noise, in standard deviations of each input")
    p.add_argument("--cameras", metavar="CAM,CAM",
                   help="cameras a trained image encoder reads (e.g. agentview,wrist)")
    p.add_argument("--image-size", type=int, default=0, help="frame side of a trained image encoder")
    p.add_argument("--augment", metavar="shift:N",
                   help="random shift of the training frames by up to N pixels, per image (cnn default "
                   "shift:4; 'none' for none)")
    p.add_argument("--finetune-blocks", type=int, default=0, metavar="K",
                   help="dino, sedino: train the last K DINOv2 blocks (and φ for sedino) instead of caching "
                   "frozen features")
    p.add_argument("--encoder-lr", type=float, default=0.0,
                   help="learning rate of a trained encoder's params (cnn, fine-tuned blocks; 0: --lr)")
    p.add_argument("--encoder-options", metavar="JSON",
                   help='sizes of the cnn encoder, e.g. \'{"width": 0.25, "blocks": [1, 1, 1, 1]}\' '
                   "(fields of policies.cnn.CnnConfig; default ResNet-18)")
    p.set_defaults(func=_train_policy)


def _encoder_options(args: argparse.Namespace) -> dict:
    """encoder_options of a trained encoder from --encoder-options, --augment and --finetune-blocks."""
    from sedino_jax.errors import SedinoError

    try:
        options = json.loads(args.encoder_options) if args.encoder_options else {}
    except json.JSONDecodeError:
        options = None
    if not isinstance(options, dict):
        raise SedinoError(f"--encoder-options must be a JSON object, got {args.encoder_options!r}")
    if args.augment:  # the cnn encoder's default is shift:4
        from sedino_jax.policies.cnn import parse_augment

        parse_augment(args.augment)  # a clear error before anything loads
        options["augment"] = args.augment
    if args.finetune_blocks < 0:
        raise SedinoError(f"--finetune-blocks must be >= 0, got {args.finetune_blocks}")
    if args.finetune_blocks:
        if args.encoder not in ("dino", "sedino"):
            raise SedinoError(f"--finetune-blocks applies to --encoder dino or sedino, not {args.encoder}")
        options["finetune_blocks"] = args.finetune_blocks
    return options


def _train_policy(args: argparse.Namespace) -> int:
    from sedino_jax.home import fill_defaults
    from sedino_jax.io import check_writable
    from train.policy import PolicyTrainConfig, train_policy

    if args.json:  # before any work, not after the training
        check_writable(args.json, "--json")

    fill_defaults(args, required=("clip",))  # installed checkpoints for unset --dinov2/--clip/--aligner
    config = PolicyTrainConfig(
        demos=args.demos,
        out=args.out,
        encoder=args.encoder,
        dinov2=args.dinov2,
        clip=args.clip,
        aligner=args.aligner,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        horizon=args.horizon,
        execution=args.execution,
        grid=args.grid,
        tower_size=args.tower_size,
        camera=args.camera,
        seed=args.seed,
        save_every=args.save_every,
        bf16=args.bf16,
        ema=args.ema,
        val_fraction=args.val_fraction,
        width=args.width,
        mlp_dim=args.mlp_dim,
        noise=args.noise,
        cameras=tuple(c for c in (args.cameras or "").split(",") if c),
        image_size=args.image_size,
        encoder_options=_encoder_options(args),
        encoder_lr=args.encoder_lr,
    )
    report = train_policy(config, resume=args.resume, progress=not args.quiet)
    print(
        f"{report['steps']} steps ({report['start_step']} resumed) in {report['seconds']:.1f} s: loss "
        f"{report['first_loss']:.4f} -> {report['final_loss']:.4f}; policy written to {report['checkpoint']}"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps({k: v for k, v in report.items() if k != "losses"}, indent=2) + "\n"
        )
    return 0
