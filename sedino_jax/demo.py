"""`sedino demo`: the whole pipeline once, offline, on this machine's CPU or GPU.

1. The scripted expert solves a batch of language-instructed MJX worlds (success rate, steps/s, a GIF).
2. The first world is rendered at 224×224 from the third-person camera; its instruction is split into tags.
3. The SeDINO encoder (DINOv2 + CLIP text + aligner φ) picks an attention head per tag on that frame and
   writes heat maps; the frame is segmented for the scene's object names.

With `--dinov2/--clip/--aligner` the real converted checkpoints are used. Without them the towers get random
weights (no weights can be downloaded offline), which exercises every step but gives meaningless maps: the
demo says so loudly.
"""

from __future__ import annotations

import argparse
import sys

from sedino_jax.encoder.cli import add_preset_argument

# = sedino_jax.sim.tasks.SUITES, written out so that `sedino --help` does not import jax
SUITES = ("spatial", "object", "goal", "long")
# The objects a user would ask the segmenter for in these scenes (synonyms joined by ';').
SCENE_CLASSES = "bowl,plate,mug;cup,box,basket,cabinet;drawer,robot arm;gripper,table"


def register(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser("demo", help="offline end-to-end run: expert rollouts, SeDINO on a frame")
    demo.add_argument("--out", default="demo_out", metavar="DIR", help="output directory (default demo_out)")
    demo.add_argument("--suite", choices=SUITES, default="goal")
    demo.add_argument("--num-envs", type=int, default=4, help="worlds rolled out in parallel")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--dinov2", metavar="CKPT", help="DINOv2 checkpoint (default: random S/14-reg4)")
    demo.add_argument("--clip", metavar="CKPT", help="CLIP checkpoint (default: random CLIP B/16)")
    demo.add_argument("--aligner", metavar="CKPT", help="aligner φ checkpoint (default: random)")
    demo.add_argument("--size", type=int, default=224, help="DINOv2 input side (multiple of 14)")
    add_preset_argument(demo)
    demo.set_defaults(func=run_demo)


def _random_towers(out_dir) -> tuple[str, str]:
    """Random-weight DINOv2-S/14-reg and CLIP-B/16 saved as checkpoints (the path real weights take)."""
    from sedino_jax.checkpoint import is_checkpoint, save_checkpoint
    from sedino_jax.towers.clip import ClipConfig, init_params
    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    dinov2_dir, clip_dir = out_dir / "checkpoints" / "dinov2-random", out_dir / "checkpoints" / "clip-random"
    if not is_checkpoint(dinov2_dir):
        dino = Dinov2Model.random(Dinov2Config.from_variant("S/14", registers=4))
        save_checkpoint(dinov2_dir, dino.params, {**dino.config.to_dict(), "source": "random (sedino demo)"},
                        overwrite=True)
    if not is_checkpoint(clip_dir):
        config = ClipConfig.from_variant("B/16")
        save_checkpoint(clip_dir, init_params(config), {**config.to_dict(), "source": "random (sedino demo)"},
                        overwrite=True)
    return str(dinov2_dir), str(clip_dir)


def run_demo(args: argparse.Namespace) -> int:
    import json
    import time
    import warnings
    from pathlib import Path

    import jax
    import numpy as np
    from PIL import Image

    from sedino_jax.encoder.segmentation import Segmenter, heatmap_overlay, label_image, overlay
    from sedino_jax.errors import SedinoError
    from sedino_jax.loading import load_encoder
    from sedino_jax.sim import render
    from sedino_jax.sim.env import EnvConfig, TabletopEnv
    from sedino_jax.sim.rollout import evaluate, save_gif

    if (args.dinov2 is None) != (args.clip is None):
        raise SedinoError("give both --dinov2 and --clip, or neither (random towers)")
    if args.num_envs < 1:
        raise SedinoError(f"--num-envs must be >= 1, got {args.num_envs}")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    summary: dict = {"suite": args.suite, "device": jax.devices()[0].platform}

    # 1. Expert rollouts in parallel worlds.
    print(f"[1/3] expert rollouts: {args.num_envs} worlds of the {args.suite!r} suite on "
          f"{summary['device']}")
    env = TabletopEnv(EnvConfig(suite=args.suite))
    rollout = evaluate(env, "expert", num_envs=args.num_envs, seed=args.seed, record=min(args.num_envs, 4))
    save_gif(rollout.frames, str(out_dir / "rollout.gif"))
    result = summary["rollout"] = rollout.summary()
    print(f"      success {result['success_rate']:.3f} over {result['episodes']} episodes, "
          f"{result['steps_per_second']:.0f} env steps/s; wrote {out_dir / 'rollout.gif'}")

    # 2. One world's first frame and its instruction.
    task_id = 0
    state = jax.jit(env.reset)(jax.random.PRNGKey(args.seed), task_id)
    camera = env.mj_model.camera("agentview").id
    frame = np.asarray(render.render(env, state.data, camera, (224, 224), state.info["geom_rgb"])["rgb"])
    instruction = env.instructions[task_id]
    Image.fromarray(frame).save(out_dir / "frame.png")
    print(f"[2/3] rendered world 0 ({instruction!r}) to {out_dir / 'frame.png'}")

    # 3. SeDINO on the frame.
    random_towers = args.dinov2 is None
    if random_towers:
        print("      WARNING: no --dinov2/--clip given: the towers have RANDOM weights (nothing can be "
              "downloaded offline); heads, heat maps and labels below mean nothing", file=sys.stderr)
        dinov2, clip = _random_towers(out_dir)
    else:
        dinov2, clip = args.dinov2, args.clip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        encoder = load_encoder(dinov2, clip, args.aligner, preset=args.preset, image_size=args.size)
    for warning in caught:
        print(f"      warning: {warning.message}", file=sys.stderr)
    encoded = encoder(frame[None], [instruction])
    print(f"[3/3] SeDINO: tags {encoded.tags[0]}")
    tags = []
    for j, tag in enumerate(encoded.tags[0]):
        head, margin = int(encoded.head[0, j]), float(encoded.margin[0, j])
        print(f"      {tag!r}: head {head}, margin {margin:.4f}")
        stem = "".join(c if c.isalnum() else "_" for c in tag)
        Image.fromarray(heatmap_overlay(frame, encoded.weights[0, j])).save(out_dir / f"tag_{stem}.png")
        tags.append({"tag": tag, "head": head, "margin": margin,
                     "similarities": [float(s) for s in encoded.similarities[0, j]]})
    seg = Segmenter(encoder, size=args.size)(frame, SCENE_CLASSES)
    label_image(seg.labels).save(out_dir / "frame_labels.png")
    Image.fromarray(overlay(frame, seg.labels)).save(out_dir / "frame_overlay.png")
    summary.update(
        instruction=instruction,
        random_towers=random_towers,
        tags=tags,
        features_shape=list(encoded.features.shape),
        segmentation_pixels={n: int((seg.labels == i).sum()) for i, n in enumerate(seg.class_names)},
        seconds=round(time.perf_counter() - start, 1),
    )
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"      features {tuple(encoded.features.shape)}; segmentation of {len(seg.class_names) - 1} "
          f"classes; heat maps, labels and overlay in {out_dir}")
    print(f"done in {summary['seconds']} s; summary in {out_dir / 'summary.json'}")
    return 0
