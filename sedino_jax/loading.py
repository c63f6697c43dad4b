"""Loading models from anything: a converted checkpoint directory or a raw source `sedino convert` takes.

This is the one layer that knows both the models (`towers/`, `encoder/`) and the converters
(`weights_conversion/`): the models read converted checkpoints only (`Dinov2Model.from_checkpoint`,
`ClipModel.from_checkpoint`, `Aligner.from_checkpoint`), and a raw source (a Hugging Face directory, a
facebookresearch / OpenAI / open_clip / Talk2DINO file, a Hub id) is converted here, in memory.

    dino = load_dinov2("checkpoints/dinov2-b14-reg", preset="throughput")
    clip = load_clip("openai/clip-vit-base-patch16", dtype=jnp.bfloat16)
    phi = load_aligner("vitb_mlp_infonce.pth")                  # Talk2DINO weights: tanh
    encoder = load_encoder(dino_src, clip_src, phi_src, preset="throughput", image_size=448)
"""

from __future__ import annotations

import os
from typing import Any

from sedino_jax.checkpoint import is_checkpoint
from sedino_jax.encoder.aligner import Aligner, random_aligner_for
from sedino_jax.encoder.encoder import SedinoEncoder
from sedino_jax.towers.clip import ClipModel
from sedino_jax.towers.dinov2 import Dinov2Compute, Dinov2Model

Source = str | os.PathLike


def load_dinov2(
    src: Source | Dinov2Model,
    *,
    preset: str | Dinov2Compute = "default",
    dtype: Any = None,
    num_heads: int | None = None,
    verify: bool = True,
    **compute_options: Any,
) -> Dinov2Model:
    """A DINOv2 from a converted checkpoint directory, or from anything `sedino convert dinov2` takes (a
    Hugging Face directory, a facebookresearch `.pth`, a Hub id), converted in memory.

    How it runs: `preset` ("default": float32; "throughput": bf16 matmuls and residual stream, split
    q/k/v), with `dtype` and `compute_options` (any `Dinov2Compute` field: `param_dtype`, `scan_layers`,
    `attention_impl`, `residual_dtype`, `split_qkv`, `mlp_impl`, `norm_impl`) overriding its fields.
    `num_heads` is for facebookresearch files of non-standard width, as `sedino convert --num-heads`.
    A Dinov2Model passes through with a new compute if one is asked for (its params are reused).
    `verify=False` skips a checkpoint's manifest hashes and finiteness check.
    """
    compute = Dinov2Compute.preset(preset, dtype=dtype, **compute_options)
    if isinstance(src, Dinov2Model):
        return src if compute == src.compute else Dinov2Model(src.config, src.params, preset=compute)
    if is_checkpoint(src):
        return Dinov2Model.from_checkpoint(src, preset=compute, verify=verify)
    from weights_conversion.dinov2 import convert

    params, config = convert(src, num_heads=num_heads)
    return Dinov2Model(config, params, preset=compute)


def load_clip(src: Source | ClipModel, *, dtype: Any = None, hidden_act: str | None = None,
              max_batch: int = 256, verify: bool = True) -> ClipModel:
    """A CLIP from a converted checkpoint directory, or from anything `sedino convert clip` takes (a Hugging
    Face CLIPModel directory, an OpenAI `.pt`, an open_clip state dict, a Hub id), converted in memory.
    `dtype`: compute dtype (default float32); `hidden_act="gelu"` for open_clip's GELU files, as
    `sedino convert --hidden-act`. A ClipModel passes through (rebuilt if `dtype` differs).
    `verify=False` skips a checkpoint's manifest hashes and finiteness check."""
    import jax.numpy as jnp

    if isinstance(src, ClipModel):
        if dtype is None or jnp.dtype(dtype) == src.dtype:
            return src
        return ClipModel(src.config, src.params, dtype=dtype, max_batch=src.max_batch)
    options = dict(dtype=jnp.float32 if dtype is None else dtype, max_batch=max_batch)
    if is_checkpoint(src):
        return ClipModel.from_checkpoint(src, verify=verify, **options)
    from weights_conversion.clip import convert

    params, config = convert(src, hidden_act=hidden_act)
    return ClipModel(config, params, **options)


def load_aligner(src: Source | Aligner, *, act: str = "tanh", verify: bool = True) -> Aligner:
    """An aligner φ from a checkpoint (`Aligner.save`, `sedino convert aligner`), or from a Talk2DINO
    projection file converted in memory; `act` is that file's activation (Talk2DINO: tanh), as
    `sedino convert aligner --act`. A checkpoint names its own activation; `verify=False` skips its
    manifest hashes and finiteness check."""
    if isinstance(src, Aligner):
        return src
    if is_checkpoint(src):
        return Aligner.from_checkpoint(src, verify=verify)
    from weights_conversion.aligner import convert

    params, config = convert(src, act=act)
    return Aligner(config, params)


def load_encoder(
    dinov2: Source | Dinov2Model,
    clip: Source | ClipModel,
    aligner: Source | Aligner | None = None,
    *,
    dtype: Any = None,
    preset: str | Dinov2Compute = "default",
    act: str = "gelu",
    verify: bool = True,
    **kwargs: Any,
) -> SedinoEncoder:
    """`SedinoEncoder.load` for raw sources too: each tower from a checkpoint or anything `sedino convert`
    takes, DINOv2 with `preset` (and `dtype` over it), CLIP in `dtype` (float32 by default). Without
    `aligner`, a random φ with activation `act`, with a warning. `verify` as `load_dinov2`'s, for every
    checkpoint. `kwargs` go to `SedinoEncoder`."""
    dinov2_model = load_dinov2(dinov2, preset=preset, dtype=dtype, verify=verify)
    clip_model = load_clip(clip, dtype=dtype, verify=verify)
    if aligner is None:
        phi = random_aligner_for(clip_model.config.projection_dim, dinov2_model.config.hidden_size, act)
    else:
        phi = load_aligner(aligner, verify=verify)
    return SedinoEncoder(dinov2_model, clip_model, phi, **kwargs)
