"""Segmentation evaluation throughput: VOC-sized images at short side 448 with the sliding window.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/eval_seg.py --json out.json      # GPU: ViT-B/14-reg4 bf16
    PYTHONPATH=. python bench/eval_seg.py --smoke                                 # CPU: tiny towers
    PYTHONPATH=. python3 bench/eval_seg.py --root ~/data/VOCdevkit/VOC2012         # real VOC val

`eval.segmentation.evaluate` end to end, as `sedino eval seg --dataset voc21 --slide` runs it: JPEG
decoding in the background thread, packing, the one compiled program (windows, DINOv2, head selection,
merge, optional PAMR, argmax, mmseg areas), with and without PAMR. Without --root the images are
synthetic, written as JPEGs in VOC's layout at VOC's sizes (500x375, 375x500, 500x333, 500x500 in VOC
val's rough proportions), so decoding is real. Random weights (timing does not depend on them).
Reported per setting: wall seconds of the whole run (compile included), steady images/s (the steps after
the first), decode-only images/s of the same thread pool, and the projected time for VOC val (1,449
images) = first step + 1,449 / steady rate. Prints a table; --json writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

VOC_VAL_IMAGES = 1449
VOC_SIZES = [((375, 500), 0.62), ((500, 375), 0.2), ((333, 500), 0.12), ((500, 500), 0.06)]  # (H, W), share


def synthetic_voc(root: str, count: int, seed: int = 0) -> str:
    """A VOC2012-layout folder of `count` JPEGs (smooth random pictures) with random label maps."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    for sub in ("JPEGImages", "SegmentationClass", "ImageSets/Segmentation"):
        os.makedirs(os.path.join(root, sub), exist_ok=True)
    sizes = [s for s, _ in VOC_SIZES]
    picks = rng.choice(len(sizes), count, p=[p for _, p in VOC_SIZES])
    ids = []
    for k, pick in enumerate(picks):
        h, w = sizes[pick]
        small = rng.integers(0, 256, (h // 25 + 1, w // 25 + 1, 3), dtype=np.uint8)
        image = Image.fromarray(small).resize((w, h), Image.Resampling.BICUBIC)  # JPEG-friendly content
        label = np.zeros((h, w), np.uint8)
        label[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = rng.integers(1, 21)
        label[rng.random((h, w)) < 0.01] = 255
        image_id = f"2007_{k:06d}"
        image.save(os.path.join(root, "JPEGImages", f"{image_id}.jpg"), quality=90)
        Image.fromarray(label).save(os.path.join(root, "SegmentationClass", f"{image_id}.png"))
        ids.append(image_id)
    with open(os.path.join(root, "ImageSets/Segmentation/val.txt"), "w") as f:
        f.write("\n".join(ids) + "\n")
    return root


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny towers, small images (CPU check)")
    parser.add_argument("--root", help="a real VOC2012 folder (default: synthetic images in a temp dir)")
    parser.add_argument("--images", type=int, default=256, help="images to run (synthetic or --limit)")
    parser.add_argument("--size", type=int, default=448)
    parser.add_argument("--batch", type=int, default=16, help="images per device per step")
    parser.add_argument("--preset", default="throughput", choices=("default", "throughput"))
    parser.add_argument("--method", default="sedino", choices=("sedino", "dino-aligner", "maskclip"))
    parser.add_argument("--no-pamr-only", action="store_true", help="skip the PAMR setting")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    t_start = time.time()

    import jax
    import jax.numpy as jnp

    from eval.datasets import get_dataset
    from eval.segmentation import EvalConfig, build_method, evaluate, scored_classes
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.towers.clip import ClipModel, init_params
    from sedino_jax.towers.dinov2 import Dinov2Model

    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}) x{jax.device_count()}, jax {jax.__version__}")
    if args.smoke:
        args.size, args.images, args.batch = 112, min(args.images, 4), 2
    from benchutil import tower_configs

    dino_config, clip_config = tower_configs(args.smoke, clip_vision_depth=2)
    dinov2 = Dinov2Model.random(dino_config, seed=0, preset=args.preset)
    clip = ClipModel(clip_config, init_params(clip_config, 1),
                     dtype=jnp.bfloat16 if args.preset == "throughput" else jnp.float32)
    aligner = Aligner.random(clip_config.projection_dim, dino_config.hidden_size, act="tanh", seed=2)
    with tempfile.TemporaryDirectory() as tmp:
        if args.root:
            root, source = args.root, "VOC2012 val"
        else:
            root, source = synthetic_voc(tmp, args.images), "synthetic VOC-sized JPEGs"
        dataset = get_dataset("voc21", root)
        limit = min(args.images, len(dataset))
        results: dict = {"device": device.device_kind, "devices": jax.device_count(), "source": source,
                         "images": limit, "size": args.size, "batch": args.batch, "preset": args.preset,
                         "method": args.method, "dinov2": "B/14-reg4" if not args.smoke else "tiny",
                         "settings": {}}

        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max(2, min(8, os.cpu_count() or 2))) as pool:  # decoding alone
            t0 = time.perf_counter()
            list(pool.map(dataset.load, range(limit)))
            results["decode_images_per_s"] = limit / (time.perf_counter() - t0)
        print(f"[{time.time() - t_start:5.0f} s] decoding alone: {results['decode_images_per_s']:.0f} img/s")

        for pamr in (False,) if args.no_pamr_only else (False, True):
            cfg = EvalConfig(size=args.size, slide=True, pamr=pamr, batch=args.batch,
                             pamr_iterations=2 if args.smoke else 10)
            method = build_method(args.method, scored_classes(dataset, cfg), cfg, dinov2=dinov2, clip=clip,
                                  aligner=aligner)
            out = evaluate(dataset, method, cfg, limit=limit, progress=False)
            first = out.first_seconds
            projected = first + (VOC_VAL_IMAGES - out.first_images) / out.images_per_second
            key = "pamr" if pamr else "no_pamr"
            results["settings"][key] = {"wall_s": out.seconds, "images_per_s": out.images_per_second,
                                        "first_step_s": first, "projected_voc_val_s": projected,
                                        "mIoU_random_weights": out.metrics.miou}
            print(f"[{time.time() - t_start:5.0f} s] {key}: {limit} images in {out.seconds:.1f} s, "
                  f"{out.images_per_second:.1f} img/s steady; VOC val (1,449) projected {projected:.1f} s")
    print("\n| setting | img/s | wall s | projected VOC val s |\n|---|---:|---:|---:|")
    for key, r in results["settings"].items():
        print(f"| {key} | {r['images_per_s']:.1f} | {r['wall_s']:.1f} | {r['projected_voc_val_s']:.1f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
