"""`sedino demo`: the parser of the offline end-to-end run (the run itself is sedino_jax.demo)."""

from __future__ import annotations

import argparse
import dataclasses

from sedino_jax.cli.encode import add_preset_argument
from sedino_jax.cli.env import ENV_SUITES

# every suite; the demo refuses, before any work, one the scripted expert does not cover
# (policies.collect.check_expert), as it collects expert demonstrations
SUITES = ENV_SUITES


def register(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser(
        "demo",
        help="offline end-to-end run: worlds, aligner training, segmentation mIoU, heat maps, "
        "policies; writes DIR/report.html",
    )
    demo.add_argument("--out", default="demo_out", metavar="DIR", help="output directory (default demo_out)")
    demo.add_argument(
        "--quick", action="store_true", help="smaller settings (about 3 minutes on 2 CPU cores)"
    )
    demo.add_argument("--suite", choices=SUITES, default="goal")
    demo.add_argument("--num-envs", type=int, default=10, help="worlds rolled out in parallel (default 10)")
    demo.add_argument(
        "--episodes-per-task",
        type=int,
        metavar="K",
        help="held-out episodes of every task per policy (default 1 with --quick, else 2)",
    )
    demo.add_argument(
        "--demos-per-task",
        type=int,
        metavar="K",
        help="expert demonstrations per task (default 1 with --quick, else 3)",
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument(
        "--dinov2",
        metavar="CKPT",
        help="DINOv2 checkpoint (default: $SEDINO_HOME/dinov2-b14-reg, else random towers)",
    )
    demo.add_argument(
        "--clip", metavar="CKPT", help="CLIP checkpoint (default: $SEDINO_HOME/clip-b16, else random towers)"
    )
    demo.add_argument(
        "--aligner",
        metavar="CKPT",
        help="an aligner φ to evaluate beside the trained one (default: $SEDINO_HOME/aligner)",
    )
    demo.add_argument(
        "--size",
        type=int,
        help="render and DINOv2 input side for segmentation and heat maps, a multiple of 14 "
        "in 56..224 (default 112 with --quick, else 224)",
    )
    add_preset_argument(demo)
    demo.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from sedino_jax.demo import DemoOptions, run_demo

    options = DemoOptions(**{f.name: getattr(args, f.name) for f in dataclasses.fields(DemoOptions)})
    return run_demo(options)
