"""CLIP towers and conversion against Hugging Face's PyTorch `CLIPModel` (random weights, saved to disk).

Checkpoints are made here with transformers' real architecture code and every parameter perturbed (so a
swapped LayerNorm scale/bias or a missing transpose cannot hide behind default initialisation). The OpenAI
and open_clip layouts are re-exported from the same model with torch ops in this file, and the OpenAI
naming is itself checked against `torch.nn.MultiheadAttention`, which defines what `in_proj_weight` means.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np
import pytest
import torch

from sedino_jax import load_clip
from sedino_jax.cli import main
from sedino_jax.errors import ConversionError, ImageError, SedinoError
from sedino_jax.towers.clip import ClipConfig, ClipModel, preprocess_images
from weights_conversion.clip import convert

TEXTS = [
    "a photo of a cat",
    "",
    "Pick up the RED block, then put it in the bowl!",
    "emoji 🤖 and café",
    "a very long instruction " * 30,  # truncated to 77 tokens
]

# Two configs: a small one with projection 512 and the new-style eos_token_id (first-EOS pooling), head
# width 64 as in every OpenAI model (the OpenAI layout's head count is inferred as width / 64), and one
# with ViT-B widths (text 512/8 heads, vision 768/12 heads), the legacy eos_token_id=2 (argmax pooling)
# and exact GELU, one layer each to keep CPU time low.
CONFIGS = {
    "small-p512": dict(
        text_config=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=2),
        vision_config=dict(hidden_size=128, intermediate_size=192, num_hidden_layers=2, num_attention_heads=2,
                           image_size=32, patch_size=8),
        projection_dim=512,
    ),
    "vitb-width": dict(
        text_config=dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=1, num_attention_heads=8,
                         eos_token_id=2, hidden_act="gelu"),
        vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=1,
                           num_attention_heads=12, image_size=48, patch_size=16, hidden_act="gelu"),
        projection_dim=256,
    ),
}


def _rel(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(ours - ref)) / np.max(np.abs(ref)))


def _make_hf(name: str, seed: int = 0):
    from transformers import CLIPConfig, CLIPModel

    torch.manual_seed(seed)
    model = CLIPModel(CLIPConfig(**CONFIGS[name])).eval()
    with torch.no_grad():
        for param in model.parameters():
            param.add_(0.05 * torch.randn_like(param))
    return model


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def hf_clip(request, tmp_path_factory):
    model = _make_hf(request.param)
    directory = tmp_path_factory.mktemp(f"hf_clip_{request.param}")
    model.save_pretrained(directory)
    return model, directory


@pytest.fixture(scope="module")
def small_hf(tmp_path_factory):
    model = _make_hf("small-p512", seed=1)
    directory = tmp_path_factory.mktemp("hf_clip_small")
    model.save_pretrained(directory)
    return model, directory


def _hf_text(model, ids: np.ndarray):
    with torch.no_grad():
        out = model.get_text_features(input_ids=torch.from_numpy(ids.astype(np.int64)))
        tokens = model.text_model(input_ids=torch.from_numpy(ids.astype(np.int64)))
    return out.pooler_output.numpy(), tokens.pooler_output.numpy(), tokens.last_hidden_state.numpy()


def _hf_image(model, pixels: np.ndarray):
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2)))
        out = model.get_image_features(pixel_values=x)
        vision = model.vision_model(pixel_values=x)
    return out.pooler_output.numpy(), vision.pooler_output.numpy(), vision.last_hidden_state.numpy()


def _check_parity(model: ClipModel, hf, photos, tol: float = 1e-5):
    ids = model.tokenize(TEXTS)
    ref_features, ref_pooled, ref_tokens = _hf_text(hf, ids)
    assert _rel(model.encode_text(TEXTS), ref_features) < tol
    pooled, tokens = model.text_tower(ids)
    assert _rel(pooled, ref_pooled) < tol and _rel(tokens, ref_tokens) < tol

    pixels = model.preprocess(list(photos.values()))
    ref_features, ref_pooled, ref_tokens = _hf_image(hf, pixels)
    features = model.encode_image(pixels)
    assert features.shape == (len(photos), hf.config.projection_dim)
    assert _rel(features, ref_features) < tol
    pooled, tokens = model.image_tower(pixels)
    assert _rel(pooled, ref_pooled) < tol and _rel(tokens, ref_tokens) < tol


# ------------------------------------------------------------------------------------- Hugging Face dirs
def test_hf_directory_through_cli(hf_clip, photos, tmp_path):
    hf, directory = hf_clip
    out = tmp_path / "clip"
    assert main(["convert", "clip", str(directory), str(out)]) == 0
    model = load_clip(out)
    assert model.config == ClipConfig.from_hf(hf.config)
    assert model.projection_dim == hf.config.projection_dim
    _check_parity(model, hf, photos)


def test_hf_directory_in_memory_and_batching(small_hf):
    hf, directory = small_hf
    params, config = convert(directory)
    model = ClipModel(config, params, max_batch=4)
    texts = [f"a photo of {n} dogs" for n in range(7)]  # chunks of 4 and 3 (padded to 4)
    batched = np.asarray(model.encode_text(texts))
    assert batched.shape == (7, 512)
    singles = np.concatenate([np.asarray(model.encode_text([t])) for t in texts])
    np.testing.assert_allclose(batched, singles, rtol=1e-5, atol=1e-6)
    assert _rel(batched, _hf_text(hf, model.tokenize(texts))[0]) < 1e-5


def test_bfloat16_is_close(small_hf):
    hf, directory = small_hf
    model = load_clip(directory, dtype=jnp.bfloat16)
    features = model.encode_text(TEXTS[:3])
    assert features.dtype == jnp.float32
    assert _rel(features, _hf_text(hf, model.tokenize(TEXTS[:3]))[0]) < 1.5e-2  # measured 7.5e-3 (CPU)


def test_verify_prints_errors(small_hf, tmp_path, capsys):
    _, directory = small_hf
    assert main(["convert", "clip", str(directory), str(tmp_path / "out"), "--verify"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("verify")]
    assert len(lines) == 2 and "text" in lines[0] and "image" in lines[1]
    for line in lines:
        assert float(line.rsplit(" ", 1)[-1]) < 1e-5


# ----------------------------------------------------------------------------------- OpenAI / open_clip
def _to_openai(hf) -> dict[str, torch.Tensor]:
    """The HF model's weights under OpenAI CLIP's names (model.py of openai/CLIP), written with torch ops."""
    s = {k: v.detach().clone() for k, v in hf.state_dict().items()}
    sd = {
        "positional_embedding": s["text_model.embeddings.position_embedding.weight"],
        "text_projection": s["text_projection.weight"].t().contiguous(),  # applied as x @ text_projection
        "logit_scale": s["logit_scale"],
        "token_embedding.weight": s["text_model.embeddings.token_embedding.weight"],
        "ln_final.weight": s["text_model.final_layer_norm.weight"],
        "ln_final.bias": s["text_model.final_layer_norm.bias"],
        "visual.class_embedding": s["vision_model.embeddings.class_embedding"],
        "visual.positional_embedding": s["vision_model.embeddings.position_embedding.weight"],
        "visual.proj": s["visual_projection.weight"].t().contiguous(),
        "visual.conv1.weight": s["vision_model.embeddings.patch_embedding.weight"],
        "visual.ln_pre.weight": s["vision_model.pre_layrnorm.weight"],
        "visual.ln_pre.bias": s["vision_model.pre_layrnorm.bias"],
        "visual.ln_post.weight": s["vision_model.post_layernorm.weight"],
        "visual.ln_post.bias": s["vision_model.post_layernorm.bias"],
    }
    depths = hf.config.text_config.num_hidden_layers, hf.config.vision_config.num_hidden_layers
    for ours, theirs, depth in (("transformer", "text_model", depths[0]),
                                ("visual.transformer", "vision_model", depths[1])):
        for i in range(depth):
            a, b = f"{theirs}.encoder.layers.{i}.", f"{ours}.resblocks.{i}."
            sd[b + "attn.in_proj_weight"] = torch.cat([s[a + f"self_attn.{p}_proj.weight"] for p in "qkv"])
            sd[b + "attn.in_proj_bias"] = torch.cat([s[a + f"self_attn.{p}_proj.bias"] for p in "qkv"])
            for x, y in (("attn.out_proj", "self_attn.out_proj"), ("ln_1", "layer_norm1"),
                         ("ln_2", "layer_norm2"), ("mlp.c_fc", "mlp.fc1"), ("mlp.c_proj", "mlp.fc2")):
                sd[b + x + ".weight"], sd[b + x + ".bias"] = s[a + y + ".weight"], s[a + y + ".bias"]
    return sd


def test_openai_names_mean_what_torch_means(small_hf):
    # in_proj_weight rows are q|k|v as torch.nn.MultiheadAttention (OpenAI's attention) reads them.
    hf, _ = small_hf
    sd = _to_openai(hf)
    width, heads = hf.config.text_config.hidden_size, hf.config.text_config.num_attention_heads
    mha = torch.nn.MultiheadAttention(width, heads)
    mha.load_state_dict({"in_proj_weight": sd["transformer.resblocks.0.attn.in_proj_weight"],
                         "in_proj_bias": sd["transformer.resblocks.0.attn.in_proj_bias"],
                         "out_proj.weight": sd["transformer.resblocks.0.attn.out_proj.weight"],
                         "out_proj.bias": sd["transformer.resblocks.0.attn.out_proj.bias"]})
    x = torch.randn(2, 5, width)
    with torch.no_grad():
        seq_first = x.transpose(0, 1)  # (T, B, D), as OpenAI calls it
        ref = mha(seq_first, seq_first, seq_first, need_weights=False)[0].transpose(0, 1)
        ours = hf.text_model.encoder.layers[0].self_attn(x)[0]
        assert torch.allclose(ours, ref, atol=1e-5)
        assert torch.allclose(x[:, 0] @ sd["text_projection"], hf.text_projection(x[:, 0]), atol=1e-6)


def _torchscript_archive(sd: dict[str, torch.Tensor], path) -> None:
    """A TorchScript archive holding `sd` under the same names, with OpenAI's metadata buffers."""

    class Holder(torch.nn.Module):
        def forward(self, x):
            return x * self.logit_scale

    root = Holder()
    for name, tensor in sd.items():
        *parents, leaf = name.split(".")
        module = root
        for part in parents:
            if not hasattr(module, part):
                module.add_module(part, torch.nn.Module())
            module = getattr(module, part)
        module.register_parameter(leaf, torch.nn.Parameter(tensor.clone()))
    for name, value in (("input_resolution", 32), ("context_length", 77), ("vocab_size", 49408)):
        root.register_buffer(name, torch.tensor(value))
    torch.jit.save(torch.jit.trace(root, torch.ones(1)), str(path))


@pytest.mark.parametrize("layout", ["openai-plain", "openai-torchscript", "open_clip-wrapped"])
def test_openai_and_open_clip_files(small_hf, photos, tmp_path, layout):
    hf, _ = small_hf
    sd = _to_openai(hf)
    path = tmp_path / "clip.pt"
    if layout == "openai-plain":
        torch.save(sd, path)
    elif layout == "openai-torchscript":
        _torchscript_archive(sd, path)
    else:  # an open_clip training checkpoint: DDP "module." names inside {"state_dict": ...}
        torch.save({"epoch": 3, "state_dict": {"module." + k: v for k, v in sd.items()}}, path)
    out = tmp_path / "converted"
    assert main(["convert", "clip", str(path), str(out)]) == 0
    model = load_clip(out)
    expected = ClipConfig.from_hf(hf.config)
    # Shapes give everything but the pooling rule, which for OpenAI is argmax (same positions for our ids).
    assert model.config.vision == expected.vision and model.config.projection_dim == 512
    assert model.config.text.width == expected.text.width and model.config.text.eos_token_id == 2
    _check_parity(model, hf, photos)


def test_position_embedding_interpolation(small_hf):
    hf, directory = small_hf
    model = load_clip(directory)
    for shape in [(48, 40), (37, 45)]:  # non-square; 37x45 is not a multiple of the 8px patch
        x = np.random.default_rng(0).standard_normal((2, *shape, 3)).astype(np.float32)
        with torch.no_grad():
            ref = hf.get_image_features(pixel_values=torch.from_numpy(x.transpose(0, 3, 1, 2).copy()),
                                        interpolate_pos_encoding=True).pooler_output.numpy()
        assert _rel(model.encode_image(x, interpolate_pos_encoding=True), ref) < 1e-5
    with pytest.raises(ImageError, match="interpolate_pos_encoding=True"):
        model.encode_image(np.zeros((1, 48, 40, 3), np.float32))


# ----------------------------------------------------------------------------------------- preprocessing
@pytest.mark.parametrize("size", [224, 336])
def test_preprocessing_equals_hf_image_processor(photos, size):
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    processor = CLIPImageProcessorPil(size={"shortest_edge": size}, crop_size={"height": size, "width": size})
    images = [*photos.values(), np.ascontiguousarray(photos["coffee"].transpose(1, 0, 2))]  # + a portrait
    ref = np.stack([processor(images=img, return_tensors="np")["pixel_values"][0] for img in images])
    ours = preprocess_images(images, size)
    assert ours.shape == (len(images), size, size, 3)
    np.testing.assert_allclose(ours, ref.transpose(0, 2, 3, 1), atol=1e-6)


# ---------------------------------------------------------------------------------------------- configs
def test_openai_variants():
    b16, l14, l336 = (ClipConfig.from_variant(n) for n in ("B/16", "L/14", "L/14-336"))
    assert (b16.vision.width, b16.vision.depth, b16.vision.num_heads) == (768, 12, 12)
    assert b16.vision.patch_size == 16 and b16.vision.image_size == 224
    assert (b16.text.width, b16.text.num_heads, b16.projection_dim) == (512, 8, 512)
    assert (l14.vision.width, l14.vision.depth, l14.vision.num_heads, l14.text.width) == (1024, 24, 16, 768)
    assert l336.vision.image_size == 336 and l336.vision.grid == 24 and l14.projection_dim == 768
    with pytest.raises(SedinoError, match="unknown CLIP variant"):
        ClipConfig.from_variant("H/14")


# -------------------------------------------------------------------------------------------- bad input
def test_bad_inputs(small_hf):
    _, directory = small_hf
    model = load_clip(directory)
    with pytest.raises(ImageError, match=r"\(B, 32, 32, 3\)"):
        model.encode_image(np.zeros((1, 224, 224, 3), np.float32))
    with pytest.raises(SedinoError, match="item 1 is a int"):
        model.encode_text(["fine", 7])
    with pytest.raises(SedinoError, match="empty batch"):
        model.encode_text([])
    with pytest.raises(ImageError, match="uint8 RGB"):
        preprocess_images([np.zeros((10, 10), np.float32)])


def test_conversion_errors_name_keys_and_shapes(small_hf, tmp_path, capsys):
    hf, directory = small_hf
    sd = _to_openai(hf)
    bad = dict(sd)
    bad["visual.ln_post.bias"] = torch.zeros(7)
    del bad["transformer.resblocks.1.mlp.c_proj.bias"]
    bad["transformer.resblocks.0.extra"] = torch.zeros(2)
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(ConversionError) as info:
        convert(tmp_path / "bad.pt")
    message = str(info.value)
    assert "mis-shaped  visual.ln_post.bias: checkpoint has (7,), expected (128,)" in message
    assert "missing     transformer.resblocks.1.mlp.c_proj.bias: expected shape (128,)" in message
    assert "unexpected  transformer.resblocks.0.extra" in message

    torch.save({"visual.layer1.0.conv1.weight": torch.zeros(1)}, tmp_path / "rn50.pt")
    with pytest.raises(ConversionError, match="ResNet CLIP"):
        convert(tmp_path / "rn50.pt")
    torch.save({"foo.weight": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ConversionError, match="missing visual.conv1.weight"):
        convert(tmp_path / "other.pt")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(ConversionError, match="without config.json"):
        convert(tmp_path / "empty_dir")

    # The CLI turns them into one line and exit status 2; an existing OUT needs --overwrite.
    assert main(["convert", "clip", str(tmp_path / "rn50.pt"), str(tmp_path / "x")]) == 2
    assert main(["convert", "clip", str(directory), str(tmp_path / "empty_dir")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["convert", "clip", str(directory), str(tmp_path / "empty_dir"), "--overwrite"]) == 0


@pytest.mark.skipif(not os.environ.get("SEDINO_CLIP_CHECKPOINT"),
                    reason="set SEDINO_CLIP_CHECKPOINT to a real Hugging Face CLIPModel directory "
                    "(e.g. openai/clip-vit-base-patch16) to run")
def test_real_checkpoint(photos, tmp_path):
    from transformers import CLIPModel

    source = os.environ["SEDINO_CLIP_CHECKPOINT"]
    hf = CLIPModel.from_pretrained(source).eval()
    _check_parity(load_clip(source), hf, photos, tol=1e-4)
