"""`--finetune-blocks K`: the "dino" / "sedino" encoders with their last K DINOv2 blocks (and the final norm,
and φ for "sedino") trained with the head at their own learning rate, instead of frozen cached features.

DINOv2's blocks are stacked on a leading layer axis (`towers.dinov2.Dinov2`: params["blocks"] leaves are
(L, ...)). `split_blocks(params, K)` cuts them into

    frozen    = everything but the final norm, with blocks[:L - K]   (patch/position embeddings, tokens)
    trainable = {"blocks": blocks[L - K:], "norm": the final LayerNorm}

and `merge_blocks` concatenates them back. The trainable part (plus {"aligner": φ} for "sedino") is the
encoder's params (params["encoder"]: what the optimizer updates, at `encoder_lr`, and what the policy
checkpoint stores); the frozen part stays with the towers, read from the DINOv2 checkpoint the policy
records, and reaches the jitted programs as arguments (closed-over arrays are hoisted, not embedded).
The tokens are those of `features.Towers.features` (preprocessing, the tower, SeDINO's head selection,
pooling to grid x grid), so a policy fine-tuned for zero steps gives the frozen encoder's tokens. SeDINO
selects one head per tag by an argmax, through which φ gets no gradient: fine-tuning keeps that forward
value and passes gradients through a softmax over the heads instead (`straight_through_selection`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from sedino_jax.errors import SedinoError


def num_blocks(dinov2_params: dict) -> int:
    return int(jax.tree.leaves(dinov2_params["blocks"])[0].shape[0])


def split_blocks(dinov2_params: dict, k: int) -> tuple[dict, dict]:
    """DINOv2 params -> (frozen, trainable): the last `k` blocks and the final norm are trainable."""
    n = num_blocks(dinov2_params)
    if not 1 <= k <= n:
        raise SedinoError(f"--finetune-blocks must be in 1..{n} (the tower's blocks), got {k}")
    blocks = dinov2_params["blocks"]
    frozen = {key: v for key, v in dinov2_params.items() if key not in ("blocks", "norm")}
    frozen["blocks"] = jax.tree.map(lambda a: a[: n - k], blocks)  # (L - K, ...)
    trainable = {"blocks": jax.tree.map(lambda a: a[n - k :], blocks), "norm": dinov2_params["norm"]}
    return frozen, trainable


def merge_blocks(frozen: dict, trainable: dict) -> dict:
    """The inverse of `split_blocks`: full DINOv2 params, blocks (L, ...) = frozen's then trainable's."""
    out = {key: v for key, v in frozen.items() if key != "blocks"}
    out["blocks"] = jax.tree.map(
        lambda f, t: jnp.concatenate([f.astype(t.dtype), t]), frozen["blocks"], trainable["blocks"]
    )
    out["norm"] = trainable["norm"]
    return out


SOFT_TEMPERATURE = 0.05  # of the head-similarity softmax whose gradient reaches φ (cosines in [-1, 1])


def straight_through_selection(
    patch_tokens: jax.Array, cls_logits: jax.Array, tags: jax.Array, tag_mask: jax.Array, *,
    threshold: float = 0.0, mode: str = "embedding",
) -> jax.Array:
    """SeDINO's merge ṽ (B, h, w, D) with a gradient for φ: the forward value is `heads.select_heads`'
    (hard argmax over heads) exactly; the backward pass is that of soft weights, per tag the heads'
    attention maps averaged under softmax(similarities / SOFT_TEMPERATURE), whose forward value cancels
    (w_hard + w_soft - stop_gradient(w_soft)). Without it the argmax gives φ no gradient at all."""
    from sedino_jax.encoder.heads import head_similarities, select_heads

    b, h, w, d = patch_tokens.shape
    _, selection = select_heads(patch_tokens, cls_logits, tags, tag_mask, threshold=threshold, mode=mode)
    hard = jax.lax.stop_gradient(selection.weights.reshape(b, -1, h * w).sum(1))  # (B, P)
    patches = patch_tokens.reshape(b, h * w, d).astype(jnp.float32)
    tags = jnp.where(tag_mask[..., None], tags, 1.0)  # padding tags: no 0/0 cosine (NaN gradients)
    sims = jax.vmap(lambda p, lg, ts: jax.vmap(lambda t: head_similarities(p, lg, t, mode))(ts))(
        patches, cls_logits, tags
    )  # (B, T, H)
    attention = jax.nn.softmax(cls_logits.astype(jnp.float32), -1)  # (B, H, P)
    mix = jax.nn.softmax(sims / SOFT_TEMPERATURE, -1)  # (B, T, H)
    soft = (h * w) * jnp.einsum("bth,bhp->btp", mix, attention)  # (B, T, P), as the hard weights' scale
    soft = (soft * tag_mask[..., None]).sum(1)  # (B, P)
    total = hard + (soft - jax.lax.stop_gradient(soft))
    return (patches * total[..., None]).astype(patch_tokens.dtype).reshape(b, h, w, d)


def finetune_blocks(config: Any) -> int:
    """K of a (Policy or PolicyTrain) config: encoder_options["finetune_blocks"] (0 when absent)."""
    options = getattr(config, "encoder_options", None) or {}
    return int(options.get("finetune_blocks", 0) or 0)


@functools.lru_cache(maxsize=2)  # the registry builds an encoder per question; the towers load once
def _load_towers(name, clip, dinov2, aligner, tower_size, grid, max_tags) -> Any:
    from sedino_jax.policies.features import load_towers

    return load_towers(
        name, clip=clip, dinov2=dinov2, aligner=aligner, tower_size=tower_size, grid=grid, max_tags=max_tags
    )


class FinetunedTowers:
    """ "dino" / "sedino" with K > 0 trainable blocks, in `policies.encoders` (built there when
    encoder_options["finetune_blocks"] > 0). The towers come from the config's checkpoint paths (dinov2, clip,
    aligner) on first use, or from `attach(towers)`. tokens (B, grid * grid, D)."""

    trainable, privileged, frozen = True, False, False

    def __init__(self, name: str, config: Any = None):
        if name not in ("dino", "sedino"):
            raise SedinoError(f"--finetune-blocks applies to the dino and sedino encoders, not {name!r}")
        self.name, self.config, self.k = name, config, finetune_blocks(config)
        self._towers = None
        self._frozen: dict | None = None

    # ---------------------------------------------------------------------------------- the towers
    def attach(self, towers: Any) -> FinetunedTowers:
        """Use these `features.Towers` (of this encoder, with DINOv2) instead of loading them."""
        if towers.encoder != self.name or towers.dinov2 is None:
            raise SedinoError(f"fine-tuning {self.name!r} needs {self.name!r} towers, got {towers.encoder!r}")
        self._towers, self._frozen = towers, None
        return self

    @property
    def towers(self) -> Any:
        if self._towers is None:
            c = self.config
            if c is None or getattr(c, "dinov2", None) is None or getattr(c, "clip", None) is None:
                raise SedinoError(f"fine-tuning {self.name!r} needs --dinov2 CKPT and --clip CKPT")
            self._towers = _load_towers(
                self.name,
                str(c.clip),
                str(c.dinov2),
                getattr(c, "aligner", None),
                int(getattr(c, "tower_size", 224)),
                int(getattr(c, "grid", 4)),
                int(getattr(c, "max_tags", 8)),
            )
        return self._towers

    @property
    def frozen_params(self) -> dict:
        if self._frozen is None:
            with jax.ensure_compile_time_eval():  # concrete arrays even when first read under a trace
                self._frozen = split_blocks(self.towers.dinov2.params, self.k)[0]
        return self._frozen

    # ---------------------------------------------------------------------------------- the seam
    def cameras(self, config: Any) -> tuple[str, ...]:
        return (getattr(config, "camera", "agentview"),)

    def token_shape(self, config: Any) -> tuple[int, int]:
        return self.towers.grid**2, self.towers.dim

    def init(self, rng: jax.Array, config: Any) -> dict:
        """The pretrained values of the trainable part (not a random init): the last K blocks, the final
        norm, φ for "sedino"."""
        params = {"dinov2": split_blocks(self.towers.dinov2.params, self.k)[1]}
        if self.name == "sedino":
            params["aligner"] = self.towers.aligner.params
        return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)

    def tower_params(self, params: dict) -> dict:
        """The full tower params `features.Towers.features` reads, from the trainable part."""
        out = {"dinov2": merge_blocks(self.frozen_params, params["dinov2"])}
        if self.name == "sedino":
            out["aligner"] = params["aligner"]
        return out

    def apply(self, params: dict, obs: dict, train: bool, rng: jax.Array | None) -> jax.Array:
        from sedino_jax.policies.cnn import parse_augment, random_shift

        camera = self.cameras(self.config)[0]
        frames = obs.get("images", {}).get(camera)
        if frames is None:
            raise SedinoError(f"the fine-tuned {self.name!r} encoder needs the {camera!r} camera's images")
        rows = obs.get("rows")
        if rows is None:
            if self.name == "sedino":
                raise SedinoError("the fine-tuned 'sedino' encoder needs the instruction rows (obs['rows'])")
            rows = jnp.zeros((frames.shape[0], self.towers.instruction_size), jnp.float32)
        pad = parse_augment((getattr(self.config, "encoder_options", None) or {}).get("augment"))
        if train and pad and rng is not None:
            frames = random_shift(jax.random.fold_in(rng, 2), frames, pad)
        towers = self.towers
        if self.name == "dino":
            return towers.features(self.tower_params(params), frames, rows)
        # sedino: Towers.features' path, with the straight-through selection so that φ trains
        from sedino_jax.encoder.aligner import apply_aligner
        from sedino_jax.encoder.heads import cls_patch_logits
        from sedino_jax.policies.features import pool_grid

        dinov2 = merge_blocks(self.frozen_params, params["dinov2"])
        out = towers.dinov2.module.apply({"params": dinov2}, towers.preprocess(frames))
        _, tags, mask = towers.unpack(rows)
        logits = cls_patch_logits(out.attn_logits, towers.dinov2.config.num_register_tokens)
        phi = apply_aligner(params["aligner"], tags, towers.aligner.config)  # (B, T, D)
        merged = straight_through_selection(
            out.patch_tokens, logits, phi, mask, threshold=towers.threshold, mode=towers.mode
        )
        return pool_grid(merged.astype(jnp.float32), towers.grid)
