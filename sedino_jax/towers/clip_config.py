"""CLIP's configuration: `ClipConfig` (a text tower, a vision tower and the shared projection width), read
from Hugging Face config.json files and OpenAI variant names. The towers are `sedino_jax.towers.clip`,
which exports these names too."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from sedino_jax.errors import SedinoError
from sedino_jax.model_config import ModelConfig
from sedino_jax.towers.variants import decode_variant

_ACTIVATIONS = ("quick_gelu", "gelu", "gelu_new", "gelu_pytorch_tanh")


# ----------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class ClipTextConfig:
    vocab_size: int = 49408
    width: int = 512
    mlp_dim: int = 2048
    depth: int = 12
    num_heads: int = 8
    context_length: int = 77
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    eos_token_id: int = 2  # 2 -> pool at argmax(ids) (OpenAI, old HF configs); else first position of this id


@dataclasses.dataclass(frozen=True)
class ClipVisionConfig:
    image_size: int = 224
    patch_size: int = 16
    width: int = 768
    mlp_dim: int = 3072
    depth: int = 12
    num_heads: int = 12
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    num_channels: int = 3

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size


# OpenAI's released ViTs: (text width, text heads, vision width, vision depth, vision heads, projection)
_VARIANTS = {
    "B": (512, 8, 768, 12, 12, 512),
    "L": (768, 12, 1024, 24, 16, 768),
}


@dataclasses.dataclass(frozen=True)
class ClipConfig(ModelConfig):
    """What a CLIP checkpoint is; `config.json` = `{"family": "clip", "text": {...}, "vision": {...},
    "projection_dim": P}` (older checkpoints nest the same under "model": they still load)."""

    family: ClassVar[str] = "clip"
    title: ClassVar[str] = "CLIP"
    text: ClipTextConfig = ClipTextConfig()
    vision: ClipVisionConfig = ClipVisionConfig()
    projection_dim: int = 512

    def __post_init__(self):
        for tower in (self.text, self.vision):
            if tower.hidden_act not in _ACTIVATIONS:
                raise SedinoError(
                    f"unsupported CLIP hidden_act {tower.hidden_act!r}; expected one of {_ACTIVATIONS}"
                )
            if tower.num_heads <= 0 or tower.width % tower.num_heads:
                raise SedinoError(f"CLIP width {tower.width} is not divisible by {tower.num_heads} heads")
        if self.vision.image_size % self.vision.patch_size:
            raise SedinoError(
                f"CLIP image_size {self.vision.image_size} is not a multiple of "
                f"patch_size {self.vision.patch_size}"
            )

    @classmethod
    def from_variant(cls, name: str) -> ClipConfig:
        """OpenAI's configs by name: "B/32", "B/16", "L/14", "L/14-336" ("ViT-B/16" too)."""
        examples = "'B/32', 'B/16', 'L/14', 'L/14-336'"
        variant = decode_variant(name, family="CLIP", sizes=_VARIANTS, resolutions=True, examples=examples)
        if variant.patch is None:
            raise SedinoError(f"CLIP variant {name!r} needs a patch size; expected one of {examples}")
        t_width, t_heads, v_width, v_depth, v_heads, proj = _VARIANTS[variant.size]
        return cls(
            text=ClipTextConfig(width=t_width, mlp_dim=4 * t_width, num_heads=t_heads),
            vision=ClipVisionConfig(
                image_size=variant.resolution or 224, patch_size=variant.patch, width=v_width,
                mlp_dim=4 * v_width, depth=v_depth, num_heads=v_heads,
            ),
            projection_dim=proj,
        )

    @classmethod
    def _from_fields(cls, fields: dict) -> ClipConfig:
        fields = dict(fields.get("model", fields))  # the older layout nests the model under "model"
        expected = {"text", "vision", "projection_dim"}
        if set(fields) != expected:
            raise SedinoError(
                f"a CLIP config needs exactly the keys {sorted(expected)}, got {sorted(fields)}"
            )
        return cls(
            text=ClipTextConfig(**fields["text"]),
            vision=ClipVisionConfig(**fields["vision"]),
            projection_dim=fields["projection_dim"],
        )

    @classmethod
    def from_hf(cls, hf_config: Any) -> ClipConfig:
        """From a transformers `CLIPConfig` (or its `to_dict()`)."""
        d = hf_config if isinstance(hf_config, dict) else hf_config.to_dict()
        t, v = d["text_config"], d["vision_config"]
        eos = t.get("eos_token_id", 2)
        if isinstance(eos, list):
            raise SedinoError(f"CLIP text config with several eos_token_id values {eos} is not supported")
        return cls(
            text=ClipTextConfig(
                vocab_size=t["vocab_size"], width=t["hidden_size"], mlp_dim=t["intermediate_size"],
                depth=t["num_hidden_layers"], num_heads=t["num_attention_heads"],
                context_length=t["max_position_embeddings"], hidden_act=t["hidden_act"],
                layer_norm_eps=t["layer_norm_eps"], eos_token_id=int(eos),
            ),
            vision=ClipVisionConfig(
                image_size=v["image_size"], patch_size=v["patch_size"], width=v["hidden_size"],
                mlp_dim=v["intermediate_size"], depth=v["num_hidden_layers"],
                num_heads=v["num_attention_heads"], hidden_act=v["hidden_act"],
                layer_norm_eps=v["layer_norm_eps"], num_channels=v.get("num_channels", 3),
            ),
            projection_dim=d["projection_dim"],
        )
