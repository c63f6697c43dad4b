"""`sedino demo`: the whole system once, offline, learning and measured, with an HTML report.

1. Worlds: held-out MJX worlds of a suite are rendered (agent view, with the renderer's exact object labels);
   every task's instruction is split into tags.
2. Aligner: φ is trained briefly with InfoNCE on `sim` captions (object crops of other renders), and `sim`
   segmentation mIoU is measured on the held-out renders with the random φ it started from and with the
   trained φ, for the `sedino` and `dino-aligner` methods side by side.
3. Encoder: SeDINO (DINOv2 + φ + per-tag head selection) on one frame: per tag, the dense similarity
   cos(v_p, φ(t)) and the selected head's weights.
4. Policies: the scripted expert collects demonstrations, a small SeDINO policy is cloned from them, and the
   expert, the cloned policy and uniform random actions run the same held-out episodes of every task in
   parallel worlds (success with 95% Wilson intervals, a GIF).

Everything goes to DIR/report.html (self-contained) and DIR/summary.json (its JSON twin). Weights: the
`--dinov2/--clip/--aligner` flags, else converted checkpoints installed under $SEDINO_HOME
(`sedino convert ... --install`), else small random-weight towers built once under $SEDINO_HOME/random
(nothing can be downloaded offline), which every picture and the report's top say.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

HELD_OUT_RENDER_SEED = 1_000_000  # eval.datasets.SimDataset's default: clear of the training renders
HELD_OUT_EPISODE_SEED = 10_000  # eval.policy.DEFAULT_SEED: clear of the demonstrations' seeds
RANDOM_SOURCE = "random (sedino demo)"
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
)
FULL = Settings(
    size=224,
    eval_images=40,
    train_worlds=64,
    train_render=128,
    train_crop=112,
    train_steps=600,
    demos_per_task=3,
    eval_per_task=2,
    policy_image=56,
    bc_steps=800,
    max_steps=120,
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


# ----------------------------------------------------------------------------------------- inputs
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
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SedinoError(f"--out {out} is a file; expected a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SedinoError(f"cannot create --out {out} ({error.strerror or error})") from None
    if not os.access(out, os.W_OK):
        raise SedinoError(f"--out {out} is not writable")
    for stale in ("aligner", "policy", "demos"):  # a re-run replaces the previous run's parts
        if (out / stale).exists():
            import shutil

            shutil.rmtree(out / stale)
    return dataclasses.replace(base, **changes), out, weights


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


# ----------------------------------------------------------------------------------------- quiet
@contextlib.contextmanager
def quiet_imports():
    """mujoco-mjx prints 'Failed to import warp' when warp (an optional GPU backend) is absent; it is not a
    failure, so those lines are dropped; anything else printed goes through."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        yield
    for line in buffer.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


# ----------------------------------------------------------------------------------------- policies
class SwitchPolicy:
    """The scripted expert (params["mode"] 0), the cloned policy (1) or uniform random actions (2), so one
    compiled rollout program collects the demonstrations and evaluates all three. The branches are
    `ExpertPolicy`'s, `LearnedPolicy`'s and `RandomPolicy`'s acts; the learned branch gets its proprio
    normalised with params["mean"/"std"] (the trained policy's statistics) and runs a head built with the
    identity normalisation, which is what the trained `PolicyModel` computes."""

    name = "switch"
    privileged = True

    def __init__(self, env, learned):
        from sedino_jax.sim.policy import ExpertPolicy, RandomPolicy

        self.expert, self.random, self.learned = ExpertPolicy(env), RandomPolicy(env.action_size), learned

    def init(self, rng, obs_spec):
        return (
            self.expert.init(rng, obs_spec),
            self.learned.init(rng, obs_spec),
            self.random.init(rng, obs_spec),
        )

    def act(self, params, state, obs, features, rng):
        import jax

        expert_state, learned_state, random_state = state

        def expert(_):
            action, s = self.expert.act(None, expert_state, obs, features, rng)
            return action, (s, learned_state, random_state)

        def learned(_):
            seen = {k: v for k, v in obs.items() if k in ("rgb", "proprio")}
            seen["proprio"] = (obs["proprio"] - params["mean"]) / params["std"]
            action, s = self.learned.act(params["policy"], learned_state, seen, features, rng)
            return action, (expert_state, s, random_state)

        def random(_):
            action, s = self.random.act(None, random_state, obs, features, rng)
            return action, (expert_state, learned_state, s)

        return jax.lax.switch(params["mode"], [expert, learned, random], None)


MODES = {"expert": 0, "cloned": 1, "random": 2}


def run_episodes(program, env, params, table, episodes, seed: int, worlds: int) -> dict:
    """Episodes e (task e % tasks, PRNGKey(seed + e), as rollout.evaluate numbers them) in rounds of
    `worlds` through the compiled program; the last round is padded with copies. Per-episode numpy arrays."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    parts: list[dict] = []
    for r in range(0, len(episodes), worlds):
        ep = np.asarray(episodes[r : r + worlds])
        n = len(ep)
        padded = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + padded, jnp.int32))
        task_ids = jnp.asarray(padded % env.num_tasks, jnp.int32)
        out = jax.device_get(program(rngs, task_ids, params, jnp.asarray(table)[task_ids]))
        parts.append(
            {
                "episode": ep,
                "task_id": np.asarray(task_ids)[:n],
                "seed": (seed + ep).astype(np.int64),
                "success": np.asarray(out["success"])[:n].astype(bool),
                "length": np.asarray(out["length"])[:n],
                "tcp": np.swapaxes(out["tcp"], 0, 1)[:n],
                "proprio": np.swapaxes(out["proprio"], 0, 1)[:n],
                "action": np.swapaxes(out["action"], 0, 1)[:n],
                "image": np.swapaxes(out["image_agentview"], 0, 1)[:n],
            }
        )
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def worlds_per_round(num_envs: int, backend: str) -> int:
    """Worlds per compiled round: at most --num-envs (and rollout.CPU_MAX_WORLDS on the CPU), and a divisor
    of 10 where possible, so that rounds of every task's episodes are not padded."""
    from sedino_jax.sim.rollout import CPU_MAX_WORLDS

    cap = min(num_envs, CPU_MAX_WORLDS) if backend == "cpu" else num_envs
    if cap >= 10:
        return cap - cap % 10
    return max(d for d in (1, 2, 5) if d <= cap)


# ----------------------------------------------------------------------------------------- the run
def run_demo(args: DemoOptions) -> int:
    import jax

    settings, out, weights = check_inputs(args)
    saved = {k: getattr(jax.config, k) for k in CACHE_OPTIONS}
    try:
        return _run(args, settings, out, weights)
    finally:  # the persistent cache is the demo's: leave the process's settings as they were
        for key, value in saved.items():
            jax.config.update(key, value)


CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")


def _compile_cache() -> str | None:
    """A persistent XLA cache under $SEDINO_HOME, so identical programs compile once (within a run, and
    for later runs). Off when $SEDINO_HOME cannot be written."""
    import jax

    from sedino_jax.home import sedino_home

    path = sedino_home() / "xla-cache"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    return str(path)


def _run(args: DemoOptions, settings: Settings, out: Path, weights: Weights) -> int:
    started = time.perf_counter()
    timings: dict[str, float] = {}
    if weights.kind == "random":
        weights.dinov2, weights.clip = random_towers()
        print(f"WARNING: {weights.note}", file=sys.stderr)
    else:
        print(f"weights: {weights.note}")
    cache = _compile_cache()
    with quiet_imports():
        import mujoco.mjx  # noqa: F401  (prints at import when warp is absent)
    from sedino_jax.loading import load_clip, load_dinov2

    dino = load_dinov2(weights.dinov2, preset=args.preset)
    clip = load_clip(weights.clip)
    summary: dict[str, Any] = {
        "weights": weights.kind,
        "weights_note": weights.note,
        "quick": bool(args.quick),
        "suite": args.suite,
        "seed": args.seed,
        "settings": dataclasses.asdict(settings),
        "towers": {
            "dinov2": weights.dinov2,
            "clip": weights.clip,
            "aligner": weights.aligner,
            "dinov2_config": dino.config.to_dict(),
            "clip_projection_dim": clip.config.projection_dim,
        },
        "compile_cache": cache,
    }
    figures: dict[str, bytes] = {}
    random_label = weights.kind == "random"

    t0 = time.perf_counter()
    worlds = stage_worlds(args, settings, out, summary, figures, random_label)
    timings["worlds"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    phis = stage_aligner(args, settings, out, weights, dino, clip, summary, figures, random_label, worlds)
    timings["aligner"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stage_heatmaps(args, settings, out, dino, clip, phis["trained"], summary, figures, random_label, worlds)
    timings["heatmaps"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stage_policies(args, settings, out, dino, clip, phis["trained"], summary, figures, random_label)
    timings["policies"] = time.perf_counter() - t0

    from sedino_jax.report import environment, write_report

    summary["timings"] = {k: round(v, 1) for k, v in timings.items()}
    summary["seconds"] = round(time.perf_counter() - started, 1)
    summary["environment"] = environment()
    summary["commands"] = full_scale_commands(args.suite)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    report = write_report(out / "report.html", summary, figures)
    print(f"done in {summary['seconds']} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())})")
    print(f"summary: {out / 'summary.json'}")
    print(f"report: {report}")
    return 0


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


# ----------------------------------------------------------------------------------------- 1. worlds
def stage_worlds(
    args, settings: Settings, out: Path, summary: dict, figures: dict, random_label: bool
) -> dict:
    """Held-out renders of the suite (`eval.datasets.SimDataset`) and every task's instruction and tags."""
    from eval.datasets import SimDataset
    from sedino_jax.encoder.tags import extract_tags
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    print(
        f"[1/4] worlds: rendering {settings.eval_images} held-out worlds of the {args.suite!r} suite at "
        f"{settings.size}x{settings.size}"
    )
    env = TabletopEnv(EnvConfig(suite=args.suite))
    dataset = SimDataset(
        size=settings.size,
        count=settings.eval_images,
        seed=HELD_OUT_RENDER_SEED + args.seed,
        suite=args.suite,
    )
    samples = [dataset.load(i) for i in range(len(dataset))]
    instructions = list(env.instructions)
    tags = [extract_tags(text) for text in instructions]
    for task, (text, t) in enumerate(zip(instructions, tags, strict=True)):
        print(f"      task {task}: {text!r} -> tags {t}")
    summary["worlds"] = {
        "renders": len(samples),
        "size": settings.size,
        "first_seed": dataset.seed,
        "tasks": [
            {"task": i, "instruction": text, "tags": t}
            for i, (text, t) in enumerate(zip(instructions, tags, strict=True))
        ],
        "classes": [names[0] for names in dataset.class_names],
    }
    from sedino_jax import demo_figures as figs

    figures["worlds"] = figs.worlds_figure(samples[:8], instructions, tags, dataset)
    return {"dataset": dataset, "samples": samples, "instructions": instructions, "tags": tags, "env": env}


# ----------------------------------------------------------------------------------------- 2. aligner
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
    import numpy as np

    from eval.segmentation import build_method, evaluate
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.loading import load_aligner
    from train.config import AlignerTrainConfig
    from train.run import train_aligner

    steps = settings.train_steps
    config = AlignerTrainConfig(
        data=f"sim:{args.suite}",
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
    print(
        f"[2/4] aligner: training φ for {steps} steps on sim:{args.suite} captions "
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
    summary["aligner_training"] = {
        **report,
        "config": {
            k: getattr(config, k)
            for k in (
                "data",
                "steps",
                "batch_size",
                "lr",
                "image_size",
                "sim_worlds",
                "sim_image_size",
                "act",
                "seed",
            )
        },
    }
    print(
        f"      loss {_first_loss(out / 'aligner' / 'metrics.jsonl'):.3f} -> {report['final_loss']:.3f}; "
        f"val recall@1 image->text {report['recall@1']['image_to_text']}"
    )

    dataset = worlds["dataset"]
    vocabularies = segmentation_vocabularies(dataset, config, settings.size)
    methods = ("sedino", "dino-aligner")
    seg: dict[str, dict] = {}
    predictions = out / "segmentation"
    for phi_name, phi in phis.items():
        block: dict[str, Any] = {"vocabularies": {}}
        for vocab, (classes, cfg) in vocabularies.items():
            results: dict[str, dict] = {}
            for method_name in methods:
                method = build_method(method_name, classes, cfg, dinov2=dino, clip=clip, aligner=phi)
                folder = predictions / f"{phi_name}_aligner" / vocab / method_name
                result = evaluate(dataset, method, cfg, save_predictions=str(folder), progress=False)
                payload = result.metrics.to_json(dataset.name, method_name, seconds=round(result.seconds, 2))
                payload["predictions"] = str(folder.relative_to(out))
                results[method_name] = payload
            block["vocabularies"][vocab] = results
            print(
                f"      sim mIoU, {phi_name} φ, {vocab.replace('_', ' ')}: "
                + ", ".join(f"{m} {results[m]['mIoU']:.2f}" for m in methods)
            )
        # the headline: the benchmark's protocol (its class names, Talk2DINO's templates), sedino method
        block["methods"] = block["vocabularies"]["class_names"]
        block["mIoU"] = block["methods"]["sedino"]["mIoU"]
        block["method"] = "sedino"
        seg[f"{phi_name}_aligner"] = block
    labels = predictions / "ground_truth"
    labels.mkdir(parents=True, exist_ok=True)
    from sedino_jax.encoder.segmentation import label_image

    for sample in worlds["samples"]:
        label_image(np.asarray(sample.label)).save(labels / f"{sample.id}.png")
    seg["images"] = len(dataset)
    seg["classes"] = dataset.display_names()
    seg["ground_truth"] = str(labels.relative_to(out))
    seg["vocabularies"] = {
        vocab: {
            "classes": classes,
            "templates": cfg.templates if isinstance(cfg.templates, str) else list(cfg.templates),
        }
        for vocab, (classes, cfg) in vocabularies.items()
    }
    cfg = vocabularies["class_names"][1]
    seg["protocol"] = {
        "size": cfg.size,
        "slide": cfg.slide,
        "background": cfg.background,
        "activation": cfg.activation,
    }
    summary["segmentation"] = seg
    from sedino_jax import demo_figures as figs

    figures["aligner_curves"] = figs.aligner_curves(out / "aligner" / "metrics.jsonl", random_label)
    figures["miou"] = figs.miou_bars(seg, methods, random_label)
    figures["segmentation"] = figs.segmentation_panels(
        worlds["samples"][:3], dataset, out / "segmentation", list(phis), list(vocabularies), random_label
    )
    return phis


def segmentation_vocabularies(dataset, config, size: int) -> dict[str, tuple[list[list[str]], Any]]:
    """The classes each segmentation run scores, in the dataset's label order, and its protocol:
    "class_names": the benchmark's class-name file with Talk2DINO's templates (the standard protocol);
    "captions": per class the captions the aligner was trained on (e.g. "a black bowl; a white bowl"),
    as they are. A class the captions never name keeps its class names. The second shows what φ learned
    even where the text tower cannot carry it to new words (random weights)."""
    from eval.datasets import SIM_CLASS_OF_OBJECT
    from eval.segmentation import EvalConfig, scored_classes
    from train.data import parse_source

    names_cfg = EvalConfig(size=size, batch=8)
    data = parse_source(config.data, config)  # the trainer's captions (its renders, compiled once)
    captions: dict[str, set[str]] = {}
    for image, caption in zip(data.pair_image, data.captions, strict=True):
        obj = data.image_names[int(image)].rsplit(":", 1)[1]
        captions.setdefault(SIM_CLASS_OF_OBJECT[obj], set()).add(caption)
    classes = scored_classes(dataset, names_cfg)
    caption_classes = [sorted(captions[names[0]]) if names[0] in captions else names for names in classes]
    return {
        "class_names": (classes, names_cfg),
        "captions": (caption_classes, dataclasses.replace(names_cfg, templates=("{}",))),
    }


def _first_loss(metrics_path: Path) -> float:
    first = metrics_path.read_text().splitlines()[0]
    return float(json.loads(first)["loss"])


# ----------------------------------------------------------------------------------------- 3. heat maps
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
    from sedino_jax import demo_figures as figs

    figures["heatmaps"] = figs.heatmaps_figure(frame, instruction, rows, random_label)


# ----------------------------------------------------------------------------------------- 4. policies
def stage_policies(
    args, settings: Settings, out: Path, dino, clip, phi, summary: dict, figures: dict, random_label: bool
) -> None:
    """Expert demonstrations -> behaviour cloning of a SeDINO policy -> expert, cloned and random on the same
    held-out episodes of every task, all through one compiled rollout program."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sedino_jax.policies import metrics
    from sedino_jax.policies.data import EpisodeWriter
    from sedino_jax.policies.features import Towers
    from sedino_jax.policies.model import PolicyConfig, PolicyModel, init_head_params
    from sedino_jax.sim import rollout, xla
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from train.policy import PolicyTrainConfig, train_policy

    s = settings.policy_image
    env = TabletopEnv(EnvConfig(suite=args.suite, camera="agentview", image_size=(s, s)))
    tasks = env.num_tasks
    towers = Towers("sedino", clip=clip, dinov2=dino, aligner=phi, tower_size=s, grid=2)
    head = dict(encoder="sedino", horizon=4, width=64, mlp_dim=128, grid=2, tower_size=s)
    config = PolicyConfig(
        **head, image_size=s, max_tags=towers.max_tags, dim=towers.dim, text_dim=towers.text_dim
    )
    untrained = PolicyModel(config, init_head_params(config, args.seed), towers)
    limits = np.asarray(env.tables.max_steps)
    num_steps = int(limits.max() if settings.max_steps is None else min(limits.max(), settings.max_steps))
    worlds = worlds_per_round(args.num_envs, jax.default_backend())
    program = xla.jit(
        rollout.episode_fn(
            env,
            SwitchPolicy(env, untrained.policy()),
            num_steps,
            demos=True,
            cameras=("agentview",),
            image_size=(s, s),
            max_steps=settings.max_steps,
        )
    )
    table = towers.instruction_table(env.instructions)  # (tasks, F)
    identity = {"mean": jnp.zeros(12, jnp.float32), "std": jnp.ones(12, jnp.float32)}

    # demonstrations: episode e of the seed, as sedino collect numbers them
    demo_ids = np.arange(settings.demos_per_task * tasks)
    print(
        f"[4/4] policies: the expert collects {len(demo_ids)} demonstrations ({settings.demos_per_task} per "
        f"task, {num_steps}-step budget, {worlds} worlds per round, agentview {s}x{s}); compiling the "
        "rollout program"
    )
    t0 = time.perf_counter()
    params = {"mode": jnp.int32(MODES["expert"]), "policy": untrained.rollout_params, **identity}
    demos = run_episodes(program, env, params, table, demo_ids, args.seed, worlds)
    collect_seconds = time.perf_counter() - t0
    writer = EpisodeWriter(out / "demos", ["agentview"], s, env.config.ctrl_dt, shard_steps=2000)
    for i in np.flatnonzero(demos["success"]):
        n = int(demos["length"][i])
        t = int(demos["task_id"][i])
        writer.add(
            {
                "proprio": demos["proprio"][i, :n],
                "action": demos["action"][i, :n],
                "image_agentview": demos["image"][i, :n],
            },
            suite=args.suite,
            task_id=t,
            instruction=env.instructions[t],
            seed=int(demos["seed"][i]),
            success=True,
        )
    kept = int(demos["success"].sum())
    writer.close(
        suite=args.suite, collected=len(demo_ids), kept=kept, failed=len(demo_ids) - kept, seed=args.seed
    )
    print(
        f"      kept {kept} of {len(demo_ids)} expert runs ({time.perf_counter() - t0:.0f} s incl. compile)"
    )
    if kept == 0:
        from sedino_jax.errors import SedinoError

        raise SedinoError("the expert solved none of the demonstration episodes; nothing to clone")

    # behaviour cloning (train.policy.train_policy) on the frozen towers
    t0 = time.perf_counter()
    bc = train_policy(
        PolicyTrainConfig(
            demos=str(out / "demos"),
            out=str(out / "policy"),
            steps=settings.bc_steps,
            batch_size=64,
            lr=1e-3,
            warmup=20,
            save_every=settings.bc_steps,
            seed=args.seed,
            **{k: v for k, v in head.items()},
        ),
        towers=towers,
        progress=True,
    )
    trained = PolicyModel.load(out / "policy", towers=towers)
    print(
        f"      cloned a SeDINO policy: BC loss {bc['first_loss']:.4f} -> {bc['final_loss']:.4f} in "
        f"{bc['steps']} steps ({time.perf_counter() - t0:.0f} s)"
    )

    # evaluation: the same held-out episodes for the three policies
    eval_ids = np.arange(settings.eval_per_task * tasks)
    cloned_params = {
        "mode": jnp.int32(MODES["cloned"]),
        "policy": trained.rollout_params,
        "mean": jnp.asarray(trained.config.proprio_mean, jnp.float32),
        "std": jnp.asarray(trained.config.proprio_std, jnp.float32),
    }
    results: dict[str, dict] = {}
    runs: dict[str, dict] = {}
    for name in ("expert", "cloned", "random"):
        t0 = time.perf_counter()
        p = dict(cloned_params, mode=jnp.int32(MODES[name]))
        run = run_episodes(program, env, p, table, eval_ids, HELD_OUT_EPISODE_SEED, worlds)
        records = metrics.episode_records(
            args.suite,
            run["task_id"],
            run["seed"],
            run["success"],
            run["length"],
            run["tcp"],
            env.instructions,
            env.config.ctrl_dt,
        )
        block = metrics.summarise(records)[args.suite]
        block["seconds"] = round(time.perf_counter() - t0, 1)
        block["episode_results"] = [
            {k: r[k] for k in ("task_id", "seed", "success", "length")} for r in records
        ]
        results[name], runs[name] = block, run
        lo, hi = block["ci95"]
        print(
            f"      {name:7s} success {block['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] over "
            f"{block['episodes']} held-out episodes ({block['seconds']:.0f} s)"
        )
    summary["policy"] = {
        **results,
        "demonstrations": {
            "collected": len(demo_ids),
            "kept": kept,
            "per_task": settings.demos_per_task,
            "seed": args.seed,
            "seconds": round(collect_seconds, 1),
            "folder": "demos",
            "steps": int(sum(int(demos["length"][i]) for i in np.flatnonzero(demos["success"]))),
        },
        "training": {
            k: bc[k]
            for k in ("steps", "first_loss", "final_loss", "seconds", "demo_steps", "episodes", "checkpoint")
        },
        "encoder": "sedino",
        "image_size": s,
        "episode_steps": num_steps,
        "worlds_per_round": worlds,
        "held_out_seed": HELD_OUT_EPISODE_SEED,
        "episodes_per_task": settings.eval_per_task,
        "max_steps": settings.max_steps,
    }
    from sedino_jax import demo_figures as figs

    figures["success"] = figs.success_bars(results, random_label)
    figures["bc_loss"] = figs.bc_curve(out / "policy" / "losses.jsonl", random_label)
    gif = figs.rollout_gif({name: runs[name] for name in ("expert", "cloned", "random")}, random_label)
    (out / "rollout.gif").write_bytes(gif)
    figures["rollout_gif"] = gif


def full_scale_commands(suite: str) -> dict[str, list[str]]:
    """The commands that run each part at full scale (real checkpoints, real datasets, GPU-sized counts)."""
    ck = "--dinov2 ~/.cache/sedino/dinov2-b14-reg --clip ~/.cache/sedino/clip-b16"
    return {
        "weights": [
            "sedino convert dinov2 facebook/dinov2-with-registers-base --install --verify",
            "sedino convert clip openai/clip-vit-base-patch16 --install --verify",
        ],
        "worlds": [
            f"sedino env tasks --suite {suite}",
            f"sedino env rollout --suite {suite} --num-envs 1000 --policy expert --episodes 1000 "
            "--json expert.json "
            "--video expert.gif",
        ],
        "aligner": [
            f"sedino train aligner --data coco:/data/coco:train2014 --val-data coco:/data/coco:val2014 {ck} "
            "--out runs/phi --preset throughput",
            f"sedino eval seg --dataset sim --sim-suite {suite} --sim-count 500 {ck} "
            "--aligner runs/phi/aligner "
            "--method all --json seg_sim.json",
            f"sedino eval seg --dataset voc20 --root /data/VOCdevkit/VOC2012 {ck} --aligner runs/phi/aligner "
            "--slide --json seg_voc20.json",
        ],
        "encoder": [
            f'sedino encode frame.png --instruction "put the black bowl on the plate" {ck} '
            "--aligner runs/phi/aligner",
        ],
        "policies": [
            f"sedino collect --suite {suite} --episodes-per-task 50 --cameras agentview --image-size 224 "
            f"--out demos/{suite}",
            f"sedino train policy --demos demos/{suite} --encoder sedino {ck} --aligner runs/phi/aligner "
            "--out runs/policy --steps 20000",
            f"sedino eval policy --checkpoint runs/policy --suite {suite} --episodes 50 --num-envs 500 "
            "--json res/sedino.json --video res/sedino.gif --plots res",
            f"sedino eval policy --policy expert --suite {suite} --episodes 50 --num-envs 500 "
            "--json res/expert.json",
        ],
    }
