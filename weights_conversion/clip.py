"""CLIP weights (PyTorch) -> a CLIP checkpoint: `sedino convert clip SRC OUT [--verify] [--overwrite]`.

Sources:
- a Hugging Face `CLIPModel` directory (`save_pretrained` layout: `config.json` + safetensors/bin, the Hub
  names `text_model.encoder.layers.N.self_attn.q_proj.weight` ...), or a Hub id where the Hub is reachable;
- an OpenAI `.pt` (TorchScript archive as released, or a plain state dict) and open_clip state dicts of
  OpenAI-architecture ViTs: `transformer.resblocks.N.attn.in_proj_weight` (rows q|k|v), `ln_final`,
  `positional_embedding`, `text_projection` (width, P), `visual.conv1.weight`, `visual.proj` (width, P)...
  Their config is inferred from the tensor shapes as OpenAI's `build_model` does (heads = width / 64);
  the MLP activation cannot be seen in the weights: OpenAI's models use quick_gelu (the default), open_clip
  models without `-quickgelu` in their name use exact GELU (`--hidden-act gelu`).

OpenAI names are first rewritten to the Hugging Face names (splitting `in_proj`, transposing the two
projections, which OpenAI applies as `x @ proj` while Hugging Face stores Linear (out, in) weights), so
one mapping to Flax serves every source. PyTorch Linear (out, in) -> Flax kernel (in, out); Conv2d OIHW ->
HWIO; LayerNorm weight -> scale.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sedino_jax.errors import ConversionError
from weights_conversion.state_dict import (
    StateDict,
    check_state_dict,
    read_json_file,
    read_state_dict,
    strip_prefix,
)

if TYPE_CHECKING:  # the towers import flax; `sedino --help` registers this module and must stay fast
    from sedino_jax.towers.clip import ClipConfig

# Buffers and metadata some checkpoints carry: not weights.
_HF_IGNORED = ("text_model.embeddings.position_ids", "vision_model.embeddings.position_ids")
_OPENAI_IGNORED = ("input_resolution", "context_length", "vocab_size", "attn_mask", "visual.attn_mask")


# -------------------------------------------------------------------------------------- expected shapes
def _block_shapes(prefix: str, width: int, mlp_dim: int) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
        shapes[f"{prefix}.self_attn.{proj}.weight"] = (width, width)
        shapes[f"{prefix}.self_attn.{proj}.bias"] = (width,)
    for ln in ("layer_norm1", "layer_norm2"):
        shapes[f"{prefix}.{ln}.weight"] = (width,)
        shapes[f"{prefix}.{ln}.bias"] = (width,)
    shapes.update({
        f"{prefix}.mlp.fc1.weight": (mlp_dim, width), f"{prefix}.mlp.fc1.bias": (mlp_dim,),
        f"{prefix}.mlp.fc2.weight": (width, mlp_dim), f"{prefix}.mlp.fc2.bias": (width,),
    })
    return shapes


def hf_shapes(config: ClipConfig) -> dict[str, tuple[int, ...]]:
    """Every tensor of a Hugging Face CLIPModel state dict for `config`, with its shape."""
    t, v, p = config.text, config.vision, config.projection_dim
    shapes = {
        "text_model.embeddings.token_embedding.weight": (t.vocab_size, t.width),
        "text_model.embeddings.position_embedding.weight": (t.context_length, t.width),
        "text_model.final_layer_norm.weight": (t.width,),
        "text_model.final_layer_norm.bias": (t.width,),
        "vision_model.embeddings.class_embedding": (v.width,),
        "vision_model.embeddings.patch_embedding.weight": (
            v.width, v.num_channels, v.patch_size, v.patch_size
        ),
        "vision_model.embeddings.position_embedding.weight": (v.grid**2 + 1, v.width),
        "vision_model.pre_layrnorm.weight": (v.width,),
        "vision_model.pre_layrnorm.bias": (v.width,),
        "vision_model.post_layernorm.weight": (v.width,),
        "vision_model.post_layernorm.bias": (v.width,),
        "text_projection.weight": (p, t.width),
        "visual_projection.weight": (p, v.width),
        "logit_scale": (),
    }
    for i in range(t.depth):
        shapes.update(_block_shapes(f"text_model.encoder.layers.{i}", t.width, t.mlp_dim))
    for i in range(v.depth):
        shapes.update(_block_shapes(f"vision_model.encoder.layers.{i}", v.width, v.mlp_dim))
    return shapes


# ------------------------------------------------------------------------------------ HF names -> Flax
def _dense(state: StateDict, name: str, bias: bool = True) -> dict:
    out = {"kernel": np.ascontiguousarray(state[f"{name}.weight"].T)}
    if bias:
        out["bias"] = state[f"{name}.bias"]
    return out


def _ln(state: StateDict, name: str) -> dict:
    return {"scale": state[f"{name}.weight"], "bias": state[f"{name}.bias"]}


def _encoder(state: StateDict, prefix: str, depth: int) -> dict:
    blocks = {}
    for i in range(depth):
        p = f"{prefix}.encoder.layers.{i}"
        blocks[f"block{i}"] = {
            "ln1": _ln(state, f"{p}.layer_norm1"),
            "attn": {
                "query": _dense(state, f"{p}.self_attn.q_proj"),
                "key": _dense(state, f"{p}.self_attn.k_proj"),
                "value": _dense(state, f"{p}.self_attn.v_proj"),
                "out": _dense(state, f"{p}.self_attn.out_proj"),
            },
            "ln2": _ln(state, f"{p}.layer_norm2"),
            "mlp": {"fc1": _dense(state, f"{p}.mlp.fc1"), "fc2": _dense(state, f"{p}.mlp.fc2")},
        }
    return blocks


def hf_to_params(state: StateDict, config: ClipConfig, *, what: str = "a CLIPModel") -> dict:
    """A Hugging Face CLIPModel state dict (Hub names) -> the `ClipModule` params pytree (float32)."""
    check_state_dict(state, hf_shapes(config), what=f"{what} ({describe(config)})", ignored=_HF_IGNORED,
                     optional=("logit_scale",))
    state = {k: np.asarray(v, np.float32) for k, v in state.items()}
    patch = state["vision_model.embeddings.patch_embedding.weight"]
    return {
        "text": {
            "token_embedding": {"embedding": state["text_model.embeddings.token_embedding.weight"]},
            "position_embedding": state["text_model.embeddings.position_embedding.weight"],
            "encoder": _encoder(state, "text_model", config.text.depth),
            "final_ln": _ln(state, "text_model.final_layer_norm"),
        },
        "vision": {
            "patch_embedding": {"kernel": np.ascontiguousarray(patch.transpose(2, 3, 1, 0))},  # OIHW -> HWIO
            "class_embedding": state["vision_model.embeddings.class_embedding"],
            "position_embedding": state["vision_model.embeddings.position_embedding.weight"],
            "pre_ln": _ln(state, "vision_model.pre_layrnorm"),
            "encoder": _encoder(state, "vision_model", config.vision.depth),
            "post_ln": _ln(state, "vision_model.post_layernorm"),
        },
        "text_projection": _dense(state, "text_projection", bias=False),
        "visual_projection": _dense(state, "visual_projection", bias=False),
        "logit_scale": state.get("logit_scale", np.asarray(np.log(1 / 0.07), np.float32)).reshape(()),
    }


def describe(config: ClipConfig) -> str:
    t, v = config.text, config.vision
    return (f"text {t.depth}x{t.width} ({t.num_heads} heads), vision {v.depth}x{v.width} "
            f"({v.num_heads} heads, patch {v.patch_size}, {v.image_size}px), "
            f"projection {config.projection_dim}")


# ---------------------------------------------------------------------------------- OpenAI / open_clip
def _count_blocks(state: StateDict, prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"resblocks\.(\d+)\.")
    found = {int(m.group(1)) for k in state if (m := pattern.match(k))}
    return max(found) + 1 if found else 0


def infer_openai_config(state: StateDict, hidden_act: str = "quick_gelu") -> ClipConfig:
    """The config of an OpenAI-layout CLIP ViT from its tensor shapes (OpenAI's `build_model` rules)."""
    from sedino_jax.towers.clip import ClipConfig, ClipTextConfig, ClipVisionConfig

    if any(k.startswith("visual.layer1.") for k in state):
        raise ConversionError("this is a ResNet CLIP (visual.layer1...): only ViT CLIP models are supported")
    needed = ("visual.conv1.weight", "visual.positional_embedding", "token_embedding.weight",
              "positional_embedding", "ln_final.weight", "text_projection",
              "transformer.resblocks.0.mlp.c_fc.weight", "visual.transformer.resblocks.0.mlp.c_fc.weight")
    missing = [k for k in needed if k not in state]
    if missing:
        sample = ", ".join(sorted(state)[:8])
        raise ConversionError(
            f"not an OpenAI/open_clip CLIP ViT state dict: missing {', '.join(missing)} (it has {sample} ...)"
        )
    conv = state["visual.conv1.weight"]  # (D, 3, p, p)
    v_width, channels, patch = conv.shape[0], conv.shape[1], conv.shape[-1]
    grid = round((state["visual.positional_embedding"].shape[0] - 1) ** 0.5)
    t_width = state["ln_final.weight"].shape[0]
    vision = ClipVisionConfig(
        image_size=grid * patch, patch_size=patch, width=v_width,
        mlp_dim=state["visual.transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
        depth=_count_blocks(state, "visual.transformer."), num_heads=max(1, v_width // 64),
        hidden_act=hidden_act, num_channels=channels,
    )
    text = ClipTextConfig(
        vocab_size=state["token_embedding.weight"].shape[0], width=t_width,
        mlp_dim=state["transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
        depth=_count_blocks(state, "transformer."), num_heads=max(1, t_width // 64),
        context_length=state["positional_embedding"].shape[0], hidden_act=hidden_act,
        eos_token_id=2,  # OpenAI pools at argmax(ids)
    )
    return ClipConfig(text=text, vision=vision, projection_dim=state["text_projection"].shape[1])


def openai_shapes(config: ClipConfig) -> dict[str, tuple[int, ...]]:
    t, v, p = config.text, config.vision, config.projection_dim
    shapes = {
        "token_embedding.weight": (t.vocab_size, t.width),
        "positional_embedding": (t.context_length, t.width),
        "ln_final.weight": (t.width,), "ln_final.bias": (t.width,),
        "text_projection": (t.width, p),
        "logit_scale": (),
        "visual.class_embedding": (v.width,),
        "visual.positional_embedding": (v.grid**2 + 1, v.width),
        "visual.conv1.weight": (v.width, v.num_channels, v.patch_size, v.patch_size),
        "visual.ln_pre.weight": (v.width,), "visual.ln_pre.bias": (v.width,),
        "visual.ln_post.weight": (v.width,), "visual.ln_post.bias": (v.width,),
        "visual.proj": (v.width, p),
    }
    for prefix, tower in (("transformer", t), ("visual.transformer", v)):
        w, m = tower.width, tower.mlp_dim
        for i in range(tower.depth):
            b = f"{prefix}.resblocks.{i}"
            shapes.update({
                f"{b}.attn.in_proj_weight": (3 * w, w), f"{b}.attn.in_proj_bias": (3 * w,),
                f"{b}.attn.out_proj.weight": (w, w), f"{b}.attn.out_proj.bias": (w,),
                f"{b}.ln_1.weight": (w,), f"{b}.ln_1.bias": (w,),
                f"{b}.ln_2.weight": (w,), f"{b}.ln_2.bias": (w,),
                f"{b}.mlp.c_fc.weight": (m, w), f"{b}.mlp.c_fc.bias": (m,),
                f"{b}.mlp.c_proj.weight": (w, m), f"{b}.mlp.c_proj.bias": (w,),
            })
    return shapes


def openai_to_hf(state: StateDict, config: ClipConfig) -> StateDict:
    """Rename an OpenAI/open_clip state dict to Hugging Face CLIPModel names (after checking its shapes)."""
    check_state_dict(state, openai_shapes(config), what=f"an OpenAI-layout CLIP ({describe(config)})",
                     ignored=_OPENAI_IGNORED, optional=("logit_scale",))
    out = {
        "text_model.embeddings.token_embedding.weight": state["token_embedding.weight"],
        "text_model.embeddings.position_embedding.weight": state["positional_embedding"],
        "text_model.final_layer_norm.weight": state["ln_final.weight"],
        "text_model.final_layer_norm.bias": state["ln_final.bias"],
        "text_projection.weight": state["text_projection"].T,  # OpenAI: x @ proj
        "vision_model.embeddings.class_embedding": state["visual.class_embedding"],
        "vision_model.embeddings.patch_embedding.weight": state["visual.conv1.weight"],
        "vision_model.embeddings.position_embedding.weight": state["visual.positional_embedding"],
        "vision_model.pre_layrnorm.weight": state["visual.ln_pre.weight"],
        "vision_model.pre_layrnorm.bias": state["visual.ln_pre.bias"],
        "vision_model.post_layernorm.weight": state["visual.ln_post.weight"],
        "vision_model.post_layernorm.bias": state["visual.ln_post.bias"],
        "visual_projection.weight": state["visual.proj"].T,
    }
    if "logit_scale" in state:
        out["logit_scale"] = state["logit_scale"]
    for src, dst, tower in (("transformer", "text_model", config.text),
                            ("visual.transformer", "vision_model", config.vision)):
        for i in range(tower.depth):
            s, d = f"{src}.resblocks.{i}", f"{dst}.encoder.layers.{i}"
            q, k, v = np.split(state[f"{s}.attn.in_proj_weight"], 3, axis=0)
            qb, kb, vb = np.split(state[f"{s}.attn.in_proj_bias"], 3, axis=0)
            for name, w, b in (("q_proj", q, qb), ("k_proj", k, kb), ("v_proj", v, vb)):
                out[f"{d}.self_attn.{name}.weight"], out[f"{d}.self_attn.{name}.bias"] = w, b
            for theirs, ours in (("attn.out_proj", "self_attn.out_proj"), ("ln_1", "layer_norm1"),
                                 ("ln_2", "layer_norm2"), ("mlp.c_fc", "mlp.fc1"), ("mlp.c_proj", "mlp.fc2")):
                out[f"{d}.{ours}.weight"] = state[f"{s}.{theirs}.weight"]
                out[f"{d}.{ours}.bias"] = state[f"{s}.{theirs}.bias"]
    return out


# ------------------------------------------------------------------------------------------ entry points
def _resolve_source(source) -> tuple[Path, str]:
    """(local path, kind) with kind "hf" (CLIPModel directory) or "openai" (state-dict file)."""
    path = Path(source)
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise ConversionError(
                f"{path} is a directory without config.json: expected a Hugging Face CLIPModel"
            )
        return path, "hf"
    if path.is_file():
        return path, "openai"
    if re.fullmatch(r"[\w.-]+/[\w.-]+", str(source)):
        try:
            from huggingface_hub import snapshot_download

            local = snapshot_download(str(source), allow_patterns=["config.json", "*.safetensors", "*.bin",
                                                                   "*.json"])
        except Exception as error:  # offline, unknown repo, gated ...
            raise ConversionError(f"cannot fetch {source!r} from the Hugging Face Hub: {error}") from None
        return Path(local), "hf"
    raise ConversionError(f"{source} does not exist (expected a CLIPModel directory, a .pt/.bin/.safetensors "
                          "file or a Hub id such as openai/clip-vit-base-patch16)")


def load_source(source, *, hidden_act: str | None = None) -> tuple[StateDict, ClipConfig, str]:
    """(state dict in Hugging Face names, config, kind) for any supported source."""
    path, kind = _resolve_source(source)
    if kind == "hf":
        hf = read_json_file(path / "config.json")
        if hf.get("model_type") != "clip":
            raise ConversionError(
                f"{path}/config.json has model_type {hf.get('model_type')!r}, expected 'clip' "
                "(a full CLIPModel with both towers)"
            )
        from transformers import CLIPConfig

        from sedino_jax.towers.clip import ClipConfig

        try:
            config = ClipConfig.from_hf(CLIPConfig.from_pretrained(path))
        except (TypeError, ValueError, KeyError, AttributeError, ZeroDivisionError, OSError) as error:
            raise ConversionError(f"{path}/config.json is not a valid CLIPConfig ({type(error).__name__}: "
                                  f"{str(error).splitlines()[0] if str(error) else ''})") from None
        if hidden_act is not None:
            raise ConversionError(
                "--hidden-act applies to OpenAI/open_clip files; a CLIPModel config names it"
            )
        return read_state_dict(path), config, kind
    state = strip_prefix(read_state_dict(path), ("module.", "model.", "clip."))
    config = infer_openai_config(state, hidden_act or "quick_gelu")
    return openai_to_hf(state, config), config, kind


def convert(source, *, hidden_act: str | None = None) -> tuple[dict, ClipConfig]:
    """Any supported CLIP source -> (params pytree of float32 numpy arrays, ClipConfig)."""
    state, config, kind = load_source(source, hidden_act=hidden_act)
    what = "a Hugging Face CLIPModel" if kind == "hf" else "an OpenAI-layout CLIP"
    return hf_to_params(state, config, what=what), config


# ----------------------------------------------------------------------------------------------- verify
def _torch_reference(state: StateDict, config: ClipConfig, ids: np.ndarray, pixels: np.ndarray):
    """Hugging Face's PyTorch CLIPModel loaded with the same (Hugging Face named) weights."""
    import torch
    from transformers import CLIPConfig as HFConfig
    from transformers import CLIPModel

    t, v = config.text, config.vision
    hf_config = HFConfig(
        text_config=dict(vocab_size=t.vocab_size, hidden_size=t.width, intermediate_size=t.mlp_dim,
                         num_hidden_layers=t.depth, num_attention_heads=t.num_heads,
                         max_position_embeddings=t.context_length, hidden_act=t.hidden_act,
                         layer_norm_eps=t.layer_norm_eps, eos_token_id=t.eos_token_id),
        vision_config=dict(image_size=v.image_size, patch_size=v.patch_size, hidden_size=v.width,
                           intermediate_size=v.mlp_dim, num_hidden_layers=v.depth,
                           num_attention_heads=v.num_heads, hidden_act=v.hidden_act,
                           layer_norm_eps=v.layer_norm_eps, num_channels=v.num_channels),
        projection_dim=config.projection_dim,
    )
    model = CLIPModel(hf_config).eval()
    weights = {k: torch.from_numpy(np.array(a, np.float32)) for k, a in state.items()
               if k not in _HF_IGNORED}
    model.load_state_dict(weights, strict=False)
    with torch.no_grad():
        text = model.get_text_features(input_ids=torch.from_numpy(ids.astype(np.int64))).pooler_output
        pixels = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2)))
        image = model.get_image_features(pixel_values=pixels).pooler_output
    return text.numpy(), image.numpy()


_VERIFY_TEXTS = ["a photo of an astronaut", "a cat lying on a rug", "a cup of coffee on a table",
                 "Pick up the red block and put it in the bowl!", ""]


def verify(params: dict, config: ClipConfig, state: StateDict) -> dict[str, tuple[float, float]]:
    """Max absolute and relative errors of text and image features vs PyTorch: {"text": (abs, rel), ...}."""
    import jax

    from sedino_jax.towers.clip import ClipModel

    try:
        import skimage.data

        photos = [skimage.data.astronaut(), skimage.data.chelsea(), skimage.data.coffee()]
    except ImportError:  # no test extras: a smooth synthetic image still exercises every weight
        yy, xx = np.mgrid[:256, :320]
        photos = [np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.uint8)]
    with jax.default_matmul_precision("highest"):
        model = ClipModel(config, params)
        ids = model.tokenize(_VERIFY_TEXTS)
        pixels = model.preprocess(photos)
        ours_text = np.asarray(model.encode_text_ids(ids))
        ours_image = np.asarray(model.encode_image(pixels))
    ref_text, ref_image = _torch_reference(state, config, ids, pixels)
    errors = {}
    for name, ours, ref in (("text", ours_text, ref_text), ("image", ours_image, ref_image)):
        abs_err = float(np.max(np.abs(ours - ref)))
        errors[name] = (abs_err, abs_err / (float(np.max(np.abs(ref))) + 1e-12))
    return errors
