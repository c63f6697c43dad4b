"""Stage 1 of the demo: held-out worlds of the suite rendered with their exact labels, and every task's
instruction split into tags."""

from __future__ import annotations

from pathlib import Path

from sedino_jax.demo.inputs import HELD_OUT_RENDER_SEED, Settings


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
    from sedino_jax.demo import figures as figs

    figures["worlds"] = figs.worlds_figure(samples[:8], instructions, tags, dataset)
    return {"dataset": dataset, "samples": samples, "instructions": instructions, "tags": tags, "env": env}
