"""Frozen visual towers for a policy: rendered uint8 frames -> a small grid of patch features, in jnp.

Encoders (`ENCODERS`):
- "clip":   CLIP's image tower, its last-layer patch tokens (before `post_layernorm`), CLIP mean/std;
- "dino":   DINOv2's final-norm patch tokens v, ImageNet mean/std;
- "sedino": SeDINO ṽ = Σ_j ṽ_j: DINOv2 + φ(CLIP text of the instruction's tags) + per-head selection;
- "none":   no image at all (proprioception and instruction only): the visual-free baseline.

Frames are preprocessed on the device (`towers.image.preprocess`: shortest edge to the tower's input size,
center crop, normalise), encoded, then area-pooled to `grid` x `grid` tokens: what the policy head reads
and what the demonstration feature cache stores (16 tokens x D per step instead of 256 x D).

Every instruction (task) gets one packed row (`instruction_table`): [CLIP text embedding (P) | its tags'
CLIP text features (max_tags x P) | tag mask (max_tags)], which `rollout.evaluate` hands to each world's
policy as its `instruction_features`; `unpack` splits it again inside the jitted policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError

ENCODERS = ("clip", "dino", "sedino", "none")


def pool_grid(tokens: jax.Array, grid: int) -> jax.Array:
    """(B, h, w, D) -> (B, grid * grid, D): mean over the patches falling into each cell (area pooling,
    fractional cell borders weighted by overlap), so any patch grid pools to the same token count."""
    b, h, w, d = tokens.shape

    def weights(n: int) -> np.ndarray:  # (grid, n) overlap of cell i with patch j, rows sum to one
        edges = np.linspace(0.0, n, grid + 1)
        lo, hi = edges[:-1, None], edges[1:, None]
        j = np.arange(n)[None]
        overlap = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None)
        return (overlap / overlap.sum(1, keepdims=True)).astype(np.float32)

    wh, ww = jnp.asarray(weights(h)), jnp.asarray(weights(w))
    pooled = jnp.einsum("ih,bhwd,jw->bijd", wh, tokens.astype(jnp.float32), ww)  # (B, grid, grid, D)
    return pooled.reshape(b, grid * grid, d)


class Towers:
    """The frozen towers of one encoder kind, with a pure `features(params, ...)` and the instruction table.

    `Towers(encoder, clip=ClipModel, dinov2=Dinov2Model | None, aligner=Aligner | None, tower_size=224,
    grid=4, max_tags=8)`. CLIP is always needed (the instruction's text embedding); DINOv2 for "dino" and
    "sedino"; the aligner for "sedino" (a random one is made, with a warning, when it is None).
    """

    def __init__(
        self,
        encoder: str,
        *,
        clip: Any,
        dinov2: Any = None,
        aligner: Any = None,
        tower_size: int = 224,
        grid: int = 4,
        max_tags: int = 8,
        threshold: float = 0.0,
        mode: str = "embedding",
        tag_backend: str = "lexicon",
    ):
        if encoder not in ENCODERS:
            raise SedinoError(f"unknown encoder {encoder!r}; expected one of {', '.join(ENCODERS)}")
        if encoder in ("dino", "sedino") and dinov2 is None:
            raise SedinoError(f"encoder {encoder!r} needs a DINOv2 tower (--dinov2 CKPT)")
        if grid < 1:
            raise SedinoError(f"grid must be >= 1, got {grid}")
        self.encoder, self.clip, self.dinov2 = encoder, clip, dinov2
        self.grid, self.max_tags, self.threshold, self.mode = int(grid), int(max_tags), float(threshold), mode
        self.tag_backend = tag_backend
        self.text_dim = int(clip.config.projection_dim)
        if encoder == "sedino" and aligner is None:
            from sedino_jax.encoder.aligner import random_aligner_for

            aligner = random_aligner_for(self.text_dim, dinov2.config.hidden_size)
        self.aligner = aligner
        if encoder == "sedino" and (
            aligner.text_dim != self.text_dim or aligner.vision_dim != dinov2.config.hidden_size
        ):
            raise SedinoError(
                f"the aligner maps {aligner.text_dim}->{aligner.vision_dim} but the towers need "
                f"{self.text_dim} (CLIP projection) -> {dinov2.config.hidden_size} (DINOv2 width)"
            )
        if encoder == "clip":
            self.tower_size = int(clip.config.vision.image_size)
            self.dim = int(clip.config.vision.width)
        elif encoder in ("dino", "sedino"):
            patch = dinov2.config.patch_size
            if tower_size % patch:
                raise SedinoError(f"tower_size {tower_size} is not a multiple of the patch size {patch}")
            self.tower_size, self.dim = int(tower_size), int(dinov2.config.hidden_size)
        else:
            self.tower_size, self.dim = int(tower_size), 0
        self._text_cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------------------------ parameters
    @property
    def params(self) -> dict:
        """What `features` reads (frozen): the towers' params for this encoder."""
        if self.encoder == "clip":
            return {"clip": self.clip.params}
        if self.encoder == "dino":
            return {"dinov2": self.dinov2.params}
        if self.encoder == "sedino":
            return {"dinov2": self.dinov2.params, "aligner": self.aligner.params}
        return {}

    @property
    def instruction_size(self) -> int:
        """Length of one packed instruction row: P + max_tags * P + max_tags."""
        return self.text_dim * (1 + self.max_tags) + self.max_tags

    @property
    def num_tokens(self) -> int:
        return 0 if self.encoder == "none" else self.grid * self.grid

    # ------------------------------------------------------------------------------------ text side
    def _text(self, texts: Sequence[str]) -> np.ndarray:
        missing = [t for t in dict.fromkeys(texts) if t not in self._text_cache]
        if missing:
            feats = np.asarray(self.clip.encode_text(missing), np.float32)  # (M, P)
            self._text_cache.update(zip(missing, feats, strict=True))
        return np.stack([self._text_cache[t] for t in texts]) if texts else np.zeros((0, self.text_dim))

    def instruction_table(self, instructions: Sequence[str]) -> np.ndarray:
        """(num_instructions, instruction_size) float32 packed rows (see the module docstring)."""
        from sedino_jax.encoder.tags import extract_tags

        rows = np.zeros((len(instructions), self.instruction_size), np.float32)
        p, t = self.text_dim, self.max_tags
        text = self._text(list(instructions))
        for i, instruction in enumerate(instructions):
            rows[i, :p] = text[i]
            tags = extract_tags(instruction, backend=self.tag_backend)[:t]
            if tags:
                rows[i, p : p + len(tags) * p] = self._text(tags).reshape(-1)
                rows[i, p * (1 + t) : p * (1 + t) + len(tags)] = 1.0
        return rows

    def unpack(self, rows: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(..., instruction_size) -> text (..., P), tags (..., max_tags, P), mask (..., max_tags) bool."""
        p, t = self.text_dim, self.max_tags
        lead = rows.shape[:-1]
        text = rows[..., :p]
        tags = rows[..., p : p * (1 + t)].reshape(*lead, t, p)
        mask = rows[..., p * (1 + t) :] > 0.5
        return text, tags, mask

    # ------------------------------------------------------------------------------------ image side
    def preprocess(self, frames: jax.Array) -> jax.Array:
        """(B, H, W, 3) uint8 frames -> (B, S, S, 3) float32 normalised for the tower (S = tower_size)."""
        from sedino_jax.towers import image

        mean, std = (
            (image.CLIP_MEAN, image.CLIP_STD)
            if self.encoder == "clip"
            else (image.IMAGENET_MEAN, image.IMAGENET_STD)
        )
        s = self.tower_size
        if frames.shape[1:3] == (s, s):  # the renderer already gives the tower's size: normalise only
            return image.normalize(frames, mean, std)
        return image.preprocess(
            frames, size=s, crop=s, mean=mean, std=std, method="bilinear", round_uint8=False
        )

    def features(self, params: dict, frames: jax.Array, rows: jax.Array) -> jax.Array:
        """Pure: frames (B, H, W, 3) uint8 and packed instruction rows (B, instruction_size) ->
        pooled features (B, grid * grid, D) float32 ((B, 0, 0) for "none")."""
        b = frames.shape[0]
        if self.encoder == "none":
            return jnp.zeros((b, 0, 0), jnp.float32)
        pixels = self.preprocess(frames)  # (B, S, S, 3)
        if self.encoder == "clip":
            from sedino_jax.towers.clip import ClipModule

            _, out = self.clip.module.apply(
                {"params": params["clip"]}, pixels.astype(self.clip.dtype), method=ClipModule.encode_image
            )
            tokens = out["patch_tokens"]  # (B, h, w, Dv)
        else:
            out = self.dinov2.module.apply({"params": params["dinov2"]}, pixels)
            tokens = out.patch_tokens  # (B, h, w, D)
            if self.encoder == "sedino":
                from sedino_jax.encoder.aligner import apply_aligner
                from sedino_jax.encoder.heads import cls_patch_logits, select_heads

                _, tags, mask = self.unpack(rows)
                logits = cls_patch_logits(out.attn_logits, self.dinov2.config.num_register_tokens)
                phi = apply_aligner(params["aligner"], tags, self.aligner.config)  # (B, T, D)
                tokens, _ = select_heads(tokens, logits, phi, mask, threshold=self.threshold, mode=self.mode)
        return pool_grid(tokens.astype(jnp.float32), self.grid)

    def describe(self) -> dict:
        """JSON-ready description (what a policy checkpoint records of its towers)."""
        return {
            "encoder": self.encoder,
            "tower_size": self.tower_size,
            "grid": self.grid,
            "max_tags": self.max_tags,
            "threshold": self.threshold,
            "mode": self.mode,
            "tag_backend": self.tag_backend,
            "dim": self.dim,
            "text_dim": self.text_dim,
        }


def load_towers(
    encoder: str,
    *,
    clip: str,
    dinov2: str | None = None,
    aligner: str | None = None,
    dtype: Any = jnp.float32,
    **kwargs: Any,
) -> Towers:
    """Towers from checkpoint paths (anything `load_clip` / `load_dinov2` / `load_aligner` take)."""
    import sedino_jax

    if encoder in ("dino", "sedino") and dinov2 is None:
        raise SedinoError(f"encoder {encoder!r} needs --dinov2 CKPT")
    clip_model = sedino_jax.load_clip(clip, dtype=dtype)
    dino_model = sedino_jax.load_dinov2(dinov2, dtype=dtype) if encoder in ("dino", "sedino") else None
    phi = sedino_jax.load_aligner(aligner) if (encoder == "sedino" and aligner) else None
    return Towers(encoder, clip=clip_model, dinov2=dino_model, aligner=phi, **kwargs)
