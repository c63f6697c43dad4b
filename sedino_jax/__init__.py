"""sedino-jax: SeDINO, its DINOv2 and CLIP towers, and an MJX manipulation benchmark, in JAX/Flax.

The public API is imported lazily so that `import sedino_jax` (and the CLI's start-up) stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

from sedino_jax._version import __version__ as __version__  # re-exported

# public name -> module that defines it
_LAZY = {
    "SedinoError": "sedino_jax.errors",
    "save_checkpoint": "sedino_jax.checkpoint",
    "load_checkpoint": "sedino_jax.checkpoint",
    # loading: converted checkpoints or raw sources
    "load_dinov2": "sedino_jax.loading",
    "load_clip": "sedino_jax.loading",
    "load_aligner": "sedino_jax.loading",
    "load_encoder": "sedino_jax.loading",
    # models: Model(config, params)
    "Dinov2Model": "sedino_jax.towers.dinov2",
    "Dinov2Config": "sedino_jax.towers.dinov2",
    "Dinov2Compute": "sedino_jax.towers.dinov2",
    "Dinov2Output": "sedino_jax.towers.dinov2",
    "ClipModel": "sedino_jax.towers.clip",
    "ClipConfig": "sedino_jax.towers.clip",
    "tokenize": "sedino_jax.towers.tokenizer",
    "SedinoEncoder": "sedino_jax.encoder.encoder",
    "Aligner": "sedino_jax.encoder.aligner",
    "AlignerConfig": "sedino_jax.encoder.aligner",
    "extract_tags": "sedino_jax.encoder.tags",
    "select_heads": "sedino_jax.encoder.heads",
    "Segmenter": "sedino_jax.encoder.segmentation",
    "segment": "sedino_jax.encoder.segmentation",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sedino_jax' has no attribute {name!r}")
