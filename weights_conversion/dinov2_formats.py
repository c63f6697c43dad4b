"""The two DINOv2 PyTorch layouts, Hugging Face (`Dinov2Model` / `Dinov2WithRegistersModel`) and
facebookresearch (`DinoVisionTransformer` state dicts): for each, the `Dinov2Config` of a source, the
tensors (names and shapes) it must hold, and its mapping to sedino-jax params. `weights_conversion.dinov2`
finds the source and picks the layout.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import numpy as np

from sedino_jax.errors import ConversionError, SedinoError
from weights_conversion.state_dict import StateDict

if TYPE_CHECKING:
    from sedino_jax.towers.dinov2 import Dinov2Config

_HF_MODEL_TYPES = {"dinov2": "hf", "dinov2_with_registers": "hf-registers"}


# ---------------------------------------------------------------------------------------------- Hugging Face


def config_from_hf(hf: dict) -> Dinov2Config:
    """The Dinov2Config of a Hugging Face config.json; a field of the wrong type or range is a
    ConversionError naming it."""
    try:
        return _config_from_hf(hf)
    except SedinoError as error:
        raise ConversionError(f"config.json: {error}") from None
    except (TypeError, ValueError, ZeroDivisionError, OverflowError) as error:
        raise ConversionError(f"config.json holds a value of the wrong type or range ({error}); expected a "
                              "Hugging Face Dinov2Config") from None


def _config_from_hf(hf: dict) -> Dinov2Config:
    from sedino_jax.towers.dinov2 import INTERPOLATION_RULES, Dinov2Config, swiglu_hidden_dim  # jax: lazily

    model_type = hf.get("model_type")
    if model_type not in _HF_MODEL_TYPES:
        raise ConversionError(
            f"config.json has model_type {model_type!r}; expected one of {', '.join(_HF_MODEL_TYPES)}"
        )
    if hf.get("hidden_act", "gelu") != "gelu":
        raise ConversionError(f"hidden_act {hf['hidden_act']!r} is not supported (DINOv2 uses exact 'gelu')")
    origin = _HF_MODEL_TYPES[model_type]
    antialias, offset = INTERPOLATION_RULES[origin]
    width, ratio = int(hf.get("hidden_size", 768)), float(hf.get("mlp_ratio", 4))
    swiglu = bool(hf.get("use_swiglu_ffn", False))
    patch, image = hf.get("patch_size", 14), hf.get("image_size", 518)
    if isinstance(patch, list | tuple) or isinstance(image, list | tuple):
        raise ConversionError("non-square patch_size / image_size in config.json is not supported")
    return Dinov2Config(
        hidden_size=width,
        num_layers=int(hf.get("num_hidden_layers", 12)),
        num_heads=int(hf.get("num_attention_heads", 12)),
        mlp_dim=swiglu_hidden_dim(width, ratio) if swiglu else int(width * ratio),
        ffn="swiglu" if swiglu else "mlp",
        patch_size=int(patch),
        num_channels=int(hf.get("num_channels", 3)),
        num_register_tokens=int(hf.get("num_register_tokens", 4)) if origin == "hf-registers" else 0,
        pos_grid=int(image) // int(patch),
        interpolate_antialias=antialias,
        interpolate_offset=offset,
        layer_norm_eps=float(hf.get("layer_norm_eps", 1e-6)),
        origin=origin,
    )


# transformers v5 in-memory names -> the Hub names written by save_pretrained
_V5_RENAMES = [
    (".attention.q_proj.", ".attention.attention.query."),
    (".attention.k_proj.", ".attention.attention.key."),
    (".attention.v_proj.", ".attention.attention.value."),
    (".attention.o_proj.", ".attention.output.dense."),
    (".mlp.down_proj.", ".mlp.weights_out."),
]


def hub_names(state: StateDict) -> StateDict:
    out = {}
    for key, value in state.items():
        for old, new in _V5_RENAMES:
            key = key.replace(old, new)
        out[key] = value
    for gate in [k for k in out if ".mlp.gate_proj." in k]:  # SwiGLU: gate and up were one tensor on the Hub
        up = gate.replace(".gate_proj.", ".up_proj.")
        if up in out:
            out[gate.replace(".gate_proj.", ".weights_in.")] = np.concatenate([out.pop(gate), out.pop(up)], 0)
    return out


def hf_expected(config: Dinov2Config, qkv_bias: bool) -> dict[str, tuple[int, ...]]:
    d, f, p, c = config.hidden_size, config.mlp_dim, config.patch_size, config.num_channels
    shapes = {
        "embeddings.cls_token": (1, 1, d),
        "embeddings.mask_token": (1, d),
        "embeddings.position_embeddings": (1, 1 + config.pos_grid**2, d),
        "embeddings.patch_embeddings.projection.weight": (d, c, p, p),
        "embeddings.patch_embeddings.projection.bias": (d,),
        "layernorm.weight": (d,),
        "layernorm.bias": (d,),
    }
    if config.num_register_tokens:
        shapes["embeddings.register_tokens"] = (1, config.num_register_tokens, d)
    for i in range(config.num_layers):
        n = f"encoder.layer.{i}."
        for norm in ("norm1", "norm2"):
            shapes[n + norm + ".weight"] = shapes[n + norm + ".bias"] = (d,)
        for name in ("query", "key", "value"):
            shapes[n + f"attention.attention.{name}.weight"] = (d, d)
            if qkv_bias:
                shapes[n + f"attention.attention.{name}.bias"] = (d,)
        shapes[n + "attention.output.dense.weight"], shapes[n + "attention.output.dense.bias"] = (d, d), (d,)
        shapes[n + "layer_scale1.lambda1"] = shapes[n + "layer_scale2.lambda1"] = (d,)
        if config.ffn == "swiglu":
            shapes[n + "mlp.weights_in.weight"], shapes[n + "mlp.weights_in.bias"] = (2 * f, d), (2 * f,)
            shapes[n + "mlp.weights_out.weight"], shapes[n + "mlp.weights_out.bias"] = (d, f), (d,)
        else:
            shapes[n + "mlp.fc1.weight"], shapes[n + "mlp.fc1.bias"] = (f, d), (f,)
            shapes[n + "mlp.fc2.weight"], shapes[n + "mlp.fc2.bias"] = (d, f), (d,)
    return shapes


def _linear(weight: np.ndarray, bias: np.ndarray) -> dict:
    return {"kernel": np.ascontiguousarray(weight.T), "bias": bias}  # torch (out, in) -> kernel (in, out)


def _stack(per_layer: list[dict]) -> dict:
    import jax

    return jax.tree.map(lambda *xs: np.stack(xs), *per_layer)


def params_from_hf(state: StateDict, config: Dinov2Config, *, qkv_bias: bool = True) -> dict:
    d = config.hidden_size
    blocks = []
    for i in range(config.num_layers):
        n = f"encoder.layer.{i}."
        qkv_w = np.concatenate(
            [state[n + f"attention.attention.{x}.weight"] for x in ("query", "key", "value")]
        )
        qkv_b = (
            np.concatenate([state[n + f"attention.attention.{x}.bias"] for x in ("query", "key", "value")])
            if qkv_bias
            else np.zeros((3 * d,), np.float32)
        )
        if config.ffn == "swiglu":
            mlp = {
                "w12": _linear(state[n + "mlp.weights_in.weight"], state[n + "mlp.weights_in.bias"]),
                "w3": _linear(state[n + "mlp.weights_out.weight"], state[n + "mlp.weights_out.bias"]),
            }
        else:
            mlp = {
                "fc1": _linear(state[n + "mlp.fc1.weight"], state[n + "mlp.fc1.bias"]),
                "fc2": _linear(state[n + "mlp.fc2.weight"], state[n + "mlp.fc2.bias"]),
            }
        blocks.append(
            {
                "norm1": {"scale": state[n + "norm1.weight"], "bias": state[n + "norm1.bias"]},
                "attn": {
                    "qkv": _linear(qkv_w, qkv_b),
                    "out": _linear(
                        state[n + "attention.output.dense.weight"], state[n + "attention.output.dense.bias"]
                    ),
                },
                "ls1": state[n + "layer_scale1.lambda1"],
                "norm2": {"scale": state[n + "norm2.weight"], "bias": state[n + "norm2.bias"]},
                "mlp": mlp,
                "ls2": state[n + "layer_scale2.lambda1"],
            }
        )
    params = {
        "patch_embed": {
            "kernel": np.ascontiguousarray(
                state["embeddings.patch_embeddings.projection.weight"].transpose(2, 3, 1, 0)
            ),
            "bias": state["embeddings.patch_embeddings.projection.bias"],
        },
        "cls_token": state["embeddings.cls_token"],
        "pos_embed": state["embeddings.position_embeddings"],
        "blocks": _stack(blocks),
        "norm": {"scale": state["layernorm.weight"], "bias": state["layernorm.bias"]},
    }
    if config.num_register_tokens:
        params["register_tokens"] = state["embeddings.register_tokens"]
    return params


# ------------------------------------------------------------------------------------------ facebookresearch

_CHUNKED_BLOCK = re.compile(r"^blocks\.\d+\.(\d+)\.")  # block_chunks > 0: blocks.<chunk>.<i>.


def unchunk(state: StateDict) -> StateDict:
    return {_CHUNKED_BLOCK.sub(r"blocks.\1.", k): v for k, v in state.items()}


def check_num_heads(num_heads: int, width: int) -> None:
    """--num-heads must be a positive divisor of the width."""
    if not isinstance(num_heads, int) or num_heads <= 0 or width % num_heads:
        raise ConversionError(f"--num-heads {num_heads} does not fit width {width}: expected a positive "
                              f"divisor of {width} (e.g. {max(1, width // 64)})")


def config_from_facebookresearch(state: StateDict, *, num_heads: int | None = None) -> Dinov2Config:
    """Infer the variant from tensor shapes (width, depth, patch, grid, FFN kind, registers)."""
    from sedino_jax.towers.dinov2 import INTERPOLATION_RULES, Dinov2Config

    expected_ndim = {"cls_token": 3, "pos_embed": 3, "patch_embed.proj.weight": 4}
    for key, ndim in expected_ndim.items():
        if key not in state:
            raise ConversionError(f"not a facebookresearch DINOv2 state dict: {key!r} is missing")
        if state[key].ndim != ndim:
            raise ConversionError(
                f"facebookresearch DINOv2 {key!r} has shape {tuple(state[key].shape)}; expected {ndim} "
                "dimensions (cls_token (1, 1, D), pos_embed (1, 1 + grid², D), patch_embed.proj.weight "
                "(D, C, p, p))"
            )
    d = int(state["cls_token"].shape[-1])
    depth = 1 + max(int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k)))
    _, channels, patch, patch_w = state["patch_embed.proj.weight"].shape
    if patch != patch_w or not d:
        raise ConversionError(f"facebookresearch DINOv2 patch_embed.proj.weight has shape "
                              f"{tuple(state['patch_embed.proj.weight'].shape)}; expected square patches "
                              "(D, C, p, p)")
    tokens = state["pos_embed"].shape[1] - 1
    grid = int(round(max(tokens, 0) ** 0.5))
    if grid < 1 or grid * grid != tokens:
        raise ConversionError(f"facebookresearch DINOv2 pos_embed has shape "
                              f"{tuple(state['pos_embed'].shape)}; expected (1, 1 + grid², D), a square grid")
    swiglu = "blocks.0.mlp.w12.weight" in state
    mlp_key = "blocks.0.mlp.w12.weight" if swiglu else "blocks.0.mlp.fc1.weight"
    if mlp_key not in state or state[mlp_key].ndim != 2:
        raise ConversionError(f"not a facebookresearch DINOv2 state dict: {mlp_key!r} is missing or not 2-D")
    mlp_dim = int(state[mlp_key].shape[0]) // (2 if swiglu else 1)
    if "register_tokens" in state and state["register_tokens"].ndim != 3:
        raise ConversionError(f"facebookresearch DINOv2 register_tokens has shape "
                              f"{tuple(state['register_tokens'].shape)}; expected (1, registers, D)")
    registers = int(state["register_tokens"].shape[1]) if "register_tokens" in state else 0
    if num_heads is None:
        if d % 64:
            raise ConversionError(f"width {d} is not a released DINOv2 size (head_dim 64): pass --num-heads")
        num_heads = d // 64
    check_num_heads(num_heads, d)
    origin = "facebookresearch-registers" if registers else "facebookresearch"
    antialias, offset = INTERPOLATION_RULES[origin]
    return Dinov2Config(
        hidden_size=d,
        num_layers=depth,
        num_heads=num_heads,
        mlp_dim=mlp_dim,
        ffn="swiglu" if swiglu else "mlp",
        patch_size=int(patch),
        num_channels=int(channels),
        num_register_tokens=registers,
        pos_grid=grid,
        interpolate_antialias=antialias,
        interpolate_offset=offset,
        origin=origin,
    )


def facebookresearch_expected(config: Dinov2Config) -> dict[str, tuple[int, ...]]:
    d, f, p, c = config.hidden_size, config.mlp_dim, config.patch_size, config.num_channels
    shapes = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1 + config.pos_grid**2, d),
        "mask_token": (1, d),
        "patch_embed.proj.weight": (d, c, p, p),
        "patch_embed.proj.bias": (d,),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    if config.num_register_tokens:
        shapes["register_tokens"] = (1, config.num_register_tokens, d)
    for i in range(config.num_layers):
        n = f"blocks.{i}."
        for norm in ("norm1", "norm2"):
            shapes[n + norm + ".weight"] = shapes[n + norm + ".bias"] = (d,)
        shapes[n + "attn.qkv.weight"], shapes[n + "attn.qkv.bias"] = (3 * d, d), (3 * d,)
        shapes[n + "attn.proj.weight"], shapes[n + "attn.proj.bias"] = (d, d), (d,)
        shapes[n + "ls1.gamma"] = shapes[n + "ls2.gamma"] = (d,)
        if config.ffn == "swiglu":
            shapes[n + "mlp.w12.weight"], shapes[n + "mlp.w12.bias"] = (2 * f, d), (2 * f,)
            shapes[n + "mlp.w3.weight"], shapes[n + "mlp.w3.bias"] = (d, f), (d,)
        else:
            shapes[n + "mlp.fc1.weight"], shapes[n + "mlp.fc1.bias"] = (f, d), (f,)
            shapes[n + "mlp.fc2.weight"], shapes[n + "mlp.fc2.bias"] = (d, f), (d,)
    return shapes


def params_from_facebookresearch(state: StateDict, config: Dinov2Config) -> dict:
    blocks = []
    for i in range(config.num_layers):
        n = f"blocks.{i}."
        names = ("w12", "w3") if config.ffn == "swiglu" else ("fc1", "fc2")
        blocks.append(
            {
                "norm1": {"scale": state[n + "norm1.weight"], "bias": state[n + "norm1.bias"]},
                "attn": {
                    "qkv": _linear(
                        state[n + "attn.qkv.weight"], state[n + "attn.qkv.bias"]
                    ),  # rows q | k | v
                    "out": _linear(state[n + "attn.proj.weight"], state[n + "attn.proj.bias"]),
                },
                "ls1": state[n + "ls1.gamma"],
                "norm2": {"scale": state[n + "norm2.weight"], "bias": state[n + "norm2.bias"]},
                "mlp": {x: _linear(state[n + f"mlp.{x}.weight"], state[n + f"mlp.{x}.bias"]) for x in names},
                "ls2": state[n + "ls2.gamma"],
            }
        )
    params = {
        "patch_embed": {
            "kernel": np.ascontiguousarray(
                state["patch_embed.proj.weight"].transpose(2, 3, 1, 0)
            ),  # OIHW -> HWIO
            "bias": state["patch_embed.proj.bias"],
        },
        "cls_token": state["cls_token"],
        "pos_embed": state["pos_embed"],
        "blocks": _stack(blocks),
        "norm": {"scale": state["norm.weight"], "bias": state["norm.bias"]},
    }
    if config.num_register_tokens:
        params["register_tokens"] = state["register_tokens"]
    return params
