"""The SeDINO encoder: images + instructions -> semantically supervised DINOv2 features ṽ.

    encoder = SedinoEncoder.load(dinov2_ckpt, clip_ckpt, aligner_ckpt)
    out = encoder(images, ["put the black bowl in the bottom drawer of the cabinet"])
    out.features            # (B, h, w, D) ṽ = Σ_j ṽ_j
    out.tags, out.head      # per image its tags; per tag the selected head (−1 = padding)

Data flow: instruction -> tags (`tags.py`) -> CLIP text features t_j (cached per tag string;
the text tower runs outside the image path) -> φ(t_j) -> per-head selection against the last-layer
CLS attention of DINOv2 (`heads.py`). The image path (DINOv2 + φ + selection + merge) is one jitted
function of (params, images, text features, tag mask); tags are padded to `max_tags` with a mask, so any
tag count up to it reuses the same compiled program, and the selection threshold is a traced argument.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.checkpoint import is_checkpoint
from sedino_jax.encoder.aligner import Aligner, apply_aligner, random_aligner_for
from sedino_jax.encoder.heads import MODES, TagSelection, cls_patch_logits, select_heads
from sedino_jax.encoder.tags import extract_tags
from sedino_jax.errors import ImageError, SedinoError
from sedino_jax.towers.clip import ClipModel
from sedino_jax.towers.dinov2 import Dinov2Compute, Dinov2Model


@flax.struct.dataclass
class EncoderArrays:
    """The jitted image path's outputs (all arrays; leading axes B or (B, T))."""

    features: jax.Array  # (B, h, w, D) ṽ
    patch_tokens: jax.Array  # (B, h, w, D) v, DINOv2's final-norm patch features
    cls_logits: jax.Array  # (B, H, P) last-layer CLS->patch attention logits
    selection: TagSelection  # per tag: head, similarities (B, T, H), margin, confident, weights, dense maps


@flax.struct.dataclass
class EncoderOutput:
    """`SedinoEncoder.__call__`'s result: the arrays plus the tags, unpadded per image (a pytree whose
    leaves are the arrays; the tags are static)."""

    features: jax.Array  # (B, h, w, D)
    tags: list[list[str]] = flax.struct.field(pytree_node=False)
    head: np.ndarray  # (B, T) int, −1 for padding
    similarities: np.ndarray  # (B, T, H) cosine of each head's embedding with φ(t_j)
    margin: np.ndarray  # (B, T) best minus runner-up similarity
    confident: np.ndarray  # (B, T) bool: the head's map was used (margin ≥ threshold)
    dense_similarity: np.ndarray  # (B, T, h, w) cos(v_p, φ(t_j))
    weights: np.ndarray  # (B, T, h, w) ṽ_j = weights · v
    arrays: EncoderArrays


def _check_checkpoint(path: Any, family: str) -> None:
    if not is_checkpoint(path):
        raise SedinoError(
            f"{path} is not a converted {family} checkpoint (config.json and params/ inside): convert it "
            f"with `sedino convert {family} SRC OUT`, or load raw sources with sedino_jax.load_encoder"
        )


def _as_images(images: Any, size: int) -> np.ndarray | jax.Array:
    """uint8 images / PIL images (any size) -> (B, size, size, 3) normalised on the device (shortest edge,
    center crop, the Hugging Face processor's pixels: `preprocessing.preprocess(device=True)`); float NHWC
    passes through as already normalised."""
    from sedino_jax.towers.preprocessing import preprocess

    if isinstance(images, np.ndarray | jax.Array) and np.dtype(images.dtype).kind == "f":
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ImageError(f"normalised images must be (B, H, W, 3) float, got {tuple(images.shape)}")
        return np.asarray(images, np.float32)
    return preprocess(images, shortest_edge=size, crop_size=size, device=True)


class SedinoEncoder:
    """DINOv2 + CLIP + φ with a jitted image path (Octo-style: module params and config held together)."""

    def __init__(
        self,
        dinov2: Any,
        clip: Any,
        aligner: Aligner,
        *,
        max_tags: int = 8,
        threshold: float = 0.0,
        mode: str = "embedding",
        image_size: int = 448,
        tag_backend: str = "lexicon",
        templates: Sequence[str] | str | None = None,
    ):
        hidden, proj = dinov2.config.hidden_size, clip.config.projection_dim
        if aligner.text_dim != proj or aligner.vision_dim != hidden:
            raise SedinoError(
                f"the aligner maps {aligner.text_dim}->{aligner.vision_dim} but the towers need "
                f"{proj} (CLIP projection) -> {hidden} (DINOv2 width)"
            )
        if mode not in MODES:
            raise SedinoError(f"unknown head-similarity mode {mode!r}; expected one of {MODES}")
        if max_tags < 1:
            raise SedinoError(f"max_tags must be at least 1, got {max_tags}")
        if image_size % dinov2.config.patch_size:
            patch = dinov2.config.patch_size
            raise SedinoError(f"image_size {image_size} is not a multiple of the patch size {patch}")
        self.dinov2, self.clip, self.aligner = dinov2, clip, aligner
        self.max_tags, self.threshold, self.mode = max_tags, float(threshold), mode
        self.image_size, self.tag_backend = image_size, tag_backend
        self.templates = templates
        self._text_cache: dict[str, np.ndarray] = {}
        registers = dinov2.config.num_register_tokens
        aligner_config = aligner.config
        module = dinov2.module  # carries the DINOv2's compute options (preset) into the jitted path

        def image_path(dino_params, aligner_params, images, text, tag_mask, threshold):
            out = module.apply({"params": dino_params}, images)
            logits = cls_patch_logits(out.attn_logits, registers)  # (B, H, P)
            tags = apply_aligner(aligner_params, text, aligner_config)  # (B, T, D)
            features, selection = select_heads(out.patch_tokens, logits, tags, tag_mask,
                                               threshold=threshold, mode=mode)
            return EncoderArrays(features=features, patch_tokens=out.patch_tokens, cls_logits=logits,
                                 selection=selection)

        self._image_path = jax.jit(image_path)

    # ----------------------------------------------------------------------------------------- loading
    @classmethod
    def load(
        cls,
        dinov2: str | os.PathLike | Dinov2Model,
        clip: str | os.PathLike | ClipModel,
        aligner: str | os.PathLike | Aligner | None = None,
        *,
        dtype: Any = None,
        preset: str | Dinov2Compute = "default",
        act: str = "gelu",
        **kwargs: Any,
    ) -> SedinoEncoder:
        """From converted checkpoint directories (or loaded models, used as they are). DINOv2 runs with
        the compute `preset` ("default", "throughput"; `dtype` overrides its dtype), CLIP in `dtype`
        (float32 by default). Without `aligner`, a random φ with activation `act` (warned). `kwargs` go
        to the constructor. Raw sources (Hugging Face directories, PyTorch files, Hub ids) are converted
        by `sedino_jax.load_encoder`, which takes the same arguments."""
        if not isinstance(dinov2, Dinov2Model):
            _check_checkpoint(dinov2, "dinov2")
            dinov2 = Dinov2Model.from_checkpoint(dinov2, preset=preset, dtype=dtype)
        if not isinstance(clip, ClipModel):
            _check_checkpoint(clip, "clip")
            clip = ClipModel.from_checkpoint(clip, dtype=jnp.float32 if dtype is None else dtype)
        if aligner is None:
            aligner = random_aligner_for(clip.config.projection_dim, dinov2.config.hidden_size, act)
        elif not isinstance(aligner, Aligner):
            _check_checkpoint(aligner, "aligner")
            aligner = Aligner.from_checkpoint(aligner)
        return cls(dinov2, clip, aligner, **kwargs)

    # -------------------------------------------------------------------------------------------- text
    def tag_features(self, tags: Sequence[str]) -> np.ndarray:
        """Raw CLIP text features of tags (N, P) float32, cached per string (the text tower runs once)."""
        missing = [t for t in dict.fromkeys(tags) if t not in self._text_cache]
        if missing:
            if self.templates is None:
                features = np.asarray(self.clip.encode_text(missing), np.float32)
            else:
                from sedino_jax.towers.prompts import class_text_embeddings

                features = class_text_embeddings(self.clip, missing, self.templates).embeddings[:, 0]
            self._text_cache.update(zip(missing, features, strict=True))
        return np.stack([self._text_cache[t] for t in tags]) if tags else np.zeros((0, self.aligner.text_dim))

    def pad_tags(self, tags_per_image: Sequence[Sequence[str]]) -> tuple[np.ndarray, np.ndarray]:
        """Tags per image -> (text features (B, max_tags, P), mask (B, max_tags)), padded with zeros."""
        batch = len(tags_per_image)
        text = np.zeros((batch, self.max_tags, self.aligner.text_dim), np.float32)
        mask = np.zeros((batch, self.max_tags), bool)
        for b, tags in enumerate(tags_per_image):
            if len(tags) > self.max_tags:
                raise SedinoError(f"{len(tags)} tags {list(tags)} exceed max_tags={self.max_tags}")
            if tags:
                text[b, : len(tags)] = self.tag_features(list(tags))
                mask[b, : len(tags)] = True
        return text, mask

    def extract_tags(self, instructions: Sequence[str]) -> list[list[str]]:
        out = []
        for instruction in instructions:
            tags = extract_tags(instruction, backend=self.tag_backend)
            if len(tags) > self.max_tags:
                warnings.warn(f"{len(tags)} tags in {instruction!r}; keeping the first {self.max_tags}",
                              stacklevel=3)
                tags = tags[: self.max_tags]
            out.append(tags)
        return out

    # ---------------------------------------------------------------------------------------- encoding
    def encode_arrays(self, images: Any, text: Any, tag_mask: Any, threshold: float | None = None
                      ) -> EncoderArrays:
        """The jitted image path on normalised images (B, S, S, 3), text features (B, T, P), mask (B, T)."""
        threshold = self.threshold if threshold is None else threshold
        return self._image_path(self.dinov2.params, self.aligner.params, jnp.asarray(images, jnp.float32),
                                jnp.asarray(text, jnp.float32), jnp.asarray(tag_mask, bool),
                                jnp.float32(threshold))

    def __call__(self, images: Any, instructions: str | Sequence[str], *, threshold: float | None = None
                 ) -> EncoderOutput:
        """images: uint8 (B, H, W, 3) / a list of images / normalised float (B, S, S, 3); instructions: one
        per image, or one string for all."""
        pixels = _as_images(images, self.image_size)
        batch = pixels.shape[0]
        if isinstance(instructions, str):
            instructions = [instructions] * batch
        instructions = list(instructions)
        if len(instructions) != batch:
            raise SedinoError(f"{len(instructions)} instructions for {batch} images: give one per image")
        tags = self.extract_tags(instructions)
        text, mask = self.pad_tags(tags)
        arrays = self.encode_arrays(pixels, text, mask, threshold)
        sel = jax.tree.map(np.asarray, arrays.selection)
        return EncoderOutput(
            features=arrays.features, tags=tags, head=sel.head, similarities=sel.similarities,
            margin=sel.margin, confident=sel.confident, dense_similarity=sel.dense_similarity,
            weights=sel.weights, arrays=arrays,
        )
