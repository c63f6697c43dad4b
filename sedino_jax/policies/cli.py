"""`sedino collect`: expert demonstrations with camera images, in the episode format of policies/data.py."""

from __future__ import annotations

import argparse
import json

from sedino_jax.policies.collect import SUITE_CHOICES


def register(subparsers) -> None:
    p = subparsers.add_parser("collect", help="collect expert demonstrations (images, proprio, actions)")
    p.add_argument("--suite", choices=SUITE_CHOICES, required=True)
    p.add_argument("--episodes-per-task", type=int, default=10, metavar="K")
    p.add_argument("--cameras", default="agentview,wrist", help="comma-separated (default agentview,wrist)")
    p.add_argument("--image-size", type=int, default=224, help="square image side, <= 224 (default 224)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--num-envs", type=int, default=32, help="worlds in parallel (default 32)")
    p.add_argument("--seed", type=int, default=0, help="episode e uses PRNGKey(seed + e) (default 0)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids per suite (default: all ten)")
    p.add_argument("--max-steps", type=int, default=None, help="cap on every task's step budget")
    p.add_argument("--shard-steps", type=int, default=1000, help="steps per episodes-NNNNN.npz shard")
    p.add_argument("--overwrite", action="store_true", help="replace demonstrations already in DIR")
    p.set_defaults(func=_collect)


def _ints(text: str | None, what: str) -> list[int] | None:
    from sedino_jax.errors import SedinoError

    if text is None:
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise SedinoError(f"{what} must be comma-separated integers, got {text!r}") from None


def _collect(args: argparse.Namespace) -> int:
    from sedino_jax.policies.collect import collect

    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    summary = collect(
        args.out,
        suite=args.suite,
        episodes_per_task=args.episodes_per_task,
        cameras=cameras,
        image_size=args.image_size,
        num_envs=args.num_envs,
        seed=args.seed,
        max_steps=args.max_steps,
        tasks_subset=_ints(args.tasks, "--tasks"),
        shard_steps=args.shard_steps,
        overwrite=args.overwrite,
    )
    for suite, per_task in summary["per_suite"].items():
        for t, row in per_task.items():
            print(
                f"{suite:8s} task {t:>2}: kept {row['kept']:4d} / {row['collected']:4d}  {row['instruction']}"
            )
    print(
        f"kept {summary['kept']} of {summary['collected']} episodes ({summary['failed']} failed) "
        f"in {args.out}; "
        f"{summary['steps_per_second']:.0f} env steps/s on {summary['device']}"
    )
    print(json.dumps({k: summary[k] for k in ("collected", "kept", "failed")}))
    return 0
