"""Model variant names, decoded once for every tower: "B/14", "ViT-B/16", "L/14-336".

A name is `[ViT-]SIZE[/PATCH][-RESOLUTION]`. Each family says which sizes and patches it has
(`Dinov2Config.from_variant`, `ClipConfig.from_variant`); this module only reads the name.
"""

from __future__ import annotations

import re
from collections.abc import Collection
from typing import NamedTuple

from sedino_jax.errors import SedinoError

_PATTERN = re.compile(r"^(?:vit-)?(?P<size>[A-Za-z]+)(?:/(?P<patch>\d+))?(?:-(?P<resolution>\d+))?$",
                      re.IGNORECASE)


class Variant(NamedTuple):
    size: str  # "S", "B", "L", "g", ... as the family spells it
    patch: int | None  # None when the name gives none
    resolution: int | None  # the "-336" of "L/14-336"; None when the name gives none


def decode_variant(
    name: str,
    *,
    family: str,
    sizes: Collection[str],
    patches: Collection[int] | None = None,
    resolutions: bool = False,
    examples: str = "",
) -> Variant:
    """Split a variant name into (size, patch, resolution) and check them against a family's models.

    `sizes` are matched case-insensitively but returned as the family spells them ("G/14" -> "g" for
    DINOv2's g/14); `patches` limits the patch sizes (None: any); a resolution is accepted only where
    `resolutions` is true. A name that does not fit is a SedinoError naming `examples`.
    """
    match = _PATTERN.match(name.strip()) if isinstance(name, str) else None
    by_lower = {s.lower(): s for s in sizes}
    size = by_lower.get(match["size"].lower()) if match else None
    patch = int(match["patch"]) if match and match["patch"] else None
    resolution = int(match["resolution"]) if match and match["resolution"] else None
    if (
        size is None
        or (patches is not None and patch is not None and patch not in patches)
        or (resolution is not None and not resolutions)
    ):
        expected = examples or ", ".join(f"{s}/{p}" for s in sizes for p in (patches or ("P",)))
        raise SedinoError(f"unknown {family} variant {name!r}; expected one of {expected}")
    return Variant(size, patch, resolution)
