"""`sedino eval seg` (segmentation mIoU, mmseg's protocol) and `sedino eval policy` (closed-loop success):
the parsers and the printed results; the evaluations are eval/."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from eval.datasets import DATASETS
from eval.policy_results import DEFAULT_SEED, SUITE_CHOICES, policy_name
from sedino_jax.cli.env import ENV_SUITES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate: segmentation mIoU (seg), ...",
                                   description="Evaluations: seg, policy")
    sub = parser.add_subparsers(dest="eval_command", metavar="WHAT", required=True)
    _register_seg(sub)  # open-vocabulary segmentation mIoU
    _register_policy(sub)  # closed-loop policy success and smoothness


METHOD_CHOICES = ("sedino", "dino-aligner", "maskclip", "all")


def _register_seg(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "seg", help="segmentation mIoU on a benchmark (VOC, Context, COCO-Stuff, Cityscapes, ADE20K, sim)",
        description="Evaluate open-vocabulary segmentation with mmseg's IoU metric.")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--root", metavar="PATH", help="the dataset's folder (not needed for sim)")
    p.add_argument("--dinov2", metavar="CKPT", help="DINOv2 checkpoint (not needed for --method maskclip)")
    p.add_argument("--clip", metavar="CKPT", help="CLIP checkpoint (default: $SEDINO_HOME/clip-b16)")
    p.add_argument("--aligner", metavar="CKPT", help="aligner φ; without it a RANDOM one (warned)")
    p.add_argument("--act", choices=("gelu", "tanh"), default="gelu", help="activation of the random φ")
    p.add_argument("--method", choices=METHOD_CHOICES, default="sedino")
    p.add_argument("--preset", choices=("default", "throughput"), default="default",
                   help="compute preset: default (float32) or throughput (bf16 DINOv2 and CLIP)")
    p.add_argument("--size", type=int, default=448, help="short side (with --slide) or square side")
    p.add_argument("--slide", action="store_true", help="sliding windows over the short-side-resized image")
    p.add_argument("--crop", type=int, help="window side (default --size)")
    p.add_argument("--stride", type=int, help="window stride (default crop / 2)")
    p.add_argument("--pamr", action="store_true", help="PAMR refinement (10 iterations)")
    p.add_argument("--bg-clean", action="store_true", help="Talk2DINO background cleaning (DINOv2 methods)")
    p.add_argument("--background", type=float, default=0.55,
                   help="constant background score for datasets with a background class (default 0.55)")
    p.add_argument("--activation", choices=("sigmoid", "softmax"), default="sigmoid")
    p.add_argument("--templates", default="talk2dino", help="prompt templates: talk2dino, imagenet, simple")
    p.add_argument("--resize", choices=("bilinear", "bicubic"), default="bilinear",
                   help="image resampling (mmseg's protocol: bilinear)")
    p.add_argument("--threshold", type=float, default=0.0, help="sedino: minimum head-selection margin")
    p.add_argument("--batch", type=int, default=8, help="images per device per step")
    p.add_argument("--limit", type=int, metavar="N", help="evaluate the first N images only")
    p.add_argument("--save-predictions", metavar="DIR", help="one palette PNG of labels per image id")
    p.add_argument("--panels", metavar="DIR", help="image | ground truth | prediction PNGs")
    p.add_argument("--num-panels", type=int, default=8, help="how many panels (default 8)")
    p.add_argument("--json", metavar="OUT", help="metrics as JSON (percent)")
    p.add_argument("--markdown", metavar="OUT", help="the printed table as a Markdown file")
    p.add_argument("--sim-count", type=int, default=64, help="sim: number of renders")
    p.add_argument("--sim-seed", type=int, default=1_000_000, help="sim: first seed (held out)")
    p.add_argument("--sim-suite", default="object", choices=ENV_SUITES,
                   help="sim: the suite rendered (LIBERO's: classes named by their BDDL categories)")
    p.add_argument("--sim-size", type=int, default=224, help="sim: render side (<= 224)")
    p.set_defaults(func=_eval_seg)


def _loaded(args: argparse.Namespace, methods: list[str]):
    import warnings

    import jax.numpy as jnp

    from sedino_jax.encoder.aligner import random_aligner_for
    from sedino_jax.errors import SedinoError
    from sedino_jax.home import fill_defaults
    from sedino_jax.loading import load_aligner, load_clip, load_dinov2

    fill_defaults(args, required=("clip",))  # installed checkpoints for unset --dinov2/--clip/--aligner
    dtype = jnp.bfloat16 if args.preset == "throughput" else None
    need_dino = any(m != "maskclip" for m in methods)
    if need_dino and not args.dinov2:
        raise SedinoError(f"--method {args.method} needs --dinov2 CKPT")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        clip = load_clip(args.clip, dtype=dtype)
        dinov2 = load_dinov2(args.dinov2, preset=args.preset) if need_dino else None
        aligner = None
        if need_dino:
            aligner = (load_aligner(args.aligner) if args.aligner else
                       random_aligner_for(clip.config.projection_dim, dinov2.config.hidden_size, args.act))
    for warning in caught:
        print(f"warning: {warning.message}", file=sys.stderr)
    return dinov2, clip, aligner


def _eval_seg(args: argparse.Namespace) -> int:
    import os

    from eval.datasets import get_dataset
    from eval.metrics import markdown_table, write_json
    from eval.segmentation import METHODS, EvalConfig, build_method, evaluate, scored_classes
    from sedino_jax.errors import SedinoError
    from sedino_jax.io import check_writable, claim_output_dir

    if args.limit is not None and args.limit < 1:
        raise SedinoError(f"--limit must be at least 1, got {args.limit}")
    if args.stride is not None and args.stride < 1:
        raise SedinoError(f"--stride must be at least 1, got {args.stride}")
    for flag, value in (("--background", args.background), ("--threshold", args.threshold)):
        if not math.isfinite(value):
            raise SedinoError(f"{flag} must be a finite number, got {value}")
    outputs = (("--json", args.json, False), ("--markdown", args.markdown, False),
               ("--save-predictions", args.save_predictions, True), ("--panels", args.panels, True))
    for flag, path, folder in outputs:  # checked (and made) before any work
        if path is None:
            continue
        if folder:  # ours (marked), new or empty: a user's folder is refused, its PNGs never overwritten
            claim_output_dir(path, "eval-seg", resume=True, what=flag)
        else:
            check_writable(path, flag).parent.mkdir(parents=True, exist_ok=True)
    methods = list(METHODS) if args.method == "all" else [args.method]
    cfg = EvalConfig(size=args.size, slide=args.slide, crop=args.crop, stride=args.stride, pamr=args.pamr,
                     bg_clean=args.bg_clean, background=args.background, activation=args.activation,
                     templates=args.templates, resize_method=args.resize, threshold=args.threshold,
                     batch=args.batch)
    dataset = get_dataset(args.dataset, args.root, size=args.sim_size, count=args.sim_count,
                          seed=args.sim_seed, suite=args.sim_suite)
    dinov2, clip, aligner = _loaded(args, methods)
    results, payloads = [], []
    for name in methods:
        sub = lambda d, name=name: d and (os.path.join(d, name) if len(methods) > 1 else d)  # noqa: E731
        method = build_method(name, scored_classes(dataset, cfg), cfg, dinov2=dinov2, clip=clip,
                              aligner=aligner)
        out = evaluate(dataset, method, cfg, limit=args.limit, save_predictions=sub(args.save_predictions),
                       panels=sub(args.panels), num_panels=args.num_panels,
                       progress=not args.quiet)
        results.append((name, out.metrics))
        payloads.append(out.metrics.to_json(
            dataset.name, name, images_per_second=round(out.images_per_second, 3),
            seconds=round(out.seconds, 3), devices=out.devices,
            protocol=dict(size=cfg.size, slide=cfg.slide, crop=cfg.window, stride=cfg.step, pamr=cfg.pamr,
                          bg_clean=cfg.bg_clean, templates=str(cfg.templates), resize=cfg.resize_method,
                          background=cfg.background if dataset.has_background else None)))
        print(f"{dataset.name} {name}: mIoU {payloads[-1]['mIoU']} aAcc {payloads[-1]['aAcc']} "
              f"mAcc {payloads[-1]['mAcc']} ({out.metrics.images} images, {out.images_per_second:.1f} img/s)",
              file=sys.stderr)
    table = markdown_table(results, dataset.name)
    print(table)
    if args.markdown:
        with open(args.markdown, "w", encoding="utf-8") as f:
            f.write(table)
    if args.json:
        write_json(args.json, payloads[0] if len(payloads) == 1 else payloads)
    return 0


def _register_policy(evaluators: argparse._SubParsersAction) -> None:
    p = evaluators.add_parser(
        "policy",
        help="closed-loop success, episode length and smoothness of a policy in parallel worlds",
        description="Evaluate a trained policy (or the scripted expert / random actions) on the MJX suites.",
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", metavar="CKPT", help="`sedino train policy` output (OUT or OUT/policy)")
    who.add_argument("--policy", choices=("expert", "random"))
    who.add_argument("--remote", metavar="ws://HOST:PORT",
                     help="a policy served over openpi's websocket protocol (e.g. `sedino serve policy`)")
    p.add_argument("--suite", choices=SUITE_CHOICES, required=True)
    p.add_argument("--episodes", type=int, required=True, metavar="K", help="episodes per task")
    p.add_argument("--num-envs", type=int, default=64, metavar="N", help="worlds in parallel (default 64)")
    p.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        help=f"episode e uses PRNGKey(seed + e) (default {DEFAULT_SEED}, held out from collect's)",
    )
    p.add_argument("--json", metavar="OUT", help="results JSON; per-episode rows go to OUT.episodes.jsonl")
    p.add_argument("--video", metavar="OUT.gif", help="GIF of the first worlds of each suite (agentview)")
    p.add_argument("--video-worlds", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=None, help="cap on every task's step budget")
    p.add_argument("--plots", metavar="DIR", help="write results.md, success.png and trajectories.png here")
    p.add_argument(
        "--compare",
        nargs="*",
        default=[],
        metavar="JSON",
        help="earlier results files shown beside this one in --plots (e.g. other encoders)",
    )
    p.add_argument("--label", help="name of this policy in tables and plots (default: policy-<encoder>)")
    p.add_argument("--dinov2", metavar="CKPT", help="replace the DINOv2 checkpoint recorded in CKPT")
    p.add_argument("--clip", metavar="CKPT", help="replace the CLIP checkpoint recorded in CKPT")
    p.add_argument("--aligner", metavar="CKPT", help="replace the aligner checkpoint recorded in CKPT")
    _add_remote_options(p)
    p.set_defaults(func=_eval_policy)


# written out (policies.remote's constants; tests/test_serving.py checks them) so the parser imports nothing
REMOTE_EXECUTIONS, REMOTE_CONVENTIONS = ("first", "ensemble"), ("sedino", "libero")


def _add_remote_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("remote policies (--remote)")
    g.add_argument("--remote-batch", type=int, default=0, metavar="B",
                   help="worlds per request: 0 (default) sends all worlds in one batched message, 1 "
                        "one message per world over concurrent connections")
    g.add_argument("--execution", choices=REMOTE_EXECUTIONS, default=None,
                   help="run each returned chunk's first action (first) or ACT's temporal ensemble "
                        "(ensemble); default: what the server's metadata says, else first")
    g.add_argument("--ensemble-decay", type=float, default=None, help="m in exp(-m i) (default: server's)")
    g.add_argument("--replan-steps", type=int, default=0, metavar="K",
                   help="ask every K steps and run the chunk's first K actions (openpi's LIBERO client: 5); "
                        "default 0: ask every step")
    g.add_argument("--actions", choices=REMOTE_CONVENTIONS, default="sedino",
                   help="the server's actions: sedino (5-D dx dy dz dyaw grip) or libero (7-D dx dy dz droll "
                        "dpitch dyaw grip; roll and pitch dropped, with a warning)")
    g.add_argument("--state", choices=REMOTE_CONVENTIONS, default="sedino",
                   help="observation/state sent: sedino (12-D proprio) or libero (8-D: TCP position, "
                        "axis-angle, finger positions)")
    g.add_argument("--cameras", default=None, help="agentview,wrist or one of them (default: the server's)")
    g.add_argument("--image-size", type=int, default=None, help="rendered side (default: server's, else 224)")
    g.add_argument("--image-rotate", type=int, choices=(0, 180), default=0,
                   help="rotate frames before sending (openpi's LIBERO models expect 180)")
    g.add_argument("--send-size", type=int, default=None, help="resize frames (with padding) to this side")
    g.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each reply (default 30)")
    g.add_argument("--retries", type=int, default=2, help="resends after a timeout or dropped connection")


def _eval_policy(args: argparse.Namespace) -> int:
    from eval.policy import evaluate_policy, save_video, write_outputs
    from eval.tables import fmt as _fmt
    from sedino_jax.errors import SedinoError
    from sedino_jax.io import check_writable

    for flag, path in (("--json", args.json), ("--video", args.video)):
        if path and not Path(path).absolute().parent.is_dir():
            raise SedinoError(f"output folder {Path(path).parent} does not exist")
        if path:
            check_writable(path, flag)  # before any rollout: read-only mounts and /proc too
    if args.plots:
        check_writable(args.plots, "--plots", directory=True)
    if args.remote:
        result = _eval_remote(args)
    else:
        if args.checkpoint:
            from sedino_jax.policies.model import PolicyModel

            policy = PolicyModel.load(args.checkpoint, dinov2=args.dinov2, clip=args.clip,
                                      aligner=args.aligner)
        else:
            policy = args.policy
        result = evaluate_policy(
            policy,
            args.suite,
            episodes=args.episodes,
            num_envs=args.num_envs,
            seed=args.seed,
            max_steps=args.max_steps,
            record=args.video_worlds if args.video else 0,
            progress=not args.quiet,
        )
    frames = result.pop("_frames", None)
    for suite, b in result["suites"].items():
        for t, row in b["per_task"].items():
            print(
                f"{suite:8s} task {t:>2}: {row['success_rate']:.3f} over {row['episodes']:4d}  "
                f"{row['instruction']}"
            )
        lo, hi = b["ci95"]
        print(
            f"{suite}: success {b['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] over {b['episodes']} episodes, "
            f"mean length {b['mean_length']:.1f}, jerk {_fmt(b['jerk'], '.1f')}, "
            f"path {_fmt(b['path_length'])} m"
        )
    print(
        f"{policy_name(result)}: {result['episodes']} episodes, {result['steps_per_second']:.0f} env steps/s "
        f"on {result['device']}"
    )
    write_outputs(result, args.json, compare=args.compare, plots=args.plots, label=args.label)
    if args.json:
        print(f"wrote {args.json} and {Path(args.json).with_suffix('.episodes.jsonl')}")
    if args.video and frames:
        save_video(frames, args.video)
        print(f"wrote {args.video}")
    return 0


def _eval_remote(args: argparse.Namespace) -> dict:
    """evaluate_remote with the CLI's options; a server that fails mid-run still gets its partial result
    written (JSON and episode rows) before the error."""
    from eval.policy import write_outputs
    from eval.remote import RemoteEvalError, evaluate_remote
    from sedino_jax.errors import SedinoError

    cameras = None if args.cameras is None else [c.strip() for c in args.cameras.split(",") if c.strip()]
    try:
        return evaluate_remote(
            args.remote, args.suite, episodes=args.episodes, num_envs=args.num_envs, seed=args.seed,
            max_steps=args.max_steps, remote_batch=args.remote_batch, execution=args.execution,
            ensemble_decay=args.ensemble_decay, replan_steps=args.replan_steps, actions=args.actions,
            state=args.state, cameras=cameras, image_size=args.image_size, image_rotate=args.image_rotate,
            send_size=args.send_size, timeout=args.timeout, retries=args.retries,
            record=args.video_worlds if args.video else 0, progress=not args.quiet,
        )
    except RemoteEvalError as error:
        partial = error.partial
        partial.pop("_frames", None)
        where = "no --json given, so nothing was written"
        if args.json:
            write_outputs(partial, args.json, label=args.label)
            where = f"wrote the partial result to {args.json}"
        raise SedinoError(f"{error}; {where}") from None
