"""Pixel-adaptive mask refinement (PAMR, Araslanov & Roth, 2020), the segmentation engine's optional last
step: class maps are smoothed along the image's colour edges."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

PAMR_DILATIONS = (1, 2, 4, 8, 12, 24)
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@functools.partial(jax.jit, static_argnames=("iterations", "dilations"))
def pamr(image: jax.Array, masks: jax.Array, iterations: int = 10,
         dilations: tuple[int, ...] = PAMR_DILATIONS, valid: jax.Array | None = None) -> jax.Array:
    """PAMR of image (K, H, W) and masks (C, H, W) -> refined masks (C, H, W).

    Affinity to each of the 8 neighbours at every dilation d: −|x − x_nb| / (1e-8 + 0.1·σ), σ the standard
    deviation (unbiased) of the 3×3 dilated windows of all dilations together; averaged over channels,
    softmax over all neighbours; then `iterations` times mask <- Σ_nb affinity · mask_nb. Edges replicate.

    `valid` (2,) int: only the top-left (h, w) of a padded canvas is the image. Each pass pads by gathering
    with indices clamped to that part (PAMR's edge replication of the unpadded image), so inside it the
    result equals PAMR of the cropped arrays (outside it is meaningless). None: the whole array.
    """
    height, width = image.shape[-2:]
    pad = max(dilations)
    if valid is None:
        valid = jnp.array([height, width])
    rows = jnp.clip(jnp.arange(height + 2 * pad) - pad, 0, valid[0] - 1)  # (H + 2p,)
    cols = jnp.clip(jnp.arange(width + 2 * pad) - pad, 0, valid[1] - 1)

    def padded(x):  # (..., H, W) -> (..., H + 2p, W + 2p), the valid part's edges replicated
        return jnp.take(jnp.take(x, rows, axis=-2), cols, axis=-1)

    def shift(x, dy, dx):  # of a padded array: the value at (y + dy, x + dx)
        return x[..., pad + dy : pad + dy + height, pad + dx : pad + dx + width]

    taps = [(dy * d, dx * d) for d in dilations for dy, dx in _NEIGHBOURS]
    image = padded(image.astype(jnp.float32))
    center = shift(image, 0, 0)
    # (9·n, K, H, W): every dilation's 3×3 window, its centre once per dilation
    windows = jnp.stack([center] * len(dilations) + [shift(image, dy, dx) for dy, dx in taps])
    std = jnp.std(windows, axis=0, ddof=1)  # (K, H, W)
    diffs = jnp.stack([jnp.abs(center - shift(image, dy, dx)) for dy, dx in taps])  # (8·n, K, H, W)
    affinity = jax.nn.softmax((-diffs / (1e-8 + 0.1 * std)).mean(axis=1), axis=0)  # (8·n, H, W)

    def step(m, _):
        p = padded(m)
        # a running sum over the neighbours: no (8·n, C, H, W) intermediate
        return sum(affinity[k] * shift(p, dy, dx) for k, (dy, dx) in enumerate(taps)), None

    refined, _ = jax.lax.scan(step, masks.astype(jnp.float32), None, length=iterations)
    return refined
