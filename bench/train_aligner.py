"""The aligner trainer's speed: feature extraction against the bare tower, train steps/s, and the projected
wall time of Talk2DINO's whole schedule.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/train_aligner.py --json bench_train.json     # GPU
    PYTHONPATH=. python3 bench/train_aligner.py --smoke                                     # CPU: checks it
    PYTHONPATH=. python3 bench/train_aligner.py --coco /data/coco                           # real COCO 2014

Measures, in one run, on ViT-B/14 with 4 registers and CLIP B/16's text tower (random weights):
1. extraction images/s at 448 through the whole pipeline (`train.features.extract_features`: JPEG files
   decoded by grain threads and padded into canvases, uint8 to the device, the PIL-exact resize and crop,
   DINOv2 + per-head embeddings, shards written; on a CPU backend the threads resize instead), against the
   bare tower's images/s (the same jitted feature function on a device-resident 448² batch), and their
   ratio; plus the grain threads alone, decoding + padding and decoding + PIL resize (no device). The
   feature function is compiled before the threads start, and the pipeline's rate is taken over the second
   half of the images. Without `--coco`, the images are synthetic JPEGs of COCO's sizes (640×480 and
   480×640, smooth noise so they compress like photos; 64 distinct, repeated) and the JSON says so.
2. CLIP text features/s (77-token captions) for the caption side of the cache.
3. train steps/s at batch 128 and 1024 (the jitted scan of `steps_per_call` steps on device-resident
   tables of COCO 2014 train's size: 83k images × 12 heads × 768, 414k captions × 512, float16).
4. the projected wall time of Talk2DINO's schedule on this machine: 83k images + 414k captions extracted,
   then 100 epochs at batch 128 (414k // 128 steps each), compilation measured and included.
Prints a table and writes JSON (`--json FILE`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COCO_IMAGES, COCO_CAPTIONS, EPOCHS, BATCH = 82_783, 414_113, 100, 128


def synthetic_jpegs(folder: Path, count: int, seed: int = 0) -> Path:
    """`count` JPEGs of COCO's sizes (640×480 / 480×640) with smooth noise, and a JSONL of captions."""
    import io

    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    encoded = []  # 64 distinct JPEGs (making one costs ~20 ms), then copies: decoding costs the same
    for i in range(min(count, 64)):
        h, w = (480, 640) if i % 3 else (640, 480)
        coarse = rng.integers(0, 256, (h // 16 + 1, w // 16 + 1, 3), dtype=np.uint8)
        image = Image.fromarray(coarse).resize((w, h), Image.BILINEAR)
        noise = rng.integers(-12, 13, (h, w, 3))
        buffer = io.BytesIO()
        Image.fromarray(np.clip(np.asarray(image) + noise, 0, 255).astype(np.uint8)).save(buffer, "JPEG",
                                                                                         quality=90)
        encoded.append(buffer.getvalue())
    lines = []
    for i in range(count):
        (folder / f"{i:06d}.jpg").write_bytes(encoded[i % len(encoded)])
        lines.append(json.dumps({"image": f"{i:06d}.jpg", "text": f"a photo of thing number {i}"}))
    (folder / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return folder / "pairs.jsonl"


def towers(smoke: bool, preset: str):
    from benchutil import tower_configs

    import sedino_jax
    from sedino_jax.towers.clip import ClipModel, init_params
    from sedino_jax.towers.dinov2 import Dinov2Model

    dino_config, clip_config = tower_configs(smoke, width=32)
    dino = Dinov2Model.random(dino_config, seed=0)
    dtype = jnp.bfloat16 if preset == "throughput" else jnp.float32
    try:
        dino = sedino_jax.load_dinov2(dino, preset=preset)
    except TypeError:  # loaders without presets
        pass
    clip = ClipModel(config=clip_config, params=init_params(clip_config, 1), dtype=dtype)
    return dino, clip


def bare_tower_rate(dino, mesh, size: int, batch: int, repeats: int) -> float:
    """images/s of the jitted feature function on a device-resident uint8 batch (no host pipeline)."""
    from benchutil import median_seconds

    from train.features import image_feature_fn

    fn = image_feature_fn(dino, mesh, jnp.float16)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    params = jax.device_put(dino.params, replicated)
    images = jax.device_put(np.random.default_rng(0).integers(0, 256, (batch, size, size, 3), np.uint8),
                            sharding)
    seconds = median_seconds(lambda: jax.block_until_ready(fn(params, images)), repeats)
    return batch / seconds


def steady_rate(batches: list[tuple[float, int]]) -> float:
    """images/s over the second half of the images, past the start-up (threads starting, the first batch's
    device time, the prefetch buffer filling), which would otherwise be counted in or against the rate."""
    half = next(k for k, (_, done) in enumerate(batches) if done >= batches[-1][1] / 2)
    if half == len(batches) - 1:
        raise SystemExit("too few batches for a steady rate: give more --images than 2 --extract-batch")
    (t0, n0), (t1, n1) = batches[half], batches[-1]
    return (n1 - n0) / (t1 - t0)


def host_pipeline_rate(data, size: int, batch: int, workers: int, device_resize: bool) -> float:
    """images/s of the grain threads alone (no device): decoding and padding when the device resizes,
    decoding and PIL's resize otherwise. The first bounds the extraction on an accelerator."""
    from train.data import image_batches

    start, count = time.perf_counter(), 0
    for item in image_batches(data.load, range(data.num_images), size=size, batch_size=batch,
                              workers=workers, device_resize=device_resize):
        count += len(item["ok"])
    return count / (time.perf_counter() - start)


def text_rate(clip, mesh, batch: int, repeats: int) -> float:
    from benchutil import median_seconds

    from train.features import text_feature_fn

    fn = text_feature_fn(clip, mesh, jnp.float16)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    params = jax.device_put(clip.params, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    ids = jax.device_put(np.asarray(clip.tokenize([f"a photo of a thing number {i}" for i in range(batch)])),
                         sharding)
    return batch / median_seconds(lambda: jax.block_until_ready(fn(params, ids)), repeats)


def train_rate(images: int, captions: int, heads: int, dim: int, text_dim: int, batch: int, chunk: int,
               calls: int, mesh) -> tuple[float, float]:
    """(steps/s, first-call seconds incl. compilation) of the jitted train chunk on synthetic tables."""
    from sedino_jax.encoder.aligner import Aligner
    from train.aligner import TrainState, init_params, make_optimizer, make_train_chunk
    from train.config import AlignerTrainConfig

    config = AlignerTrainConfig(batch_size=batch, steps_per_call=chunk)
    phi = Aligner.random(text_dim, dim, act=config.act, seed=0)
    optimizer, _ = make_optimizer(config, 10**6)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    params = init_params(phi.params, config)
    state = jax.device_put(TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params)), replicated)
    key = jax.random.key(0)
    make_table = jax.jit(lambda k, shape: jax.random.normal(k, shape, jnp.float16), static_argnums=1,
                         out_shardings=replicated)
    heads_table = make_table(key, (images, heads, dim))  # (N, H, D) float16, built on device
    text_table = make_table(jax.random.fold_in(key, 1), (captions, text_dim))
    fn = make_train_chunk(config, phi.config, optimizer, mesh)
    rng = np.random.default_rng(0)

    def indices():
        return (rng.integers(0, images, (chunk, batch)).astype(np.int32),
                rng.integers(0, captions, (chunk, batch)).astype(np.int32))

    start = time.perf_counter()
    state, losses = fn(state, heads_table, text_table, *indices())
    jax.block_until_ready(losses)
    first = time.perf_counter() - start
    batches = [indices() for _ in range(calls)]
    start = time.perf_counter()
    for image_idx, text_idx in batches:  # as the trainer: losses fetched after each call
        state, losses = fn(state, heads_table, text_table, image_idx, text_idx)
        np.asarray(losses)
    return calls * chunk / (time.perf_counter() - start), first


def _show(result: dict, *keys: str) -> None:
    """Print figures as soon as they are measured, so a run killed by its time limit still reports them."""
    for key in keys:
        value = result[key]
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true", help="tiny towers and tables on CPU")
    parser.add_argument("--coco", metavar="ROOT", help="extract from real COCO (coco:ROOT:train2014)")
    parser.add_argument("--images", type=int, default=4096, help="images to extract (synthetic or COCO)")
    parser.add_argument("--size", type=int, default=448)
    parser.add_argument("--extract-batch", type=int, default=256)
    parser.add_argument("--workers", type=int, default=16, help="decode threads")
    parser.add_argument("--preset", choices=("default", "throughput"), default="throughput")
    parser.add_argument("--steps-per-call", type=int, default=500)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args()
    if args.smoke:
        args.images, args.size, args.extract_batch, args.workers = 48, 56, 16, 2
        args.steps_per_call = 20

    from train.data import parse_source
    from train.features import extract_features, make_mesh

    mesh = make_mesh()
    dino, clip = towers(args.smoke, args.preset)
    heads, dim = dino.config.num_heads, dino.config.hidden_size
    text_dim = clip.config.projection_dim
    result = {"device": str(jax.devices()[0].device_kind), "devices": jax.device_count(),
              "preset": args.preset, "image_size": args.size, "smoke": args.smoke}

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.coco:
            from train.data import CaptionSet

            full = parse_source(f"coco:{args.coco}:train2014")
            data = full.subset(np.arange(min(args.images, full.num_images)), f"first{args.images}")
            assert isinstance(data, CaptionSet)
            result["images_source"] = f"COCO train2014, first {data.num_images} images"
        else:
            data = parse_source(f"jsonl:{synthetic_jpegs(tmp / 'jpegs', args.images)}")
            result["images_source"] = (f"{data.num_images} synthetic JPEGs of COCO's sizes (640x480, "
                                       "480x640); COCO absent")
        timings: dict = {}
        extract_features(data, dinov2="bench-random-dinov2", clip="bench-random-clip", image_size=args.size,
                         preset=args.preset, cache_dir=tmp / "cache", extract_batch=args.extract_batch,
                         shard_size=4096, workers=args.workers, mesh=mesh, towers=(dino, clip),
                         timings=timings)
        result["extraction_img_per_s"] = steady_rate(timings["batches"])
        result["extraction_first_batch_s"] = timings["first_batch"] - timings["images_start"]
        result["resize_on"] = "host (CPU backend)" if jax.default_backend() == "cpu" else "device"
        for key, on_device in (("host_decode_pad_img_per_s", True), ("host_decode_resize_img_per_s", False)):
            result[key] = host_pipeline_rate(data, args.size, args.extract_batch, args.workers, on_device)
    _show(result, "extraction_img_per_s", "extraction_first_batch_s", "host_decode_pad_img_per_s",
          "host_decode_resize_img_per_s")
    result["bare_tower_img_per_s"] = bare_tower_rate(dino, mesh, args.size, args.extract_batch,
                                                     3 if args.smoke else 10)
    result["pipeline_fraction_of_bare"] = result["extraction_img_per_s"] / result["bare_tower_img_per_s"]
    _show(result, "bare_tower_img_per_s", "pipeline_fraction_of_bare")
    result["text_per_s"] = text_rate(clip, mesh, 256 if not args.smoke else 16, 3 if args.smoke else 10)
    _show(result, "text_per_s")

    table_images, table_captions = (COCO_IMAGES, COCO_CAPTIONS) if not args.smoke else (512, 2048)
    for batch in (128, 1024):
        rate, first = train_rate(table_images, table_captions, heads, dim, text_dim, batch,
                                 args.steps_per_call, 2 if args.smoke else 10, mesh)
        result[f"train_steps_per_s@{batch}"] = rate
        result[f"train_first_call_s@{batch}"] = first
        _show(result, f"train_steps_per_s@{batch}", f"train_first_call_s@{batch}")

    steps = EPOCHS * (COCO_CAPTIONS // BATCH)
    projection = {
        "image_extraction_s": COCO_IMAGES / result["extraction_img_per_s"]
        + result["extraction_first_batch_s"],
        "text_extraction_s": COCO_CAPTIONS / result["text_per_s"],
        "training_s": steps / result["train_steps_per_s@128"] + result["train_first_call_s@128"],
        "steps": steps,
    }
    projection["total_s"] = projection["image_extraction_s"] + projection["text_extraction_s"] + \
        projection["training_s"]
    projection["total_min"] = projection["total_s"] / 60
    projection["note"] = ("Talk2DINO's schedule: COCO 2014 train (~83k images, ~414k captions), batch 128, "
                          "100 epochs; validation and checkpoint writes not included")
    result["talk2dino_schedule"] = projection

    print("\nsummary:")
    for key, value in result.items():
        if isinstance(value, dict):
            for k, v in value.items():
                print(f"  {key}.{k}: {v:.4g}" if isinstance(v, float) else f"  {key}.{k}: {v}")
        else:
            _show(result, key)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
