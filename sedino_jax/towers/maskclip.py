"""MaskCLIP dense features (Zhou et al., 2022): CLIP's image tower as a per-patch classifier, no training.

In the last visual block, the q·k attention is skipped and each patch keeps its own value embedding:
    x = residual stream entering the last block, (B, 1 + N, D) (after `pre_ln` and blocks 0..L-2)
    f_p = proj(post_ln(out_proj(v_proj(ln1(x_p)))))          (B, h, w, P), un-normalised
(no residual, no MLP: the block's output is the value path alone). Classifying each patch by the cosine of
f_p with CLIP text embeddings is the CLIP-only baseline of open-vocabulary segmentation tables.
Pure functions of the CLIP params (a `ClipModel`'s `params`, `config`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sedino_jax.towers.clip import ClipConfig, VisionTower, _layer_norm


def maskclip_features(params: Any, config: ClipConfig, images: jax.Array, *, dtype: Any = jnp.float32
                      ) -> jax.Array:
    """images (B, H, W, 3), CLIP-normalised, sides multiples of the patch -> (B, h, w, P) float32.

    Other sizes than the config's resize the position embeddings as `encode_image(...,
    interpolate_pos_encoding=True)` does."""
    vision = config.vision
    depth = vision.depth
    last = params["vision"]["encoder"][f"block{depth - 1}"]
    trimmed = dict(params["vision"])
    trimmed["encoder"] = {k: v for k, v in params["vision"]["encoder"].items() if k != f"block{depth - 1}"}
    tower = VisionTower(dataclasses.replace(vision, depth=depth - 1), dtype)
    _, out = tower.apply({"params": trimmed}, images.astype(dtype))
    x = out["tokens"][:, 1:]  # (B, N, D) patch tokens entering the last block
    batch, n, width = x.shape
    eps = vision.layer_norm_eps
    y = _layer_norm(eps, dtype, "ln1").apply({"params": last["ln1"]}, x)
    y = nn.Dense(width, dtype=dtype).apply({"params": last["attn"]["value"]}, y)
    y = nn.Dense(width, dtype=dtype).apply({"params": last["attn"]["out"]}, y)
    y = _layer_norm(eps, dtype, "post_ln").apply({"params": params["vision"]["post_ln"]}, y)
    f = nn.Dense(config.projection_dim, use_bias=False, dtype=dtype).apply(
        {"params": params["visual_projection"]}, y)  # (B, N, P)
    h, w = images.shape[1] // vision.patch_size, images.shape[2] // vision.patch_size
    return f.reshape(batch, h, w, -1).astype(jnp.float32)
