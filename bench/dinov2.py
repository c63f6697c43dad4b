"""DINOv2 ViT-B/14 forward throughput: sedino-jax (Flax) vs Hugging Face PyTorch `Dinov2Model`, same run.

    PYTHONUNBUFFERED=1 PYTHONPATH=. python3 bench/dinov2.py            # GPU: batch 1, 64, 256 at 224, bf16
    PYTHONPATH=. python bench/dinov2.py --smoke                         # CPU: tiny sizes, checks the script
    PYTHONPATH=. python3 bench/dinov2.py --batches 256 --variants unrolled,split-bf16res --profile /tmp/p

Random weights (perturbed so no block is near identity). PyTorch: eager (no torch.compile), the default
attention (SDPA), bf16 autocast. JAX: bf16 compute, float32 LayerNorm/softmax, variants below. Each figure:
median over repeats after warm-up, `block_until_ready` / `cuda.synchronize` around every call. Output
includes `attn_logits` (B, 12, 257, 257) float32 for the last block. First a parity check at batch 1.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers
from benchutil import gpu_kernel_table, median_seconds, rel_err

from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model
from weights_conversion.dinov2 import convert_state

# key -> (name, Dinov2Model kwargs); each unrolled variant costs ~26 s of GPU autotuning per batch size
VARIANTS = {
    # the defaults: bf16 matmul weights, cuDNN attention, Pallas LayerNorm from 16,384 rows, XLA elsewhere
    "unrolled": ("unrolled, cuDNN attn, bf16 params", dict(param_dtype=jnp.bfloat16)),
    "xla-norm": ("unrolled, cuDNN, XLA LayerNorm fusions", dict(param_dtype=jnp.bfloat16, norm_impl="xla")),
    "scan": ("scan, cuDNN attn, bf16 params", dict(param_dtype=jnp.bfloat16, scan_layers=True)),
    "bf16-residual": (
        "unrolled, cuDNN, bf16 residual",
        dict(param_dtype=jnp.bfloat16, residual_dtype=jnp.bfloat16),
    ),
    "xla-attn": ("unrolled, XLA attn, bf16 params", dict(param_dtype=jnp.bfloat16, attention_impl="xla")),
    "fp32-params": ("unrolled, cuDNN, fp32 params", dict(param_dtype=jnp.float32)),
    "split-qkv": ("unrolled, cuDNN, split q/k/v matmuls", dict(param_dtype=jnp.bfloat16, split_qkv=True)),
    "split-bf16res": (
        "unrolled, cuDNN, split q/k/v, bf16 residual",
        dict(param_dtype=jnp.bfloat16, split_qkv=True, residual_dtype=jnp.bfloat16),
    ),
    "pallas-norm": (
        "unrolled, cuDNN, Pallas bias+residual+LayerNorm",
        dict(param_dtype=jnp.bfloat16, norm_impl="pallas"),
    ),
    "pallas-mlp": (
        "unrolled, cuDNN, Pallas fc1+GELU",
        dict(param_dtype=jnp.bfloat16, mlp_impl="pallas"),
    ),
    "split-bf16res-xla-norm": (
        "unrolled, cuDNN, split q/k/v, bf16 residual, XLA LayerNorm fusions",
        dict(param_dtype=jnp.bfloat16, split_qkv=True, residual_dtype=jnp.bfloat16, norm_impl="xla"),
    ),
    "split-bf16res-pallas-norm": (
        "unrolled, cuDNN, split q/k/v, bf16 residual, Pallas bias+residual+LayerNorm",
        dict(param_dtype=jnp.bfloat16, split_qkv=True, residual_dtype=jnp.bfloat16, norm_impl="pallas"),
    ),
}


def hf_model(smoke: bool, device: str) -> tuple[torch.nn.Module, dict]:
    size = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=2) if smoke else {}
    hf_config = transformers.Dinov2Config(image_size=518, patch_size=14, **size)  # ViT-B/14 by default
    torch.manual_seed(0)
    model = transformers.Dinov2Model(hf_config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "layer_scale" in name or "norm" in name:
                p.copy_(1.0 + 0.1 * torch.randn_like(p))  # gammas ~1 (not 1e-5): every block matters
            else:
                p.add_(0.02 * torch.randn_like(p))
    return model.to(device), hf_config.to_dict()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "--smoke", action="store_true", help="tiny model and sizes on CPU (checks the script)"
    )
    parser.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,64,256)")
    parser.add_argument(
        "--all-variants", action="store_true", help="every variant in VARIANTS (default: the first two)"
    )
    parser.add_argument(
        "--variants", default=None, help=f"comma list of {', '.join(VARIANTS)} (default: the first two)"
    )
    parser.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="profile each variant at the largest batch, traces in DIR",
    )
    parser.add_argument(
        "--hlo", default=None, metavar="DIR", help="write each variant's optimised HLO to DIR"
    )
    args = parser.parse_args()
    keys = args.variants.split(",") if args.variants else list(VARIANTS)[: None if args.all_variants else 2]
    unknown = sorted(set(keys) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown --variants {unknown}; expected some of {', '.join(VARIANTS)}")
    gpu = torch.cuda.is_available() and not args.smoke
    device = "cuda" if gpu else "cpu"
    batches = [int(b) for b in (args.batches or ("1,2" if args.smoke else "1,64,256")).split(",")]
    size = 56 if args.smoke else 224
    repeats = {1: 50, 64: 20}.get
    if gpu:
        name = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True
        ).stdout.strip()
        print(f"card: {name}; jax {jax.__version__} {jax.devices()[0]}; torch {torch.__version__}")

    model, hf_config = hf_model(args.smoke, device)
    state = {k: v.detach().float().cpu().numpy() for k, v in model.state_dict().items()}  # v5 names
    params, config = convert_state("hf", state, hf_config)
    assert isinstance(config, Dinov2Config)

    # -- parity at batch 1 (float32 highest vs PyTorch float32; bf16 variants vs the same)
    rng = np.random.default_rng(0)
    images = rng.normal(size=(1, size, size, 3)).astype(np.float32)  # batch 1: reuses its compile
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(images.transpose(0, 3, 1, 2).copy()).to(device))
    ref_tokens = ref.last_hidden_state.float().cpu().numpy()
    with jax.default_matmul_precision("highest"):
        out = Dinov2Model(config, params, scan_layers=True)(images)  # scan: compiles in seconds
    print(
        f"parity fp32 (highest) vs PyTorch fp32: cls {rel_err(out.cls_token, ref_tokens[:, 0]):.2e}, "
        f"patches {rel_err(out.patch_tokens.reshape(1, -1, config.hidden_size), ref_tokens[:, 1:]):.2e}"
    )

    variants = dict(VARIANTS[k] for k in keys)
    if not gpu:
        for kwargs in variants.values():
            kwargs.pop("attention_impl", None)
            kwargs.pop("mlp_impl", None)
            kwargs.pop("norm_impl", None)
    models = {name: Dinov2Model(config, params, dtype=jnp.bfloat16, **kw) for name, kw in variants.items()}
    # -- throughput
    rows = []
    autocast = torch.autocast(device_type=device, dtype=torch.bfloat16)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False  # a float32 reference
    for batch in batches:
        reps = repeats(batch, 10) if gpu else 3
        pixels = torch.randn(batch, 3, size, size, device=device)

        def torch_call(pixels=pixels):
            with torch.no_grad(), autocast:
                model(pixel_values=pixels)
            if gpu:
                torch.cuda.synchronize()

        t = median_seconds(torch_call, reps, warmup=3)
        rows.append((batch, "PyTorch HF eager, bf16 autocast", t))
        print(f"batch {batch:4d}  {rows[-1][1]:38s} {t * 1e3:8.2f} ms {batch / t:9.0f} img/s")
        x_host = rng.normal(size=(batch, size, size, 3)).astype(np.float32)
        x = jax.device_put(jnp.asarray(x_host))
        with torch.no_grad():
            ref_b = model(pixel_values=torch.from_numpy(x_host.transpose(0, 3, 1, 2).copy()).to(device))
        ref_b = ref_b.last_hidden_state.float().cpu().numpy()  # (B, T, D) float32 reference
        for name, m in models.items():

            def jax_call(m=m, x=x):
                jax.block_until_ready(m(x))

            start = time.perf_counter()
            jax_call()  # compile
            print(f"  (compile + first call {name}: {time.perf_counter() - start:.1f} s)")
            t = median_seconds(jax_call, reps, warmup=3)
            rows.append((batch, name, t))
            out = m(x)
            err = rel_err(out.patch_tokens.reshape(batch, -1, config.hidden_size), ref_b[:, 1:])
            print(
                f"batch {batch:4d}  {'JAX ' + name:38s} {t * 1e3:8.2f} ms {batch / t:9.0f} img/s  "
                f"(patches vs PyTorch fp32 {err:.1e}, cls {rel_err(out.cls_token, ref_b[:, 0]):.1e})"
            )
            if args.hlo:
                os.makedirs(args.hlo, exist_ok=True)
                hlo = m._forward.lower(m._variables, x, hidden_layers=()).compile().as_text()
                with open(f"{args.hlo}/{re.sub(r'[^A-Za-z0-9]+', '_', name)}_b{batch}.txt", "w") as f:
                    f.write(hlo)
            if args.profile and batch == max(batches):
                print(f"  profile of {name}, batch {batch}:")
                gpu_kernel_table(jax_call, f"{args.profile}/{len(rows)}", repeats=3, top=25)

    print("\n| batch | implementation | ms / batch | images/s | vs PyTorch |")
    print("|---:|---|---:|---:|---:|")
    base = {b: t for b, n, t in rows if n.startswith("PyTorch")}
    for batch, name, t in rows:
        print(f"| {batch} | {name} | {t * 1e3:.2f} | {batch / t:,.0f} | {base[batch] / t:.2f}× |")


if __name__ == "__main__":
    main()
