"""The demo's inputs: its settings (`--quick` or full), the options `sedino demo` hands it, every option
checked before any work, and the towers it runs (given, installed, or small random ones built once)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

HELD_OUT_RENDER_SEED = 1_000_000  # eval.datasets.SimDataset's default: clear of the training renders
HELD_OUT_EPISODE_SEED = 10_000  # eval.policy_results.DEFAULT_SEED: clear of the demonstrations' seeds
RANDOM_SOURCE = "random (sedino demo)"
DEMO_KIND = "demo"  # the owner marker of a demo's --out
# the sub-folders a re-run replaces, with the owner kind of the stage that writes each
DEMO_PARTS = {"aligner": "train-aligner", "policy": "train-policy", "policy_state": "train-policy",
              "demos": "collect"}
DEMO_FILES = ("summary.json", "report.html", "rollout.gif")
# The small random towers (width, depth, heads): fast on a CPU, the real architectures' code paths.
RANDOM_DINOV2 = dict(
    hidden_size=96,
    num_layers=4,
    num_heads=6,
    mlp_dim=384,
    num_register_tokens=4,
    pos_grid=16,
    origin="hf-registers",
    interpolate_antialias=True,
)
RANDOM_CLIP_TEXT = dict(width=64, mlp_dim=256, depth=2, num_heads=2)
RANDOM_CLIP_VISION = dict(image_size=32, patch_size=16, width=64, mlp_dim=256, depth=1, num_heads=2)
RANDOM_CLIP_PROJECTION = 64


@dataclasses.dataclass(frozen=True)
class Settings:
    """How big each part runs (`--quick` or the full demo)."""

    size: int  # held-out renders and DINOv2 input for segmentation and heat maps
    eval_images: int
    train_worlds: int
    train_render: int
    train_crop: int
    train_steps: int
    demos_per_task: int
    eval_per_task: int
    policy_image: int
    bc_steps: int
    max_steps: int | None  # cap on every task's step budget
    state_steps: int = 1500  # training steps of the privileged state policy


QUICK = Settings(
    size=112,
    eval_images=12,
    train_worlds=16,
    train_render=112,
    train_crop=56,
    train_steps=200,
    demos_per_task=1,
    eval_per_task=1,
    policy_image=56,
    bc_steps=200,
    max_steps=90,
    state_steps=600,
)
FULL = Settings(
    size=224,
    eval_images=40,
    train_worlds=64,
    train_render=128,
    train_crop=112,
    train_steps=600,
    demos_per_task=10,
    eval_per_task=2,
    policy_image=56,
    bc_steps=800,
    max_steps=120,
    state_steps=6000,
)


@dataclasses.dataclass
class DemoOptions:
    """What `sedino demo` was asked for (its flags; the parser is sedino_jax.cli.demo)."""

    out: str = "demo_out"
    quick: bool = False
    suite: str = "goal"
    num_envs: int = 10
    episodes_per_task: int | None = None  # default: the settings' (1 with quick, else 2)
    demos_per_task: int | None = None
    seed: int = 0
    dinov2: str | None = None
    clip: str | None = None
    aligner: str | None = None
    size: int | None = None  # default: the settings' (112 with quick, else 224)
    preset: str = "default"


@dataclasses.dataclass
class Weights:
    dinov2: str
    clip: str
    aligner: str | None
    kind: str  # "random" | "converted"
    note: str


def _check_int(name: str, value: int, lo: int, hi: int | None = None) -> None:
    from sedino_jax.errors import SedinoError

    if value < lo or (hi is not None and value > hi):
        expected = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise SedinoError(f"{name} must be {expected}, got {value}")


def check_inputs(args: DemoOptions) -> tuple[Settings, Path, Weights]:
    """Every flag checked before any work; returns the settings, the output folder and the weights."""
    from sedino_jax.errors import SedinoError

    base = QUICK if args.quick else FULL
    changes: dict[str, Any] = {}
    if args.suite == "all":
        raise SedinoError("the demo runs one suite; --suite all is not one")
    from sedino_jax.policies.collect import check_expert

    check_expert(args.suite)  # the demo collects expert demonstrations: a suite the expert covers
    from sedino_jax.sim.libero import LIBERO_SUITES

    if args.suite in LIBERO_SUITES:  # LIBERO's expert takes 100-220 steps a task: the tasks' own budgets
        changes["max_steps"] = None
    if args.size is not None:
        if args.size % 14 or not 56 <= args.size <= 224:
            raise SedinoError(
                f"--size must be a multiple of 14 in 56..224 (DINOv2 patches of 14; renders are "
                f"at most 224 pixels), got {args.size}"
            )
        changes["size"] = args.size
    for flag, key in (("--episodes-per-task", "eval_per_task"), ("--demos-per-task", "demos_per_task")):
        value = args.episodes_per_task if key == "eval_per_task" else args.demos_per_task
        if value is not None:
            _check_int(flag, value, 1, 100)
            changes[key] = value
    _check_int("--num-envs", args.num_envs, 1, 4096)
    _check_int("--seed", args.seed, 0, 2**31 - 1 - HELD_OUT_RENDER_SEED - 10_000)
    weights = resolve_weights(args)
    out = claim_demo_dir(args.out)
    return dataclasses.replace(base, **changes), out, weights


def claim_demo_dir(path: str | os.PathLike) -> Path:
    """--out as the demo's folder (owner kind "demo"), checked before any work: absent or empty, created
    and marked; marked by an earlier demo, its parts replaced, each sub-folder only when it carries the
    marker of the command that made it. A user's folder (no marker) or an unmarked sub-folder is refused,
    naming it, and nothing is deleted."""
    from sedino_jax.io import check_replaceable, check_writable, claim_output_dir, owned

    out = check_writable(path, "--out", directory=True)
    if owned(out, DEMO_KIND):
        for name, kind in DEMO_PARTS.items():  # every check first, so a refusal deletes nothing
            check_replaceable(out / name, kind, what=f"--out's {name!r}")
    out = claim_output_dir(out, DEMO_KIND, overwrite=True, outputs=(*DEMO_PARTS, *DEMO_FILES), what="--out")
    return out


def resolve_weights(args: DemoOptions) -> Weights:
    """The flags, else the checkpoints installed under $SEDINO_HOME, else random towers (paths empty until
    `random_towers()` builds or finds them)."""
    from sedino_jax.errors import SedinoError
    from sedino_jax.home import checkpoint_path, default_checkpoint, sedino_home
    from train.features import checkpoint_family

    if (args.dinov2 is None) != (args.clip is None):
        raise SedinoError("give both --dinov2 and --clip, or neither (installed or random towers)")
    for flag, value, family in (
        ("--dinov2", args.dinov2, "dinov2"),
        ("--clip", args.clip, "clip"),
        ("--aligner", args.aligner, "aligner"),
    ):
        if value is not None:
            checkpoint_family(value, family, flag)
    aligner = args.aligner or default_checkpoint("aligner")
    if args.dinov2 is not None:
        return Weights(args.dinov2, args.clip, aligner, "converted", "the --dinov2/--clip checkpoints")
    dinov2, clip = default_checkpoint("dinov2"), default_checkpoint("clip")
    if dinov2 and clip:
        return Weights(dinov2, clip, aligner, "converted", f"the checkpoints installed under {sedino_home()}")
    missing = " and ".join(str(checkpoint_path(f)) for f, p in (("dinov2", dinov2), ("clip", clip)) if not p)
    return Weights(
        "",
        "",
        None,
        "random",
        f"RANDOM weights: no converted DINOv2/CLIP at {missing} (nothing can be downloaded offline; "
        "see sedino convert --install). Everything runs and learns, but the pictures show random "
        "towers",
    )


def random_towers() -> tuple[str, str]:
    """Small random-weight DINOv2 (ViT 96-wide, 4 blocks, 6 heads, 4 registers) and CLIP (64-wide) saved
    once under $SEDINO_HOME/random (a few MB), rebuilt only when missing or of another configuration."""
    from sedino_jax.checkpoint import is_checkpoint, load_config, save_checkpoint
    from sedino_jax.home import sedino_home
    from sedino_jax.towers.clip import ClipConfig, ClipTextConfig, ClipVisionConfig, init_params
    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    root = sedino_home() / "random"
    dino_config = Dinov2Config(**RANDOM_DINOV2)
    clip_config = ClipConfig(
        text=ClipTextConfig(**RANDOM_CLIP_TEXT),
        vision=ClipVisionConfig(**RANDOM_CLIP_VISION),
        projection_dim=RANDOM_CLIP_PROJECTION,
    )
    paths = []
    for name, config, build in (
        ("dinov2-tiny", dino_config, lambda c: Dinov2Model.random(c, seed=0).params),
        ("clip-tiny", clip_config, lambda c: init_params(c, 0)),
    ):
        path = root / name
        wanted = {**config.to_dict(), "source": RANDOM_SOURCE}
        if not (is_checkpoint(path) and _same_config(load_config(path), wanted)):
            save_checkpoint(path, build(config), wanted, overwrite=True)
        paths.append(str(path))
    return paths[0], paths[1]


def _same_config(found: dict, wanted: dict) -> bool:
    return json.loads(json.dumps(found, sort_keys=True)) == json.loads(json.dumps(wanted, sort_keys=True))
