"""The aligner φ: CLIP text space (P) -> DINOv2 patch space (D).

    φ(t) = Linear(D→D)(act(Linear(P→D)(t)))        act = GELU (the SeDINO paper) or tanh (Talk2DINO)

`hidden_layers` counts the D→D layers after the first (1 in both papers; Talk2DINO's code allows more).
Params are a plain pytree `{"dense_0": {"kernel", "bias"}, "dense_1": ...}`; the sizes are an
`AlignerConfig`; a checkpoint is the project's Orbax layout with `config.json` =
`{"family": "aligner", "text_dim", "vision_dim", "act", "hidden_layers"}`.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from sedino_jax.checkpoint import read_model_checkpoint
from sedino_jax.errors import SedinoError
from sedino_jax.model_config import ModelConfig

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


@dataclasses.dataclass(frozen=True)
class AlignerConfig(ModelConfig):
    """φ's sizes: CLIP text features (text_dim = P) -> DINOv2 features (vision_dim = D)."""

    family: ClassVar[str] = "aligner"
    title: ClassVar[str] = "aligner"
    text_dim: int
    vision_dim: int
    act: str = "gelu"
    hidden_layers: int = 1  # D→D layers after the first

    def __post_init__(self):
        if self.act not in ACTIVATIONS:
            raise SedinoError(
                f"unknown aligner activation {self.act!r}; expected one of {sorted(ACTIVATIONS)}"
            )
        if self.text_dim <= 0 or self.vision_dim <= 0 or self.hidden_layers < 0:
            raise SedinoError(f"bad aligner sizes text_dim={self.text_dim}, vision_dim={self.vision_dim}, "
                              f"hidden_layers={self.hidden_layers}")


def _module(config: AlignerConfig) -> AlignerMLP:
    return AlignerMLP(config.vision_dim, act=config.act, hidden_layers=config.hidden_layers)


def init_aligner_params(config: AlignerConfig, seed: int = 0) -> Any:
    """Random φ params (Flax default init: LeCun-normal kernels, zero biases)."""
    dummy = jnp.zeros((1, config.text_dim), jnp.float32)
    return _module(config).init(jax.random.PRNGKey(seed), dummy)["params"]


def _param_shapes(config: AlignerConfig) -> Any:
    """φ's params pytree for `config` as shapes only (traced, nothing computed)."""
    return jax.eval_shape(lambda: init_aligner_params(config))


def apply_aligner(params: Any, text: jax.Array, config: AlignerConfig) -> jax.Array:
    """φ(text): (..., P) -> (..., D), computed in float32 (tiny next to the towers). Pure; `config` is
    hashable, so it can be a static argument of `jax.jit`."""
    return _module(config).apply({"params": params}, jnp.asarray(text, jnp.float32))


def check_aligner_params(params: Any, config: AlignerConfig) -> None:
    """Raise SedinoError if `params` do not have the shapes `config` says."""
    expected = {"dense_0": (config.text_dim, config.vision_dim)}
    for i in range(config.hidden_layers):
        expected[f"dense_{i + 1}"] = (config.vision_dim, config.vision_dim)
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
    """φ with its config and params: `Aligner(config, params)`; `aligner(text)` maps (..., P) CLIP features
    to (..., D)."""

    config: AlignerConfig
    params: Any

    def __post_init__(self):
        if not isinstance(self.config, AlignerConfig):
            raise SedinoError(f"Aligner(config, params) takes an AlignerConfig first, got "
                              f"{type(self.config).__name__}")
        check_aligner_params(self.params, self.config)

    @property
    def text_dim(self) -> int:
        return self.config.text_dim

    @property
    def vision_dim(self) -> int:
        return self.config.vision_dim

    def __call__(self, text: jax.Array) -> jax.Array:
        return _apply_jit(self.params, text, self.config)

    def save(self, out: str | os.PathLike, overwrite: bool = False) -> None:
        from sedino_jax.checkpoint import save_checkpoint

        save_checkpoint(out, self.params, self.config.to_dict(), overwrite=overwrite)

    @classmethod
    def random(cls, text_dim: int, vision_dim: int, act: str = "gelu", hidden_layers: int = 1,
               seed: int = 0) -> Aligner:
        config = AlignerConfig(text_dim, vision_dim, act, hidden_layers)
        return cls(config, init_aligner_params(config, seed))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, verify: bool = True,
                        strict: bool = False) -> Aligner:
        """Read a checkpoint written by `Aligner.save` or `sedino convert aligner` (`verify=False` skips the
        manifest hashes and finiteness check). Talk2DINO's PyTorch weights go through
        `sedino_jax.load_aligner`."""
        params, config = read_model_checkpoint(path, AlignerConfig, verify=verify, strict=strict,
                                               param_shapes=_param_shapes)
        return cls(config, jax.tree.map(jnp.asarray, params))


_apply_jit = jax.jit(apply_aligner, static_argnums=2)


def random_aligner_for(text_dim: int, vision_dim: int, act: str = "gelu", seed: int = 0) -> Aligner:
    """A randomly initialised φ sized to the towers, with a warning: its outputs mean nothing."""
    warnings.warn(
        f"no aligner checkpoint given: using a RANDOM aligner {text_dim}->{vision_dim} ({act}); head "
        "selection and segmentation are meaningless until you pass --aligner "
        "(train one, or `sedino convert aligner` Talk2DINO weights)",
        stacklevel=2,
    )
    return Aligner.random(text_dim, vision_dim, act=act, seed=seed)
