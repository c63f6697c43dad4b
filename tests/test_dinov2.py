"""DINOv2 in Flax vs PyTorch: random-weight checkpoints saved by transformers (`save_pretrained`, the Hub
layout) and original facebookresearch state dicts, converted from the files, compared on real photos at
224, 448 and non-square sizes; plus conversion errors, image errors and the CLI."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers
from PIL import Image

from sedino_jax import load_dinov2
from sedino_jax.cli import main as sedino_main
from sedino_jax.errors import ConversionError, ImageError, SedinoError
from sedino_jax.towers.dinov2 import Dinov2Model
from sedino_jax.towers.dinov2_block import gelu
from sedino_jax.towers.preprocessing import preprocess
from weights_conversion.dinov2 import convert
from weights_conversion.dinov2_reference import FacebookDinoVisionTransformer
from weights_conversion.state_dict import read_state_dict

TOL_FP32 = 1e-5
# bf16 bounds at about twice the error measured on the CPU (ViT-B width, 2 blocks, 2 photos): max relative
# error 6.8e-3 (attention logits; CLS 3.1e-3) with bf16 matmuls, 8.3e-3 with the bf16 residual stream too
TOL_BF16 = 1.4e-2
TOL_BF16_RESIDUAL = 1.7e-2


def perturb_(module: torch.nn.Module, seed: int) -> None:
    """Random weights far from identity: LayerScale gammas ~1 (not 1e-5), random LayerNorm params, Linear
    weights at 1/sqrt(fan_in) so every block changes the residual stream."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if "layer_scale" in name or ".ls" in name or "lambda" in name or "gamma" in name:
                p.copy_(1.0 + 0.3 * noise)
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * noise)
            elif name.endswith("bias"):
                p.copy_(0.1 * noise)
            elif p.ndim >= 2 and "token" not in name and "embed" not in name.split(".")[-1]:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(noise / fan_in**0.5)
            else:  # cls / register / mask tokens, position embeddings
                p.copy_(noise)


def rel_err(got, expected) -> float:
    got, expected = np.asarray(got, np.float32), np.asarray(expected, np.float32)
    assert got.shape == expected.shape, (got.shape, expected.shape)
    return float(np.abs(got - expected).max() / np.abs(expected).max())


def photo_batch(photos, name: str, hw: tuple[int, int]) -> np.ndarray:
    return preprocess(photos[name], shortest_edge=max(hw), crop_size=hw)  # (1, H, W, 3), real photo


# ------------------------------------------------------------------------------------------- references


def hf_outputs(model, images: np.ndarray) -> dict[str, np.ndarray]:
    """transformers' outputs; the last block's pre-softmax logits from its own q/k projections (hooked)."""
    attention = model.encoder.layer[-1].attention
    captured = {}
    hook = attention.register_forward_pre_hook(
        lambda mod, args, kwargs: captured.update(x=args[0] if args else kwargs["hidden_states"]),
        with_kwargs=True,
    )
    try:
        with torch.no_grad():
            out = model(
                pixel_values=torch.from_numpy(images.transpose(0, 3, 1, 2).copy()),
                output_attentions=True,
                output_hidden_states=True,
            )
            x = captured["x"]
            b, t, _ = x.shape
            heads = model.config.num_attention_heads
            q = attention.q_proj(x).view(b, t, heads, -1).transpose(1, 2)
            k = attention.k_proj(x).view(b, t, heads, -1).transpose(1, 2)
            logits = (q @ k.transpose(2, 3)) * attention.scaling
    finally:
        hook.remove()
    r = getattr(model.config, "num_register_tokens", 0) if "Registers" in type(model).__name__ else 0
    tokens = out.last_hidden_state.numpy()
    gh, gw = images.shape[1] // 14, images.shape[2] // 14
    return {
        "cls_token": tokens[:, 0],
        "register_tokens": tokens[:, 1 : 1 + r],
        "patch_tokens": tokens[:, 1 + r :].reshape(b, gh, gw, -1),
        "attn_logits": logits.numpy(),
        "attn_probs": out.attentions[-1].numpy(),
        "hidden_states": [h.numpy() for h in out.hidden_states],
    }


def fb_outputs(model: FacebookDinoVisionTransformer, images: np.ndarray) -> dict[str, np.ndarray]:
    with torch.no_grad():
        out = model(torch.from_numpy(images.transpose(0, 3, 1, 2).copy()))
    return {k: v.numpy() for k, v in out.items()}


def assert_parity(model: Dinov2Model, expected: dict, images: np.ndarray, tol: float, what: str) -> None:
    with jax.default_matmul_precision("highest"):
        out = model(images)
    for name in ("cls_token", "patch_tokens", "register_tokens", "attn_logits"):
        if expected[name].size == 0:
            assert getattr(out, name).size == 0
            continue
        err = rel_err(getattr(out, name), expected[name])
        assert err <= tol, f"{what}: {name} max relative error {err:.2e} > {tol:g}"
    if "attn_probs" in expected and tol == TOL_FP32:  # HF's own softmax of its own logits
        err = rel_err(jax.nn.softmax(out.attn_logits, axis=-1), expected["attn_probs"])
        assert err <= tol, f"{what}: attention probabilities {err:.2e}"


# ------------------------------------------------------------------------------------------- checkpoints


def save_hf(
    tmp_path_factory,
    name: str,
    *,
    registers: bool,
    seed: int,
    dtype=torch.float32,
    safe: bool = True,
    **config,
) -> tuple[Path, torch.nn.Module]:
    """A random `Dinov2Model` / `Dinov2WithRegistersModel` saved by save_pretrained, and the float32
    reference reloaded from those files (so both sides see the same stored, possibly rounded, weights)."""
    config_class = transformers.Dinov2WithRegistersConfig if registers else transformers.Dinov2Config
    model_class = transformers.Dinov2WithRegistersModel if registers else transformers.Dinov2Model
    defaults = dict(
        hidden_size=128, num_hidden_layers=3, num_attention_heads=2, image_size=518, patch_size=14
    )
    model = model_class(config_class(**{**defaults, **config}))
    perturb_(model, seed)
    directory = tmp_path_factory.mktemp(name)
    model.to(dtype).save_pretrained(directory)
    if not safe:  # transformers v5 writes only safetensors: make the older Hub layout, same names and dtype
        from safetensors.torch import load_file

        torch.save(load_file(directory / "model.safetensors"), directory / "pytorch_model.bin")
        (directory / "model.safetensors").unlink()
    reference = model_class.from_pretrained(
        directory, dtype=torch.float32, attn_implementation="eager"
    ).eval()
    return directory, reference


HF_CASES = {
    # name: (save_hf kwargs, [(photo, (H, W))])
    "plain_fp32_safetensors": (
        dict(registers=False, seed=1),
        [("astronaut", (224, 224)), ("chelsea", (448, 448)), ("voc", (266, 350))],
    ),
    "registers_bf16_safetensors": (
        dict(registers=True, seed=2, dtype=torch.bfloat16, num_attention_heads=4, num_hidden_layers=2),
        [("coffee", (224, 224)), ("chelsea", (448, 448)), ("voc", (308, 196)), ("astronaut", (182, 588))],
    ),
    "swiglu_fp16_bin": (
        dict(
            registers=False, seed=3, dtype=torch.float16, safe=False, use_swiglu_ffn=True, num_hidden_layers=2
        ),
        [("voc", (224, 224)), ("coffee", (210, 378))],
    ),
    "registers_swiglu_fp32_bin": (
        dict(registers=True, seed=4, safe=False, use_swiglu_ffn=True, num_hidden_layers=2),
        [("astronaut", (252, 224))],
    ),
    "grid16_fp32": (  # image_size 224: no interpolation at 224; same patch count but not square at 112×448
        dict(registers=False, seed=5, image_size=224, num_hidden_layers=2),
        [("astronaut", (224, 224)), ("coffee", (112, 448))],
    ),
}


@pytest.mark.parametrize("case", list(HF_CASES))
def test_hf_checkpoint_parity(case, photos, tmp_path_factory):
    kwargs, sizes = HF_CASES[case]
    directory, reference = save_hf(tmp_path_factory, case, **kwargs)
    if not kwargs.get("safe", True):
        assert (directory / "pytorch_model.bin").is_file()
    model = load_dinov2(directory)  # converted in memory from the files on disk
    expected_origin = "hf-registers" if kwargs["registers"] else "hf"
    assert model.config.origin == expected_origin
    assert model.config.num_register_tokens == (4 if kwargs["registers"] else 0)
    for photo, hw in sizes:
        images = photo_batch(photos, photo, hw)
        assert_parity(model, hf_outputs(reference, images), images, TOL_FP32, f"{case} {photo} {hw}")


def test_vit_b_width_parity_bf16_and_hidden_states(photos, tmp_path_factory, tmp_path):
    """A ViT-B/14-width model (768 wide, 12 heads, 2 blocks, registers): float32 at 224 and 448 through a
    converted checkpoint, bfloat16 compute within about twice its measured error, hidden states of chosen
    layers."""
    directory, reference = save_hf(
        tmp_path_factory,
        "vitb",
        registers=True,
        seed=6,
        hidden_size=768,
        num_attention_heads=12,
        num_hidden_layers=2,
    )
    out_dir = tmp_path / "vitb-converted"
    assert sedino_main(["convert", "dinov2", str(directory), str(out_dir)]) == 0
    model = load_dinov2(out_dir)
    assert (model.config.hidden_size, model.config.num_heads, model.config.patch_size) == (768, 12, 14)
    images_224 = np.concatenate(
        [photo_batch(photos, "astronaut", (224, 224)), photo_batch(photos, "voc", (224, 224))]
    )  # batch of two photos
    expected = hf_outputs(reference, images_224)
    assert_parity(model, expected, images_224, TOL_FP32, "ViT-B width 224")
    images_448 = photo_batch(photos, "chelsea", (448, 448))
    assert_parity(model, hf_outputs(reference, images_448), images_448, TOL_FP32, "ViT-B width 448")

    with jax.default_matmul_precision("highest"):
        out = model(images_224, hidden_layers=(0, 1, -1))
    assert sorted(out.hidden_states) == [0, 1, 2]
    for i in (0, 1, 2):
        assert rel_err(out.hidden_states[i], expected["hidden_states"][i]) <= TOL_FP32, i

    bf16 = load_dinov2(out_dir, dtype=jnp.bfloat16)
    assert bf16.params["blocks"]["attn"]["qkv"]["kernel"].dtype == jnp.bfloat16
    assert bf16.params["blocks"]["norm1"]["scale"].dtype == jnp.float32  # LayerNorm params stay float32
    assert_parity(bf16, expected, images_224, TOL_BF16, "ViT-B width bf16")
    # the throughput settings: q, k, v from three matmuls with the k and v biases folded away (exact in
    # float32), then with a bfloat16 residual stream as well
    split = load_dinov2(out_dir, split_qkv=True)
    assert_parity(split, expected, images_224, TOL_FP32, "ViT-B width, split q/k/v, folded biases")
    fast = load_dinov2(out_dir, dtype=jnp.bfloat16, split_qkv=True, residual_dtype=jnp.bfloat16)
    assert_parity(fast, expected, images_224, TOL_BF16_RESIDUAL, "ViT-B width, bf16 residual, split q/k/v")
    # the opt-in Pallas kernels (bias + residual + LayerNorm; fc1 + GELU), here through Pallas' interpreter
    fused = load_dinov2(out_dir, mlp_impl="pallas", norm_impl="pallas")
    assert_parity(fused, expected, images_224, TOL_FP32, "ViT-B width, Pallas kernels")
    fused = load_dinov2(
        out_dir, dtype=jnp.bfloat16, split_qkv=True, residual_dtype=jnp.bfloat16, norm_impl="pallas"
    )
    assert_parity(
        fused, expected, images_224, TOL_BF16_RESIDUAL, "ViT-B width, bf16 residual, Pallas LayerNorm"
    )
    scanned = load_dinov2(out_dir, scan_layers=True)
    assert_parity(scanned, expected, images_224, TOL_FP32, "ViT-B width, scan over blocks")
    with jax.default_matmul_precision("highest"):
        hidden = scanned(images_224, hidden_layers=(1,)).hidden_states
    assert list(hidden) == [1] and rel_err(hidden[1], expected["hidden_states"][1]) <= TOL_FP32


def test_gelu_is_pytorchs_exact_gelu():
    """The one-pass erf form equals torch's exact GELU in float32 to 1e-6 (float32 rounding at the scale of
    the activations); for x < -3.8 XLA's float32 erf is -1, so GELU gives 0 where torch gives ~1e-7."""
    x = np.concatenate([np.linspace(-12, 12, 20001), np.random.default_rng(0).normal(size=5000) * 3])
    x = x.astype(np.float32)
    expected = torch.nn.functional.gelu(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(np.asarray(gelu(jnp.asarray(x))), expected, rtol=2e-6, atol=1e-6)
    bf16 = gelu(jnp.asarray(x, jnp.bfloat16))
    assert bf16.dtype == jnp.bfloat16


# ------------------------------------------------------------------------------------------- facebookresearch


def save_fb(
    tmp_path: Path, *, registers: int, swiglu: bool, seed: int, depth: int = 3, pos_grid: int = 37
) -> tuple[Path, FacebookDinoVisionTransformer]:
    mlp_dim = 344 if swiglu else 512  # swiglu: (int(512 * 2 / 3) + 7) // 8 * 8
    reference = FacebookDinoVisionTransformer(
        dim=128, depth=depth, heads=2, mlp_dim=mlp_dim, swiglu=swiglu, pos_grid=pos_grid, registers=registers
    )
    perturb_(reference, seed)
    suffix = "_reg4" if registers else ""
    path = tmp_path / f"dinov2_vitt14{suffix}_pretrain.pth"
    torch.save(reference.state_dict(), path)
    return path, reference.eval()


@pytest.mark.parametrize(
    "registers,swiglu,sizes",
    [
        (0, False, [("astronaut", (224, 224)), ("chelsea", (448, 448)), ("voc", (266, 350))]),
        (4, True, [("coffee", (224, 224)), ("voc", (308, 196)), ("astronaut", (182, 588))]),
    ],
    ids=["vit", "vit_reg4_swiglu"],
)
def test_facebookresearch_parity(registers, swiglu, sizes, photos, tmp_path):
    path, reference = save_fb(tmp_path, registers=registers, swiglu=swiglu, seed=7 + registers)
    params, config = convert(path)
    assert config.origin == ("facebookresearch-registers" if registers else "facebookresearch")
    assert (config.hidden_size, config.num_heads, config.num_layers) == (128, 2, 3)
    assert config.ffn == ("swiglu" if swiglu else "mlp") and config.num_register_tokens == registers
    model = Dinov2Model(config, params)
    for photo, hw in sizes:
        images = photo_batch(photos, photo, hw)
        assert_parity(model, fb_outputs(reference, images), images, TOL_FP32, f"fb reg={registers} {hw}")
    if registers:  # the CLI's --verify runs the facebookresearch reference on a photo
        assert sedino_main(["convert", "dinov2", str(path), str(tmp_path / "out"), "--verify"]) == 0
        assert (tmp_path / "out" / "config.json").is_file()
    else:  # negative control: the Hugging Face rule (size=, no offset) misses the tolerance
        hf_rule = Dinov2Model(dataclasses.replace(config, interpolate_offset=0.0), params)
        with jax.default_matmul_precision("highest"):
            out = hf_rule(images)
        assert rel_err(out.patch_tokens, fb_outputs(reference, images)["patch_tokens"]) > 10 * TOL_FP32


def _fb_to_hf_state(fb_state: dict, depth: int) -> dict:
    """facebookresearch names -> transformers v5 in-memory names (for loading the same weights into HF)."""
    hf = {
        "embeddings.cls_token": fb_state["cls_token"],
        "embeddings.mask_token": fb_state["mask_token"],
        "embeddings.position_embeddings": fb_state["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": fb_state["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": fb_state["patch_embed.proj.bias"],
        "layernorm.weight": fb_state["norm.weight"],
        "layernorm.bias": fb_state["norm.bias"],
    }
    if "register_tokens" in fb_state:
        hf["embeddings.register_tokens"] = fb_state["register_tokens"]
    for i in range(depth):
        f, h = f"blocks.{i}.", f"encoder.layer.{i}."
        for j, name in enumerate(("q_proj", "k_proj", "v_proj")):
            hf[h + f"attention.{name}.weight"] = fb_state[f + "attn.qkv.weight"].chunk(3)[j]
            hf[h + f"attention.{name}.bias"] = fb_state[f + "attn.qkv.bias"].chunk(3)[j]
        for a, b in (
            ("attn.proj", "attention.o_proj"),
            ("norm1", "norm1"),
            ("norm2", "norm2"),
            ("mlp.fc1", "mlp.fc1"),
            ("mlp.fc2", "mlp.fc2"),
        ):
            hf[h + b + ".weight"], hf[h + b + ".bias"] = (
                fb_state[f + a + ".weight"],
                fb_state[f + a + ".bias"],
            )
        hf[h + "layer_scale1.lambda1"], hf[h + "layer_scale2.lambda1"] = (
            fb_state[f + "ls1.gamma"],
            fb_state[f + "ls2.gamma"],
        )
    return hf


def test_facebookresearch_reference_is_the_hf_architecture(photos, tmp_path):
    """The PyTorch reference for .pth files equals transformers' model on the same weights where the two
    must agree: without interpolation (grid 16 at 224), and everywhere for register models (same rule)."""
    for registers, pos_grid, sizes in ((0, 16, [(224, 224)]), (4, 37, [(224, 224), (308, 196)])):
        _, reference = save_fb(
            tmp_path, registers=registers, swiglu=False, seed=11, depth=2, pos_grid=pos_grid
        )
        hf_class = transformers.Dinov2WithRegistersModel if registers else transformers.Dinov2Model
        hf_config_class = transformers.Dinov2WithRegistersConfig if registers else transformers.Dinov2Config
        hf = hf_class(
            hf_config_class(
                hidden_size=128,
                num_hidden_layers=2,
                num_attention_heads=2,
                image_size=pos_grid * 14,
                patch_size=14,
            )
        ).eval()
        missing, unexpected = hf.load_state_dict(_fb_to_hf_state(reference.state_dict(), 2), strict=False)
        assert not missing and not unexpected, (missing, unexpected)
        hf.set_attn_implementation("eager")
        for hw in sizes:
            images = photo_batch(photos, "voc", hw)
            ours, theirs = fb_outputs(reference, images), hf_outputs(hf, images)
            for name in ("cls_token", "patch_tokens", "attn_logits"):
                assert rel_err(ours[name], theirs[name]) <= 1e-5, (registers, hw, name)


# ------------------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def small_hf(tmp_path_factory) -> Path:
    directory, _ = save_hf(tmp_path_factory, "small", registers=False, seed=12, num_hidden_layers=2)
    return directory


def test_broken_checkpoint_names_every_bad_tensor(small_hf, tmp_path):
    from safetensors.numpy import save_file

    state = read_state_dict(small_hf)
    del state["encoder.layer.1.norm2.bias"]
    state["encoder.layer.0.attention.extra.weight"] = np.zeros((3, 4), np.float32)
    state["encoder.layer.0.mlp.fc1.weight"] = np.zeros((513, 128), np.float32)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((small_hf / "config.json").read_text())
    save_file(state, str(broken / "model.safetensors"))
    with pytest.raises(ConversionError) as info:
        convert(broken)
    message = str(info.value)
    assert "missing     encoder.layer.1.norm2.bias: expected shape (128,)" in message
    assert "unexpected  encoder.layer.0.attention.extra.weight: shape (3, 4)" in message
    assert (
        "mis-shaped  encoder.layer.0.mlp.fc1.weight: checkpoint has (513, 128), expected (512, 128)"
        in message
    )

    # nothing is left at OUT (or beside it) when conversion fails, through the CLI
    out = tmp_path / "out" / "dinov2"
    out.parent.mkdir()
    assert sedino_main(["convert", "dinov2", str(broken), str(out)]) == 2
    assert list(out.parent.iterdir()) == []


def test_broken_facebookresearch_checkpoint(tmp_path):
    path, reference = save_fb(tmp_path, registers=0, swiglu=False, seed=13, depth=2)
    state = reference.state_dict()
    state["blocks.1.attn.qkv.weight"] = torch.zeros(383, 128)
    del state["blocks.0.ls2.gamma"]
    torch.save(state, path)
    with pytest.raises(ConversionError) as info:
        convert(path)
    message = str(info.value)
    assert "blocks.1.attn.qkv.weight: checkpoint has (383, 128), expected (384, 128)" in message
    assert "missing     blocks.0.ls2.gamma: expected shape (128,)" in message


def test_bad_images(small_hf):
    model = load_dinov2(small_hf)
    with pytest.raises(
        ImageError, match=r"multiples of the patch size 14; got height 225 \(nearest: 224 or 238\)"
    ):
        model(np.zeros((1, 225, 224, 3), np.float32))
    with pytest.raises(ImageError, match="3 channels"):
        model(np.zeros((1, 224, 224, 4), np.float32))
    with pytest.raises(ImageError, match="NCHW"):
        model(np.zeros((1, 3, 224, 224), np.float32))
    with pytest.raises(ImageError, match=r"images\[None\]"):
        model(np.zeros((224, 224, 3), np.float32))
    with pytest.raises(SedinoError, match=r"hidden_layers \[5\] out of range: this model has 2 blocks"):
        model(np.zeros((1, 28, 28, 3), np.float32), hidden_layers=(5,))
    with pytest.raises(ImageError, match="multiples of the patch size"):  # the pure function checks too
        model.module.apply({"params": model.params}, jnp.zeros((1, 100, 112, 3)))


def test_cli_overwrite_verify_and_pure_function(small_hf, tmp_path, capsys, photos):
    out = tmp_path / "converted"
    assert sedino_main(["convert", "dinov2", str(small_hf), str(out), "--verify"]) == 0
    printed = capsys.readouterr().out
    errors = [
        float(line.split()[-1])
        for line in printed.splitlines()
        if line.strip().startswith(("224x224", "224x308"))
    ]
    assert len(errors) == 6 and max(errors) <= TOL_FP32, printed  # cls, patches, attention at two sizes
    assert sedino_main(["convert", "dinov2", str(small_hf), str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert sedino_main(["convert", "dinov2", str(small_hf), str(out), "--overwrite"]) == 0

    model = load_dinov2(out)
    images = photo_batch(photos, "coffee", (224, 224))
    with jax.default_matmul_precision("highest"):
        jitted = model(images)
        pure = model.module.apply({"params": model.params}, jnp.asarray(images))
    np.testing.assert_allclose(np.asarray(pure.cls_token), np.asarray(jitted.cls_token), rtol=1e-6, atol=1e-6)
    assert pure.attn_logits.shape == (1, 2, 257, 257) and pure.register_tokens.shape == (1, 0, 128)


def test_missing_source_and_offline_hub(tmp_path, monkeypatch):
    with pytest.raises(ConversionError, match="does not exist"):
        convert(tmp_path / "nothing-here")
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(
        ConversionError,
        match="'facebook/dinov2-base' is not a local path, and fetching it from the Hugging Face Hub failed",
    ):
        convert("facebook/dinov2-base")


@pytest.mark.skipif(
    not os.environ.get("SEDINO_DINOV2_CHECKPOINT"),
    reason="set SEDINO_DINOV2_CHECKPOINT to a real DINOv2 checkpoint (HF dir or .pth) to run",
)
def test_real_checkpoint(photos):
    from weights_conversion.dinov2 import verify

    source = os.environ["SEDINO_DINOV2_CHECKPOINT"]
    params, config = convert(source)
    results = verify(source, params, config, image=photos["voc"])
    assert max(rel for per_size in results.values() for _, rel in per_size.values()) <= 1e-4


def test_in_memory_v5_names_convert_like_hub_names(tmp_path):
    """`torch.save(model.state_dict())` under transformers v5 has q_proj / gate_proj / up_proj names; they
    must give the same params as the Hub names save_pretrained writes."""
    config = transformers.Dinov2Config(
        hidden_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        use_swiglu_ffn=True,
        image_size=56,
        patch_size=14,
    )
    model = transformers.Dinov2Model(config)
    perturb_(model, 21)
    model.save_pretrained(tmp_path)
    names = set(read_state_dict(tmp_path))
    assert (
        "encoder.layer.0.attention.attention.query.weight" in names
        and "encoder.layer.0.mlp.weights_in.weight" in names
    )
    torch.save(model.state_dict(), tmp_path / "in_memory.pth")
    assert "encoder.layer.0.mlp.gate_proj.weight" in model.state_dict()
    from_hub_names, _ = convert(tmp_path)
    from_memory_names, _ = convert(tmp_path / "in_memory.pth")
    jax.tree.map(np.testing.assert_array_equal, from_hub_names, from_memory_names)
    sharded = tmp_path / "sharded"  # a sharded save_pretrained directory (index + several files)
    model.save_pretrained(sharded, max_shard_size="50KB")
    assert (sharded / "model.safetensors.index.json").is_file()
    jax.tree.map(np.testing.assert_array_equal, from_hub_names, convert(sharded)[0])


def test_num_heads_flag_sets_the_head_count_of_a_facebookresearch_checkpoint(photos, tmp_path):
    """Widths other than 64 per head cannot be seen in a .pth: --num-heads gives them; the default
    (width / 64) is a different model, which the reference shows."""
    reference = FacebookDinoVisionTransformer(dim=128, depth=2, heads=4, mlp_dim=512, swiglu=False,
                                              pos_grid=37, registers=0)
    perturb_(reference, 21)
    path = tmp_path / "dinov2_vitt14_heads4.pth"
    torch.save(reference.state_dict(), path)
    images = photo_batch(photos, "chelsea", (224, 224))
    expected = fb_outputs(reference.eval(), images)

    assert sedino_main(["convert", "dinov2", str(path), str(tmp_path / "four"), "--num-heads", "4"]) == 0
    four = load_dinov2(tmp_path / "four")
    assert four.config.num_heads == 4
    assert_parity(four, expected, images, TOL_FP32, "--num-heads 4")

    assert sedino_main(["convert", "dinov2", str(path), str(tmp_path / "default")]) == 0
    default = load_dinov2(tmp_path / "default")
    assert default.config.num_heads == 2  # 128 / 64
    with jax.default_matmul_precision("highest"):
        wrong = default(images)
    assert rel_err(wrong.patch_tokens, expected["patch_tokens"]) > 100 * TOL_FP32


def test_verify_runs_on_the_image_given(small_hf, photos, tmp_path, monkeypatch, capsys):
    """--image PHOTO is the photo --verify compares on; an unreadable one is a one-line error."""
    import weights_conversion.dinov2 as conversion

    photo_path = tmp_path / "coffee.png"
    Image.fromarray(photos["coffee"]).save(photo_path)
    seen = []
    real_verify = conversion.verify

    def spy(source, params, config, *, image=None):
        seen.append(image)
        return real_verify(source, params, config, image=image)

    monkeypatch.setattr(conversion, "verify", spy)
    out = tmp_path / "out"
    args = ["convert", "dinov2", str(small_hf), str(out), "--verify", "--image", str(photo_path)]
    assert sedino_main(args) == 0
    assert len(seen) == 1 and np.array_equal(seen[0], photos["coffee"])
    capsys.readouterr()
    assert sedino_main(["convert", "dinov2", str(small_hf), str(tmp_path / "out2"), "--verify",
                        "--image", str(tmp_path / "missing.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--image" in err[0] and not (tmp_path / "out2").exists()
