"""MJCF written by Python: the small builders both scenes use (the tabletop, `scene.py`, and the LIBERO
suites, `libero_scene.py`): number formatting, render-only geoms, camera axes, quaternions, the hexagonal
bowl.

Geom groups: render-visible geoms are in RENDER_GROUP (the only group the ray caster draws); collision hulls,
invisible, in COLLISION_GROUP.
"""

from __future__ import annotations

import numpy as np

RENDER_GROUP, COLLISION_GROUP = 0, 3


def vec(*xs: float) -> str:
    """Numbers as an MJCF attribute value: "0.1 0 -0.25" (6 significant digits)."""
    return " ".join(f"{x:.6g}" for x in xs)


def look_at(pos: tuple, target: tuple) -> str:
    """MJCF `xyaxes` of a camera at `pos` looking at `target` with world z up."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    x_axis = np.cross(forward, (0.0, 0.0, 1.0))
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(x_axis, forward)
    return vec(*x_axis, *y_axis)


def vis(name: str, kind: str, rgb: tuple, **attrs: str) -> str:
    """A render-only geom: no contacts (contype = conaffinity = 0), in the render group."""
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    return (
        f'<geom name="{name}" type="{kind}" rgba="{vec(*rgb, 1)}" contype="0" conaffinity="0" '
        f'group="{RENDER_GROUP}" {extra}/>'
    )


def bowl(name: str, half: tuple) -> str:
    """A hexagonal bowl: a thin base plate and a ring of six slanted wall boxes around its hull box."""
    r, _, hz = half
    parts = [
        vis(
            f"{name}_base",
            "box",
            (0.2, 0.2, 0.2),
            size=vec(r * 0.6, r * 0.6, 0.004),
            pos=vec(0, 0, -hz + 0.004),
        )
    ]
    for k in range(6):
        angle = np.pi / 6 + k * np.pi / 3
        c, s = np.cos(angle), np.sin(angle)
        # wall k: tangent to the hexagon's apothem r, tilted outwards by 20 degrees
        tilt = np.deg2rad(20)
        quat = quat_mul(axis_angle_quat((0, 0, 1), angle), axis_angle_quat((0, 1, 0), -tilt))
        parts.append(
            vis(
                f"{name}_wall{k}",
                "box",
                (0.2, 0.2, 0.2),
                size=vec(0.004, r * 0.58, hz),
                pos=vec(c * (r - 0.006), s * (r - 0.006), 0),
                quat=vec(*quat),
            )
        )
    return "\n".join(parts)


def axis_angle_quat(axis: tuple, angle: float) -> np.ndarray:
    """(4,) the (w, x, y, z) quaternion of a rotation by `angle` about `axis`."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(4,) the Hamilton product a b of two (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
