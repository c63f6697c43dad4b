"""`sedino env rollout` (a policy, N parallel worlds), `sedino env tasks`, `sedino env picture`, and
`sedino collect` (expert demonstrations in the episode format of policies/data.py)."""

from __future__ import annotations

import argparse
import json
import os

from sedino_jax.suite_names import ENV_SUITES, SUITE_CHOICES
from sedino_jax.suite_names import LIBERO as LIBERO_SUITES


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_env(subparsers)
    _register_collect(subparsers)


def _register_env(subparsers: argparse._SubParsersAction) -> None:
    env_parser = subparsers.add_parser("env", help="the MJX tabletop manipulation environment")
    env_sub = env_parser.add_subparsers(dest="env_command", metavar="ENV_COMMAND", required=True)

    rollout = env_sub.add_parser("rollout", help="evaluate a policy on a suite with N worlds in parallel")
    rollout.add_argument("--suite", choices=ENV_SUITES, required=True)
    rollout.add_argument("--num-envs", type=int, default=16, help="worlds stepped in parallel (default 16)")
    rollout.add_argument("--policy", choices=("expert", "random"), default="expert")
    rollout.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes in total, tasks round-robin (default: one round of --num-envs)",
    )
    rollout.add_argument("--seed", type=int, default=0)
    rollout.add_argument("--json", metavar="OUT", help="write success_rate, per_task, steps_per_second, ...")
    rollout.add_argument("--video", metavar="OUT.gif", help="GIF of the first worlds (agentview)")
    rollout.add_argument("--video-worlds", type=int, default=4)
    rollout.add_argument(
        "--demos",
        metavar="OUT.npz",
        help="save every episode's steps (images of --cameras, proprio, actions, valid mask, task ids, "
        "instructions, success)",
    )
    rollout.add_argument(
        "--cameras",
        default="agentview,wrist",
        help="comma list of cameras whose images --demos records ('none' for none; default agentview,wrist)",
    )
    rollout.add_argument(
        "--image-size", type=int, default=224, help="side of the --demos images in pixels, <= 224"
    )
    rollout.add_argument(
        "--max-steps", type=int, default=None, help="cap every task's step budget (default: the task's own)"
    )
    rollout.set_defaults(func=_rollout)

    picture = env_sub.add_parser("picture", help="save a grid of rendered worlds (RGB, segmentation, depth)")
    picture.add_argument("out", metavar="OUT.png")
    picture.add_argument("--suite", choices=(*ENV_SUITES, "all"), default="all")
    picture.add_argument("--worlds", type=int, default=8)
    picture.add_argument("--size", type=int, default=160, help="image side in pixels (<= 224)")
    picture.add_argument("--seed", type=int, default=0)
    picture.set_defaults(func=_picture)

    listing = env_sub.add_parser("tasks", help="print the tasks of a suite")
    listing.add_argument("--suite", choices=ENV_SUITES, required=True)
    listing.add_argument(
        "--json",
        action="store_true",
        help='print [{"task", "instruction", "goal"}] as JSON instead of a table',
    )
    listing.set_defaults(func=_tasks)

    coverage = env_sub.add_parser(
        "coverage", help="which tasks of a LIBERO suite the scripted expert covers (by their goals' kinds)"
    )
    coverage.add_argument("--suite", choices=LIBERO_SUITES, required=True)
    coverage.add_argument(
        "--json",
        action="store_true",
        help='print {"suite", "expert_suite", "scripted_goal_kinds", "tasks", "scripted", "per_task": '
        '[{"task", "instruction", "goal_kinds", "scripted"}]} as JSON instead of a table',
    )
    coverage.set_defaults(func=_coverage)


def _coverage(args: argparse.Namespace) -> int:
    from sedino_jax.policies import collect

    rows = collect.expert_coverage(args.suite)
    report = {
        "suite": args.suite,
        "expert_suite": args.suite in collect.LIBERO_EXPERT_SUITES,  # collect and eval run the expert on it
        "scripted_goal_kinds": list(collect.SCRIPTED_GOAL_KINDS),
        "tasks": len(rows),
        "scripted": sum(row["scripted"] for row in rows),
        "per_task": rows,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for row in rows:
        mark = "scripted" if row["scripted"] else "not scripted"
        print(f"{row['task']:2d}  {mark:12s}  {','.join(row['goal_kinds']):16s}  {row['instruction']}")
    print(
        f"{args.suite}: the expert scripts the goal kinds of {report['scripted']} of {report['tasks']} tasks "
        f"(it scripts {', '.join(collect.SCRIPTED_GOAL_KINDS)})"
    )
    return 0


def _tasks(args: argparse.Namespace) -> int:
    from sedino_jax.sim import libero, tasks

    if args.suite in libero.LIBERO_SUITES:
        rows = [
            {"task": i, "instruction": text, "goal": libero.goal_text(task)}
            for i, (task, text) in enumerate(
                zip(libero.suite_tasks(args.suite), libero.instructions(args.suite), strict=True)
            )
        ]
    else:
        rows = [
            {"task": i, "instruction": task.instruction, "goal": tasks.goal_text(task)}
            for i, task in enumerate(tasks.suite_tasks(args.suite))
        ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for row in rows:
        print(f"{row['task']:2d}  {row['instruction']}")
    return 0


def _picture(args: argparse.Namespace) -> int:
    from PIL import Image

    from sedino_jax.sim.picture import world_grid

    grid, lines = world_grid(args.suite, args.worlds, args.size, args.seed)
    Image.fromarray(grid).save(args.out)
    for line in lines:
        print(line)
    print(f"wrote {args.out} (per world: agentview RGB, wrist RGB, segmentation, depth)")
    return 0


def _check_output(path: str | None) -> None:
    """Before any work: OUT must be a writable file path (not a folder) in an existing folder."""
    from sedino_jax.errors import SedinoError
    from sedino_jax.io import check_writable

    if not path:
        return
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise SedinoError(f"output folder {folder!r} does not exist")
    check_writable(path, "output")  # a real try: read-only mounts and /proc are refused too


def _rollout(args: argparse.Namespace) -> int:
    from sedino_jax.sim import rollout
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    for path in (args.json, args.video, args.demos):
        _check_output(path)
    # every count and option is checked before the env is built and the episode compiled
    rollout.check_counts(args.num_envs, args.episodes, args.seed)
    cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip() and c.strip() != "none")
    cameras, image_size = rollout.check_cameras(cameras, args.image_size)
    record = rollout.check_int("--video-worlds", args.video_worlds, 1) if args.video else 0
    env = TabletopEnv(EnvConfig(suite=args.suite))
    result = rollout.evaluate(
        env,
        args.policy,
        num_envs=args.num_envs,
        episodes=args.episodes,
        seed=args.seed,
        record=record,
        demos=bool(args.demos),
        cameras=cameras,
        image_size=image_size,
        max_steps=args.max_steps,
        progress=not args.quiet,
    )
    summary = result.summary()
    for t, row in summary["per_task"].items():
        print(f"task {t:>2}: {row['success_rate']:.3f} over {row['episodes']:4d}  {row['instruction']}")
    print(
        f"{args.suite} / {args.policy}: success {summary['success_rate']:.3f} "
        f"over {summary['episodes']} episodes, "
        f"{summary['steps_per_second']:.0f} env steps/s on {summary['device']}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    if args.video and result.frames is not None:
        rollout.save_gif(result.frames, args.video)
        print(f"wrote {args.video}")
    if args.demos and result.demos is not None:
        rollout.save_demos(result.demos, args.demos)
        print(f"wrote {args.demos}")
    return 0


def _register_collect(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("collect", help="collect expert demonstrations (images, proprio, actions)")
    p.add_argument("--suite", choices=SUITE_CHOICES, required=True,
                   help="a suite the scripted expert covers (all four hand-written and "
                   "policies.collect.LIBERO_EXPERT_SUITES), or all (the hand-written four)")
    p.add_argument("--episodes-per-task", type=int, default=10, metavar="K")
    p.add_argument("--cameras", default="agentview,wrist",
                   help="comma-separated (default agentview,wrist); 'none': no images (the state is kept)")
    p.add_argument("--image-size", type=int, default=224, help="square image side, <= 224 (default 224)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--num-envs", type=int, default=32, help="worlds in parallel (default 32)")
    p.add_argument("--seed", type=int, default=0, help="episode e uses PRNGKey(seed + e) (default 0)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids per suite (default: all)")
    p.add_argument("--max-steps", type=int, default=None, help="cap on every task's step budget")
    p.add_argument("--shard-steps", type=int, default=1000, help="steps per episodes-NNNNN.npz shard")
    p.add_argument("--overwrite", action="store_true", help="replace demonstrations already in DIR")
    p.add_argument("--format", choices=("npz", "lerobot"), default="npz",
                   help="npz episode shards (default) or a LeRobot v3.0 dataset (the lerobot extra)")
    from sedino_jax.cli.export import add_lerobot_options

    add_lerobot_options(p)  # --images, --vcodec of --format lerobot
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

    cameras = [c.strip() for c in args.cameras.split(",") if c.strip() and c.strip() != "none"]
    if args.format == "lerobot":  # collect npz shards beside DIR, export them to DIR, drop the shards
        return _collect_lerobot(args, cameras)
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
        progress=not args.quiet,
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


def _collect_lerobot(args: argparse.Namespace, cameras: list[str]) -> int:
    import shutil
    import tempfile
    from pathlib import Path

    from sedino_jax.policies.lerobot import check_export_target

    out = Path(args.out)
    check_export_target(out, args.overwrite)  # before the collection, not after it
    out.absolute().parent.mkdir(parents=True, exist_ok=True)
    shards = tempfile.mkdtemp(prefix=f".{out.name}-npz-", dir=out.absolute().parent)
    try:
        npz = argparse.Namespace(**{**vars(args), "out": shards, "format": "npz", "overwrite": True})
        _collect(npz)
        from sedino_jax.cli.export import _export_lerobot

        return _export_lerobot(argparse.Namespace(demos=shards, out=args.out, images=args.images,
                                                  vcodec=args.vcodec, overwrite=args.overwrite))
    finally:
        shutil.rmtree(shards, ignore_errors=True)
