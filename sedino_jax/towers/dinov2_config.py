"""DINOv2's configurations: `Dinov2Config` says what a checkpoint is (sizes, FFN kind, and the numerics rules
of the origin it came from), `Dinov2Compute` how to run it (dtypes, kernels), with named presets (`PRESETS`:
"default", "throughput"). The model is `sedino_jax.towers.dinov2`, which exports these names too."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax.numpy as jnp

from sedino_jax.errors import SedinoError
from sedino_jax.model_config import ModelConfig
from sedino_jax.towers import kernels
from sedino_jax.towers.variants import decode_variant

# width, depth, heads; head_dim is 64 in every released DINOv2
VARIANTS = {"S": (384, 12, 6), "B": (768, 12, 12), "L": (1024, 24, 16), "g": (1536, 40, 24)}

# origin -> (antialias, offset) of the position-embedding interpolation; offset > 0 means PyTorch gets
# scale_factor=(n + offset) / grid instead of size=n
INTERPOLATION_RULES = {
    "hf": (False, 0.0),
    "hf-registers": (True, 0.0),
    "facebookresearch": (False, 0.1),
    "facebookresearch-registers": (True, 0.0),
}


def swiglu_hidden_dim(hidden_size: int, mlp_ratio: float = 4.0) -> int:
    """DINOv2's SwiGLU width: two thirds of the MLP width, rounded up to a multiple of 8 (4096 for g/14)."""
    return (int(int(hidden_size * mlp_ratio) * 2 / 3) + 7) // 8 * 8


@dataclasses.dataclass(frozen=True)
class Dinov2Config(ModelConfig):
    """What a DINOv2 checkpoint is: sizes, FFN kind, and the numerics rules of where it came from."""

    family: ClassVar[str] = "dinov2"
    title: ClassVar[str] = "DINOv2"

    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    mlp_dim: int = 3072  # hidden width of the FFN (per branch for SwiGLU)
    ffn: str = "mlp"  # "mlp" (Linear-GELU-Linear) or "swiglu" (g/14)
    patch_size: int = 14
    num_channels: int = 3
    num_register_tokens: int = 0
    pos_grid: int = 37  # the learned position embeddings form a pos_grid × pos_grid grid (518 / 14)
    interpolate_antialias: bool = False
    interpolate_offset: float = 0.0
    layer_norm_eps: float = 1e-6
    origin: str = "hf"  # a key of INTERPOLATION_RULES; kept for the record

    def __post_init__(self):
        if self.ffn not in ("mlp", "swiglu"):
            raise SedinoError(f"Dinov2Config.ffn must be 'mlp' or 'swiglu', got {self.ffn!r}")
        if self.num_heads <= 0 or self.hidden_size % self.num_heads:
            raise SedinoError(
                f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}"
            )

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @classmethod
    def from_variant(
        cls, variant: str, *, registers: int = 0, origin: str | None = None, **overrides
    ) -> Dinov2Config:
        """ "S/14", "B/14", "L/14", "g/14" (SwiGLU; "ViT-B/14" too); `registers=4` for the register models;
        overrides win."""
        name = decode_variant(variant, family="DINOv2", sizes=VARIANTS, patches=(14,),
                              examples="S/14, B/14, L/14, g/14").size
        width, depth, heads = VARIANTS[name]
        origin = origin or ("hf-registers" if registers else "hf")
        if origin not in INTERPOLATION_RULES:
            raise SedinoError(f"unknown origin {origin!r}; expected one of {', '.join(INTERPOLATION_RULES)}")
        antialias, offset = INTERPOLATION_RULES[origin]
        fields = dict(
            hidden_size=width,
            num_layers=depth,
            num_heads=heads,
            mlp_dim=swiglu_hidden_dim(width) if name == "g" else 4 * width,
            ffn="swiglu" if name == "g" else "mlp",
            num_register_tokens=registers,
            interpolate_antialias=antialias,
            interpolate_offset=offset,
            origin=origin,
        )
        fields.update(overrides)
        return cls(**fields)


def _dtype(value: Any) -> Any:
    return None if value is None else jnp.dtype(value)


@dataclasses.dataclass(frozen=True)
class Dinov2Compute:
    """How a DINOv2 runs (not what it is): the numbers it computes in and the kernels it uses.

    Named presets are in `PRESETS`; `Dinov2Compute.preset("throughput", norm_impl="xla")` takes one and
    overrides fields. Every option keeps the checkpoint; all but `residual_dtype` keep the float32 numerics
    within rounding (see the README for the measured errors).
    """

    dtype: Any = jnp.float32  # compute dtype of matmuls and attention (LayerNorm/softmax stay float32)
    param_dtype: Any = None  # dtype the matmul kernels are stored in; None: `dtype`
    scan_layers: bool = False  # lax.scan over blocks (faster compile) instead of unrolled
    attention_impl: str | None = None  # None: cuDNN on NVIDIA GPUs for 16-bit compute, XLA otherwise
    residual_dtype: Any = jnp.float32  # bfloat16 halves the residual stream's memory traffic (less exact)
    split_qkv: bool = False  # q, k, v from three matmuls, k/v biases folded (see _split_attention_params)
    mlp_impl: str | None = None  # "pallas": fc1 + bias + GELU in one Pallas kernel; None/"xla": XLA (faster)
    # bias + residual + LayerNorm: "pallas" (one Pallas kernel) or "xla"; None: Pallas for 16-bit compute on
    # NVIDIA GPUs at >= 16,384 rows (batch >= 64 at 224), where it is faster (kernels.norm_implementation)
    norm_impl: str | None = None

    def __post_init__(self):
        for name in ("dtype", "param_dtype", "residual_dtype"):  # hashable, comparable dtypes
            object.__setattr__(self, name, _dtype(getattr(self, name)))
        if self.attention_impl not in (None, "xla", "cudnn"):
            raise SedinoError(f"attention_impl must be 'cudnn', 'xla' or None, got {self.attention_impl!r}")
        kernels.mlp_implementation(self.mlp_impl)  # raises on an unknown name
        kernels.norm_implementation(self.norm_impl)

    @property
    def kernel_dtype(self) -> Any:
        return self.dtype if self.param_dtype is None else self.param_dtype

    @classmethod
    def preset(cls, name: str | Dinov2Compute = "default", **overrides) -> Dinov2Compute:
        """A preset by name (or a Dinov2Compute), with `overrides` replacing its fields; None values are
        skipped, so callers can pass optional arguments straight through."""
        if isinstance(name, Dinov2Compute):
            base = name
        elif name in PRESETS:
            base = PRESETS[name]
        else:
            raise SedinoError(f"unknown DINOv2 compute preset {name!r}; expected one of {', '.join(PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise SedinoError(f"unknown DINOv2 compute options {unknown}; known: {sorted(fields)}")
        return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


PRESETS = {
    # float32 everywhere: the reference numerics
    "default": Dinov2Compute(),
    # large batches on a GPU: bf16 matmuls and residual stream, split q/k/v (README: Throughput settings)
    "throughput": Dinov2Compute(dtype=jnp.bfloat16, residual_dtype=jnp.bfloat16, split_qkv=True),
}
