"""Talk2DINO projection weights (PyTorch) -> an aligner checkpoint: `sedino convert aligner SRC OUT`.

Talk2DINO's `ProjectionLayer` state dict (e.g. its released `vitb_mlp_infonce.pth`) names the layers
`linear_layer.{weight,bias}` (P→D) and `hidden_layers.N.{weight,bias}` (D→D); older checkpoints call the
single hidden layer `linear_layer2`. Its head-weighting extras (`attn_weights`, `weight_layer1/2`) are not
used by SeDINO and are skipped. PyTorch Linear weights are (out, in): transposed into Flax kernels.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING

import numpy as np

from sedino_jax.errors import ConversionError
from weights_conversion.state_dict import StateDict, check_state_dict, read_state_dict, strip_prefix

if TYPE_CHECKING:  # the encoder imports flax; `sedino --help` registers this module and must stay fast
    from sedino_jax.encoder.aligner import AlignerConfig

_IGNORED = ("attn_weights", "weight_layer1.weight", "weight_layer1.bias", "weight_layer2.weight",
            "weight_layer2.bias", "logit_scale")


def convert_state_dict(state: StateDict, act: str = "tanh") -> tuple[dict, AlignerConfig]:
    """Talk2DINO projection state dict -> (aligner params pytree, AlignerConfig)."""
    from sedino_jax.encoder.aligner import AlignerConfig

    state = strip_prefix(dict(state), ("module.", "proj."))
    if "linear_layer2.weight" in state:  # the old single-hidden-layer name
        state["hidden_layers.0.weight"] = state.pop("linear_layer2.weight")
        state["hidden_layers.0.bias"] = state.pop("linear_layer2.bias")
    if "linear_layer.weight" not in state:
        raise ConversionError(
            "not a Talk2DINO projection: no 'linear_layer.weight' among "
            f"{sorted(state)[:8]}{' ...' if len(state) > 8 else ''}"
        )
    if state["linear_layer.weight"].ndim != 2 or 0 in state["linear_layer.weight"].shape:
        shape = tuple(state["linear_layer.weight"].shape)
        raise ConversionError(f"Talk2DINO 'linear_layer.weight' has shape {shape}; expected a 2-D "
                              "(vision_dim, text_dim) Linear weight")
    vision_dim, text_dim = state["linear_layer.weight"].shape
    hidden = sorted({int(m.group(1)) for k in state if (m := re.match(r"hidden_layers\.(\d+)\.", k))})
    hidden_layers = len(hidden)
    expected = {"linear_layer.weight": (vision_dim, text_dim), "linear_layer.bias": (vision_dim,)}
    for i in range(hidden_layers):
        expected[f"hidden_layers.{i}.weight"] = (vision_dim, vision_dim)
        expected[f"hidden_layers.{i}.bias"] = (vision_dim,)
    check_state_dict(state, expected, what=f"a Talk2DINO projection {text_dim}->{vision_dim}",
                     ignored=_IGNORED)
    names = ["linear_layer"] + [f"hidden_layers.{i}" for i in range(hidden_layers)]
    params = {
        f"dense_{i}": {"kernel": np.ascontiguousarray(state[f"{name}.weight"].T, dtype=np.float32),
                       "bias": np.asarray(state[f"{name}.bias"], dtype=np.float32)}
        for i, name in enumerate(names)
    }
    return params, AlignerConfig(int(text_dim), int(vision_dim), act=act, hidden_layers=hidden_layers)


def convert(source: str | os.PathLike, *, act: str = "tanh") -> tuple[dict, AlignerConfig]:
    """A Talk2DINO projection file (.pth / .safetensors) -> (aligner params pytree, AlignerConfig)."""
    return convert_state_dict(read_state_dict(source), act=act)


def _torch_reference(state: StateDict, act: str, text: np.ndarray) -> np.ndarray:
    """Talk2DINO's `project_clip_txt` rebuilt from torch layers, for --verify."""
    import torch

    state = strip_prefix(dict(state), ("module.", "proj."))
    if "linear_layer2.weight" in state:
        state["hidden_layers.0.weight"] = state.pop("linear_layer2.weight")
        state["hidden_layers.0.bias"] = state.pop("linear_layer2.bias")
    activation = {"tanh": torch.tanh, "gelu": torch.nn.functional.gelu, "relu": torch.relu}[act]
    with torch.no_grad():
        x = torch.nn.functional.linear(torch.from_numpy(text), torch.from_numpy(state["linear_layer.weight"]),
                                       torch.from_numpy(state["linear_layer.bias"]))
        i = 0
        while f"hidden_layers.{i}.weight" in state:
            weight, bias = state[f"hidden_layers.{i}.weight"], state[f"hidden_layers.{i}.bias"]
            x = torch.nn.functional.linear(activation(x), torch.from_numpy(weight), torch.from_numpy(bias))
            i += 1
    return x.numpy()


def verify(state: StateDict, params: dict, config: AlignerConfig) -> float:
    """The converted aligner against Talk2DINO's projection in PyTorch on 4 random text features: the max
    absolute difference relative to the reference's max |value|."""
    from sedino_jax.encoder.aligner import Aligner

    text = np.random.default_rng(0).standard_normal((4, config.text_dim)).astype(np.float32)
    ours = np.asarray(Aligner(config, params)(text))
    ref = _torch_reference(state, config.act, text)
    return float(np.max(np.abs(ours - ref)) / (np.max(np.abs(ref)) + 1e-12))
