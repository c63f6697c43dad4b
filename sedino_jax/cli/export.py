"""`sedino export lerobot DEMOS OUT`: demonstrations of `sedino collect` as a LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse
import json

IMAGE_CHOICES = ("video", "png")
VCODEC_CHOICES = ("libsvtav1", "h264", "hevc")


def add_lerobot_options(p: argparse.ArgumentParser) -> None:
    """--images and --vcodec (shared with `sedino collect --format lerobot`)."""
    p.add_argument("--images", choices=IMAGE_CHOICES, default="video",
                   help="camera frames as mp4 videos (default, PyAV) or PNG `image` features in the parquet")
    p.add_argument("--vcodec", choices=VCODEC_CHOICES, default="libsvtav1",
                   help="video codec (default libsvtav1, as LeRobot; frames of at least 32 pixels a side)")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("export", help="export demonstrations to other tools' formats (lerobot)",
                                   description="Export demonstrations: lerobot")
    sub = parser.add_subparsers(dest="family", metavar="FORMAT", required=True)
    p = sub.add_parser("lerobot", help="a LeRobot v3.0 dataset (LeRobotDataset(repo_id, root=OUT) reads it)",
                       description="Write `sedino collect` demonstrations as a LeRobot v3.0 dataset: parquet "
                       "frames, mp4 videos (or PNG images), meta/info.json, tasks, episodes and stats. Needs "
                       'the lerobot extra (pip install "sedino-jax[lerobot]").')
    p.add_argument("demos", metavar="DEMOS", help="a `sedino collect` output folder (npz shards)")
    p.add_argument("out", metavar="OUT", help="the dataset's root folder (new or empty)")
    add_lerobot_options(p)
    p.add_argument("--overwrite", action="store_true", help="replace a LeRobot dataset already in OUT")
    p.set_defaults(func=_export_lerobot)


def _export_lerobot(args: argparse.Namespace) -> int:
    from sedino_jax.policies.lerobot import export_lerobot

    summary = export_lerobot(args.demos, args.out, images=args.images, vcodec=args.vcodec,
                             overwrite=args.overwrite)
    print(f"wrote a LeRobot v3.0 dataset of {summary['episodes']} episodes ({summary['frames']} frames, "
          f"{summary['tasks']} tasks, {summary['fps']} fps) to {summary['path']}")
    print(json.dumps({k: summary[k] for k in ("episodes", "frames", "tasks", "fps")}))
    return 0
