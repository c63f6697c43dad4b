"""The aligner φ: CLIP text space (P) -> DINOv2 patch space (D).

    φ(t) = Linear(D→D)(act(Linear(P→D)(t)))        act = GELU (the SeDINO paper) or tanh (Talk2DINO)

`hidden_layers` counts the D→D layers after the first (1 in both papers; Talk2DINO's code allows more).
Params are a plain pytree `{"dense_0": {"kernel", "bias"}, "dense_1": ...}`; a checkpoint is the project's
Orbax layout with `config.json` = `{"family": "aligner", "text_dim", "vision_dim", "act", "hidden_layers"}`.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sedino_jax.errors import SedinoError

ACTIVATIONS = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),  # PyTorch nn.GELU() is the exact erf form
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
}
FAMILY = "aligner"


class AlignerMLP(nn.Module):
    """Linear(P→D) → act → Linear(D→D) [→ act → Linear(D→D) ...]."""

    vision_dim: int
    act: str = "gelu"
    hidden_layers: int = 1

    @nn.compact
    def __call__(self, text: jax.Array) -> jax.Array:
        activation = ACTIVATIONS[self.act]
        x = nn.Dense(self.vision_dim, name="dense_0")(text)  # (..., D)
        for i in range(self.hidden_layers):
            x = nn.Dense(self.vision_dim, name=f"dense_{i + 1}")(activation(x))
        return x


def aligner_config(text_dim: int, vision_dim: int, act: str = "gelu", hidden_layers: int = 1) -> dict:
    if act not in ACTIVATIONS:
        raise SedinoError(f"unknown aligner activation {act!r}; expected one of {sorted(ACTIVATIONS)}")
    if text_dim <= 0 or vision_dim <= 0 or hidden_layers < 0:
        raise SedinoError(f"bad aligner sizes text_dim={text_dim}, vision_dim={vision_dim}, "
                          f"hidden_layers={hidden_layers}")
    return {"family": FAMILY, "text_dim": int(text_dim), "vision_dim": int(vision_dim), "act": act,
            "hidden_layers": int(hidden_layers)}


def _module(config: dict) -> AlignerMLP:
    return AlignerMLP(config["vision_dim"], act=config["act"], hidden_layers=config["hidden_layers"])


def init_aligner_params(config: dict, seed: int = 0) -> Any:
    """Random φ params (Flax default init: LeCun-normal kernels, zero biases)."""
    dummy = jnp.zeros((1, config["text_dim"]), jnp.float32)
    return _module(config).init(jax.random.PRNGKey(seed), dummy)["params"]


def apply_aligner(params: Any, text: jax.Array, config: dict) -> jax.Array:
    """φ(text): (..., P) -> (..., D), computed in float32 (tiny next to the towers)."""
    return _module(config).apply({"params": params}, jnp.asarray(text, jnp.float32))


def check_aligner_params(params: Any, config: dict) -> None:
    """Raise SedinoError if `params` do not have the shapes `config` says."""
    expected = {"dense_0": (config["text_dim"], config["vision_dim"])}
    for i in range(config["hidden_layers"]):
        expected[f"dense_{i + 1}"] = (config["vision_dim"], config["vision_dim"])
    problems = []
    if set(params) != set(expected):
        problems.append(f"layers {sorted(params)}, expected {sorted(expected)}")
    for name, shape in expected.items():
        if name in params:
            kernel, bias = tuple(params[name]["kernel"].shape), tuple(params[name]["bias"].shape)
            if kernel != shape or bias != shape[1:]:
                problems.append(f"{name}: kernel {kernel} bias {bias}, expected {shape} and {shape[1:]}")
    if problems:
        raise SedinoError("aligner params do not fit their config: " + "; ".join(problems))


@dataclasses.dataclass
class Aligner:
    """φ with its params and config; `aligner(text)` maps (..., P) CLIP features to (..., D)."""

    params: Any
    config: dict

    @property
    def text_dim(self) -> int:
        return self.config["text_dim"]

    @property
    def vision_dim(self) -> int:
        return self.config["vision_dim"]

    def __call__(self, text: jax.Array) -> jax.Array:
        return _apply_jit(self.params, text, _frozen(self.config))

    def save(self, out: str | os.PathLike, overwrite: bool = False) -> None:
        from sedino_jax.checkpoint import save_checkpoint

        save_checkpoint(out, self.params, self.config, overwrite=overwrite)

    @classmethod
    def random(cls, text_dim: int, vision_dim: int, act: str = "gelu", hidden_layers: int = 1,
               seed: int = 0) -> Aligner:
        config = aligner_config(text_dim, vision_dim, act, hidden_layers)
        return cls(init_aligner_params(config, seed), config)


def _frozen(config: dict) -> tuple:
    return tuple(sorted(config.items()))


def _apply_static(params: Any, text: jax.Array, frozen: tuple) -> jax.Array:
    return apply_aligner(params, text, dict(frozen))


_apply_jit = jax.jit(_apply_static, static_argnums=2)


def load_aligner(path: str | os.PathLike) -> Aligner:
    """Read an aligner checkpoint written by `Aligner.save` or `sedino convert aligner`."""
    from sedino_jax.checkpoint import load_checkpoint, load_config

    config = load_config(path)
    if config.get("family") != FAMILY:
        family = config.get("family", "unknown")
        raise SedinoError(f"{path} holds a {family!r} checkpoint, expected an aligner")
    params, config = load_checkpoint(path)
    params = jax.tree.map(jnp.asarray, params)
    check_aligner_params(params, config)
    return Aligner(params, config)


def random_aligner_for(text_dim: int, vision_dim: int, act: str = "gelu", seed: int = 0) -> Aligner:
    """A randomly initialised φ sized to the towers, with a warning: its outputs mean nothing."""
    warnings.warn(
        f"no aligner checkpoint given: using a RANDOM aligner {text_dim}->{vision_dim} ({act}); head "
        "selection and segmentation are meaningless until you pass --aligner "
        "(train one, or `sedino convert aligner` Talk2DINO weights)",
        stacklevel=2,
    )
    return Aligner.random(text_dim, vision_dim, act=act, seed=seed)
