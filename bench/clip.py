"""CLIP ViT-B/16 throughput: JAX towers vs Hugging Face PyTorch, same random weights, same run.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/clip.py            # GPU: batch 256, fp32 and bf16
    PYTHONPATH=. python3 bench/clip.py --smoke                       # CPU: a tiny config, checks the script

Measures texts/s (77-token CLIP texts) and images/s (224×224) at one batch size: JAX fp32 (XLA's default
matmul precision), JAX bf16 (params fp32, compute bf16, LayerNorm statistics fp32; attention through
`towers.layers.dot_product_attention`, i.e. cuDNN on NVIDIA, and the portable XLA attention), against
`CLIPModel.get_text_features / get_image_features` in fp32 (TF32 off, PyTorch's matmul default), fp32
with TF32, and bf16 autocast. Also checks the features: JAX fp32 at "highest" precision against PyTorch
fp32, bf16 against that. Timing: warm-up, then the median over repeats of a synchronised call.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from benchutil import median_seconds, rel_err


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true", help="tiny config on CPU, 2 repeats")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--jax-variants", default="bf16,fp32,bf16 xla-attn",
                        help="comma list; each costs two compiles (~20-30 s each for ViT-B on a GPU)")
    parser.add_argument("--skip-highest", action="store_true",
                        help="skip the JAX fp32 'highest'-precision parity check (two more compiles)")
    args = parser.parse_args()

    import torch
    from transformers import CLIPConfig as HFConfig
    from transformers import CLIPModel

    import sedino_jax.towers.clip as clip_module
    from sedino_jax.towers import layers
    from sedino_jax.towers.clip import ClipConfig, ClipModule
    from sedino_jax.towers.tokenizer import tokenize
    from weights_conversion.clip import hf_to_params

    if args.smoke:
        args.batch, args.repeats = 4, 2
        hf_config = HFConfig(
            text_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=1,
                             num_attention_heads=1),
            vision_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=1,
                               num_attention_heads=1, image_size=32, patch_size=16),
            projection_dim=32,
        )
    else:  # openai/clip-vit-base-patch16's architecture
        hf_config = HFConfig(
            text_config=dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12,
                             num_attention_heads=8, eos_token_id=2),
            vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12,
                               num_attention_heads=12, image_size=224, patch_size=16),
            projection_dim=512,
        )
    device = "cuda" if torch.cuda.is_available() else "cpu"
    card = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    print(f"device: {card}; jax {jax.__version__} {jax.devices()[0].platform}; torch {torch.__version__}")
    torch.manual_seed(0)
    hf = CLIPModel(hf_config).eval()
    params = hf_to_params({k: v.numpy() for k, v in hf.state_dict().items()}, ClipConfig.from_hf(hf_config))
    hf = hf.to(device)
    config = ClipConfig.from_hf(hf_config)
    params = jax.device_put(params)

    words = "pick up the red block and put it in the blue bowl on the left of the table".split()
    texts = [" ".join(words[: 3 + i % (len(words) - 2)]) + f" {i}" for i in range(args.batch)]
    try:
        ids = tokenize(texts)  # (B, 77)
    except ImportError as error:  # no `regex` on this machine: same shapes, EOT at varied positions
        print(f"tokenizer unavailable ({error}); using synthetic ids")
        ids = np.zeros((args.batch, 77), np.int32)
        for i in range(args.batch):
            n = 4 + i % 20
            ids[i, 0], ids[i, 1:n], ids[i, n] = 49406, 320 + np.arange(n - 1), 49407
    s = config.vision.image_size
    images = np.random.default_rng(0).standard_normal((args.batch, s, s, 3)).astype(np.float32)
    ids_j, images_j = jnp.asarray(ids), jnp.asarray(images)
    ids_t = torch.from_numpy(ids.astype(np.int64)).to(device)
    images_t = torch.from_numpy(images.transpose(0, 3, 1, 2).copy()).to(device)

    def jax_fns(dtype, attention: str | None):
        module = ClipModule(config, dtype)
        # The attention implementation is chosen per call in layers.dot_product_attention; pin it here.
        attn = functools.partial(layers.dot_product_attention, implementation=attention)
        clip_module.dot_product_attention = attn
        text = jax.jit(lambda p, x: module.apply({"params": p}, x, method=ClipModule.encode_text)[0])
        image = jax.jit(
            lambda p, x: module.apply({"params": p}, x.astype(dtype), method=ClipModule.encode_image)[0]
        )
        # Compile now, while the attention choice is patched in.
        t0 = time.perf_counter()
        text_out = text(params, ids_j).block_until_ready()
        image_out = image(params, images_j).block_until_ready()
        compile_s = time.perf_counter() - t0
        return text, image, text_out, image_out, compile_s

    results, errors = [], {}
    # Reference features: PyTorch fp32 (TF32 off); JAX fp32 at highest precision is checked last.
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    with torch.inference_mode():
        ref_text = hf.get_text_features(input_ids=ids_t).pooler_output.float().cpu().numpy()
        ref_image = hf.get_image_features(pixel_values=images_t).pooler_output.float().cpu().numpy()

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    torch_variants = (("fp32", False, False), ("fp32 tf32", False, True), ("bf16 autocast", True, False))
    for name, autocast, tf32 in torch_variants:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32

        def run_text(autocast=autocast):
            with torch.inference_mode(), torch.autocast(device, dtype=torch.bfloat16, enabled=autocast):
                out = hf.get_text_features(input_ids=ids_t).pooler_output
            sync()
            return out

        def run_image(autocast=autocast):
            with torch.inference_mode(), torch.autocast(device, dtype=torch.bfloat16, enabled=autocast):
                out = hf.get_image_features(pixel_values=images_t).pooler_output
            sync()
            return out

        if autocast:
            errors["torch bf16 autocast vs torch fp32"] = (
                rel_err(run_text().float().cpu().numpy(), ref_text),
                rel_err(run_image().float().cpu().numpy(), ref_image),
            )
        t_text = median_seconds(run_text, args.repeats)
        t_image = median_seconds(run_image, args.repeats)
        results.append((f"torch {name}", args.batch / t_text, args.batch / t_image, float("nan")))
        print(f"torch {name}: {results[-1][1]:.0f} texts/s, {results[-1][2]:.0f} images/s")

    # Most informative first: a run cut short by its time limit still printed these lines.
    variants = [("bf16", jnp.bfloat16, None), ("fp32", jnp.float32, "xla"),
                ("bf16 xla-attn", jnp.bfloat16, "xla")]
    wanted = {v.strip() for v in args.jax_variants.split(",")}
    for name, dtype, attention in [v for v in variants if v[0] in wanted]:
        try:
            text, image, text_out, image_out, compile_s = jax_fns(dtype, attention)
        except Exception as error:  # e.g. a cuDNN attention shape it does not take
            print(f"jax {name}: failed: {type(error).__name__}: {str(error)[:300]}")
            continue
        errors[f"jax {name} vs torch fp32"] = (rel_err(text_out, ref_text), rel_err(image_out, ref_image))
        t_text = median_seconds(lambda text=text: text(params, ids_j).block_until_ready(), args.repeats)
        t_image = median_seconds(lambda image=image: image(params, images_j).block_until_ready(),
                                  args.repeats)
        results.append((f"jax {name}", args.batch / t_text, args.batch / t_image, compile_s))
        print(f"jax {name}: {results[-1][1]:.0f} texts/s, {results[-1][2]:.0f} images/s "
              f"(compile {compile_s:.1f} s)")

    if not args.skip_highest:
        with jax.default_matmul_precision("highest"):
            _, _, text_hi, image_hi, _ = jax_fns(jnp.float32, "xla")
        errors["jax fp32 (highest) vs torch fp32"] = (rel_err(text_hi, ref_text),
                                                      rel_err(image_hi, ref_image))

    print(f"\nCLIP ViT-B/16 random weights, batch {args.batch}, {card}, median of {args.repeats}")
    print(f"{'variant':24s} {'texts/s':>10s} {'images/s':>10s} {'compile s':>10s}")
    for name, tps, ips, compile_s in results:
        print(f"{name:24s} {tps:10.0f} {ips:10.0f} {compile_s:10.1f}")
    print(f"\n{'max relative error':40s} {'text':>9s} {'image':>9s}")
    for name, (text_err, image_err) in errors.items():
        print(f"{name:40s} {text_err:9.2e} {image_err:9.2e}")
    if os.environ.get("OUT"):
        with open(os.path.join(os.environ["OUT"], "clip_bench.json"), "w") as f:
            json.dump({"card": card, "batch": args.batch, "results": results, "errors": errors}, f, indent=1)


if __name__ == "__main__":
    main()
