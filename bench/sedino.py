"""SeDINO encoder benchmark: latency at batch 1 with 1, 3 and 8 tags, and images/s at batch 256.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/sedino.py             # GPU: ViT-B/14-reg + CLIP B/16, bf16
    PYTHONPATH=. python bench/sedino.py --smoke                          # CPU: tiny towers, a few repeats

Random weights (timing does not depend on them). Timed paths, all with jax.block_until_ready:
  image path     DINOv2 + φ + per-head selection + merge, one jitted program, tag text features cached
                 (the encoder caches CLIP features per tag string, so a fixed task's tags cost nothing);
  + text tower   the same plus tokenising the tags and running CLIP's text tower for them (cache off);
  full call      `encoder(uint8 photo, instruction)`: PIL resize/crop + tag extraction + cache lookup +
                 the image path;
  DINOv2 alone   our tower, and Hugging Face PyTorch `Dinov2WithRegistersModel` (bf16 autocast) as the
                 baseline, measured in the same run.
A correctness check runs first: bf16 vs float32 encoder on the same params (head agreement, feature error).
Prints a table; --json writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from benchutil import median_seconds, tower_configs

INSTRUCTIONS = {  # 1, 3 and 8 tags
    1: "open the microwave",
    3: "put the black bowl in the bottom drawer of the cabinet and close it",
    8: "put the red mug, the spoon, the fork, the knife, the plate, the napkin and the cup in the basket",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny towers on any device (CPU check)")
    parser.add_argument("--size", type=int, default=224, help="image side (224: VLA input; 448: Talk2DINO)")
    parser.add_argument("--extra-size", type=int, default=448, help="also time batch 1 at this side (0: off)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--budget-s", type=float, default=110, help="skip optional parts past this time")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--skip-check", action="store_true", help="skip the bf16-vs-float32 check")
    args = parser.parse_args(argv)
    t_start = time.time()

    import jax
    import jax.numpy as jnp

    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.encoder.encoder import SedinoEncoder
    from sedino_jax.encoder.tags import extract_tags
    from sedino_jax.towers.clip import ClipModel, init_params
    from sedino_jax.towers.dinov2 import Dinov2Model

    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}")
    stamp = lambda: f"[{time.time() - t_start:5.0f} s]"  # noqa: E731
    if args.smoke:
        args.size, args.batch, args.repeats, args.extra_size = 56, 8, 3, 0
    dino_config, clip_config = tower_configs(args.smoke)
    results: dict = {"device": device.device_kind, "size": args.size, "batch": args.batch}

    clip = ClipModel(clip_config, init_params(clip_config, 1), dtype=jnp.bfloat16)
    aligner = Aligner.random(clip_config.projection_dim, dino_config.hidden_size, act="gelu", seed=2)

    def build(dtype):  # same seed: same DINOv2 weights in both dtypes
        dinov2 = Dinov2Model.random(dino_config, seed=0, dtype=dtype)
        return SedinoEncoder(dinov2, clip, aligner, image_size=args.size, max_tags=8)

    encoder = build(jnp.bfloat16)
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, (1, 300, 400, 3), dtype=np.uint8)

    pixels = rng.standard_normal((1, args.size, args.size, 3)).astype(np.float32)
    print(f"{stamp()} towers built")
    if not args.skip_check:  # correctness: bf16 vs float32 on the same random params (batch 1, 3 tags)
        reference = build(jnp.float32)
        text, mask = encoder.pad_tags([extract_tags(INSTRUCTIONS[3])])
        out32 = reference.encode_arrays(pixels, text, mask)
        out16 = encoder.encode_arrays(pixels, text, mask)
        f32, f16 = np.asarray(out32.features, np.float32), np.asarray(out16.features, np.float32)
        rel = float(np.linalg.norm(f16 - f32) / np.linalg.norm(f32))
        agree = float((np.asarray(out16.selection.head) == np.asarray(out32.selection.head))[mask].mean())
        results["bf16_vs_f32"] = {"feature_rel_l2": rel, "head_agreement": agree}
        print(f"{stamp()} bf16 vs f32: features rel. L2 {rel:.2e}, selected heads agree {100 * agree:.0f}%")
        del reference

    def image_path(batch_pixels, text, mask):
        return lambda: jax.block_until_ready(encoder.encode_arrays(batch_pixels, text, mask).features)

    one = jnp.asarray(pixels)
    latency = {}
    for count, instruction in INSTRUCTIONS.items():
        tags = extract_tags(instruction)
        assert len(tags) == count, (instruction, tags)
        text, mask = encoder.pad_tags([tags])
        cached = 1e3 * median_seconds(image_path(one, text, mask), args.repeats)

        def with_text(tags=tags):
            features = encoder.clip.encode_text(tags)  # tokenise + CLIP text tower, no cache
            t = np.zeros((1, 8, features.shape[-1]), np.float32)
            t[0, : len(tags)] = np.asarray(features)
            m = np.zeros((1, 8), bool)
            m[0, : len(tags)] = True
            jax.block_until_ready(encoder.encode_arrays(one, t, m).features)

        uncached = 1e3 * median_seconds(with_text, args.repeats)
        full = 1e3 * median_seconds(lambda instruction=instruction: jax.block_until_ready(
            encoder(photo, instruction).features), args.repeats)
        latency[count] = {"image_path_ms": cached, "with_text_tower_ms": uncached, "full_call_ms": full}
        print(f"{stamp()} batch 1, {count} tag(s): image path {cached:.2f} ms | "
              f"+ text tower {uncached:.2f} ms | full call {full:.2f} ms")
    results["latency_batch1"] = latency
    results["compiled_programs"] = int(encoder._image_path._cache_size())

    # -- throughput at batch B (3 tags per image, cached text)
    big = jnp.asarray(rng.standard_normal((args.batch, args.size, args.size, 3)).astype(np.float32))
    text, mask = encoder.pad_tags([extract_tags(INSTRUCTIONS[3])] * args.batch)
    ms = 1e3 * median_seconds(image_path(big, text, mask), max(5, args.repeats // 5))
    results["throughput"] = {"ms": ms, "images_per_s": args.batch * 1e3 / ms}
    print(f"{stamp()} batch {args.batch}, 3 tags: {ms:.1f} ms = {args.batch * 1e3 / ms:,.0f} images/s")

    # -- DINOv2 alone: ours and the PyTorch baseline
    dino = encoder.dinov2
    ours1 = 1e3 * median_seconds(lambda: jax.block_until_ready(dino(one).patch_tokens), args.repeats)
    oursb = 1e3 * median_seconds(lambda: jax.block_until_ready(dino(big).patch_tokens),
                                 max(5, args.repeats // 5))
    results["dinov2_jax"] = {"batch1_ms": ours1, "images_per_s": args.batch * 1e3 / oursb}
    print(f"{stamp()} DINOv2 alone (JAX bf16): batch 1 {ours1:.2f} ms, batch {args.batch} "
          f"{args.batch * 1e3 / oursb:,.0f} images/s")
    try:
        results["dinov2_torch"] = torch_baseline(dino_config, args)
    except Exception as error:  # the baseline is informative, not required
        print(f"PyTorch baseline skipped: {error}")

    if args.extra_size and time.time() - t_start < args.budget_s:
        extra = SedinoEncoder(encoder.dinov2, encoder.clip, encoder.aligner, image_size=args.extra_size,
                              max_tags=8)
        px = jnp.asarray(rng.standard_normal((1, args.extra_size, args.extra_size, 3)).astype(np.float32))
        text, mask = extra.pad_tags([extract_tags(INSTRUCTIONS[3])])
        ms = 1e3 * median_seconds(
            lambda: jax.block_until_ready(extra.encode_arrays(px, text, mask).features), args.repeats)
        results["latency_batch1_extra"] = {"size": args.extra_size, "tags": 3, "image_path_ms": ms}
        print(f"{stamp()} batch 1 at {args.extra_size}, 3 tags: image path {ms:.2f} ms")

    results["elapsed_s"] = time.time() - t_start
    print("\n| path | 1 tag | 3 tags | 8 tags |\n|---|---|---|---|")
    for key, name in (("image_path_ms", "image path (cached text), ms"),
                      ("with_text_tower_ms", "+ CLIP text tower, ms"), ("full_call_ms", "full call, ms")):
        print(f"| {name} | " + " | ".join(f"{latency[c][key]:.2f}" for c in (1, 3, 8)) + " |")
    print(json.dumps(results, indent=1))
    out = args.json or (os.path.join(os.environ["OUT"], "sedino_bench.json") if "OUT" in os.environ else None)
    if out:
        with open(out, "w") as f:
            json.dump(results, f, indent=1)
    return 0


def torch_baseline(dino_config, args) -> dict:
    """HF PyTorch Dinov2WithRegistersModel, random weights, eager, bf16 autocast on CUDA (fp32 on CPU)."""
    import torch
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    cuda = torch.cuda.is_available()
    dev = "cuda" if cuda else "cpu"
    config = Dinov2WithRegistersConfig(
        hidden_size=dino_config.hidden_size, num_hidden_layers=dino_config.num_layers,
        num_attention_heads=dino_config.num_heads, intermediate_size=dino_config.mlp_dim,
        num_register_tokens=dino_config.num_register_tokens, image_size=args.size, patch_size=14)
    model = Dinov2WithRegistersModel(config).eval().to(dev)

    def run(x):
        def fn():
            with torch.no_grad(), torch.autocast(dev, dtype=torch.bfloat16, enabled=cuda):
                model(pixel_values=x)
            if cuda:
                torch.cuda.synchronize()
        return fn

    one = torch.randn(1, 3, args.size, args.size, device=dev)
    big = torch.randn(args.batch, 3, args.size, args.size, device=dev)
    ms1 = 1e3 * median_seconds(run(one), args.repeats)
    msb = 1e3 * median_seconds(run(big), max(5, args.repeats // 5))
    result = {"batch1_ms": ms1, "images_per_s": args.batch * 1e3 / msb, "autocast_bf16": cuda}
    print(f"DINOv2 alone (PyTorch HF, {'bf16 autocast' if cuda else 'fp32 CPU'}): batch 1 {ms1:.2f} ms, "
          f"batch {args.batch} {args.batch * 1e3 / msb:,.0f} images/s")
    return result


if __name__ == "__main__":
    sys.exit(main())
