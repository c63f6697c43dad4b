"""The LIBERO categories: the one table where a category's look and physics are written (`CATEGORIES`), and
the MJCF body each category builds into (`object_body`, `fixture_body`), from primitives.

Sizes are approximate real sizes of LIBERO's assets (metres, half extents of the collision box `half`),
colours their dominant colour. Movable objects are free bodies whose collision geom is that box (the plate
stands on the table on four small spheres at its bottom corners: `table_geoms`); fixtures are static bodies
(placed per world by `libero_scene` and the env), with articulated parts on joints: drawers (slide), the
microwave door (hinge), the stove knob (hinge). A fixture's support surfaces (cabinet top, drawer floors,
stove top, rack shelf, microwave floor) are invisible collision boxes, its handles, knob and door the geoms
the finger pads touch; everything else is visual.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sedino_jax.sim import scene
from sedino_jax.sim.mjcf import COLLISION_GROUP, RENDER_GROUP, bowl, vec, vis

DRAWER_TRAVEL = 0.16
DOOR_RANGE = 2.1  # rad
KNOB_RANGE = 2.1  # rad


@dataclasses.dataclass(frozen=True)
class Category:
    """One category of LIBERO object or fixture. `shape` picks the builder; `half` is the collision box of
    a movable object (or a fixture's footprint); `facing` is the BDDL yaw at which our model faces the robot
    (LIBERO's assets face different ways at yaw 0)."""

    shape: str
    half: tuple
    rgb: tuple
    mass: float = 0.1
    facing: float = 0.0
    fixture: bool = False


WOOD, DARK_WOOD, WHITE = (0.60, 0.42, 0.25), (0.40, 0.26, 0.14), (0.90, 0.90, 0.88)
CATEGORIES: dict[str, Category] = {
    # ---- objects
    "akita_black_bowl": Category("bowl", (0.04, 0.04, 0.025), (0.12, 0.12, 0.13)),
    "plate": Category("plate", (0.08, 0.08, 0.008), (0.93, 0.93, 0.92), 0.2),
    "glazed_rim_porcelain_ramekin": Category("bowl", (0.035, 0.035, 0.02), (0.85, 0.80, 0.70)),
    "cookies": Category("box", (0.06, 0.035, 0.02), (0.85, 0.65, 0.30)),
    "cream_cheese": Category("box", (0.035, 0.025, 0.014), (0.80, 0.85, 0.95)),
    "butter": Category("box", (0.04, 0.022, 0.014), (0.95, 0.85, 0.40)),
    "chocolate_pudding": Category("box", (0.03, 0.025, 0.015), (0.45, 0.28, 0.15)),
    "alphabet_soup": Category("can", (0.03, 0.03, 0.045), (0.85, 0.20, 0.15)),
    "tomato_sauce": Category("can", (0.03, 0.03, 0.04), (0.80, 0.10, 0.10)),
    "ketchup": Category("bottle", (0.03, 0.02, 0.06), (0.75, 0.05, 0.05)),
    "bbq_sauce": Category("bottle", (0.03, 0.02, 0.06), (0.35, 0.15, 0.08)),
    "salad_dressing": Category("bottle", (0.025, 0.025, 0.065), (0.90, 0.85, 0.60)),
    "milk": Category("box", (0.03, 0.03, 0.06), (0.95, 0.95, 0.95)),
    "orange_juice": Category("box", (0.03, 0.03, 0.06), (0.98, 0.60, 0.10)),
    "wine_bottle": Category("bottle", (0.032, 0.032, 0.1), (0.10, 0.30, 0.12), 0.3),
    "moka_pot": Category("can", (0.035, 0.035, 0.06), (0.70, 0.70, 0.72), 0.3),
    "white_yellow_mug": Category("mug", (0.035, 0.035, 0.04), (0.95, 0.88, 0.45)),
    "porcelain_mug": Category("mug", (0.035, 0.035, 0.04), (0.95, 0.95, 0.95)),
    "red_coffee_mug": Category("mug", (0.035, 0.035, 0.04), (0.80, 0.12, 0.12)),
    "black_book": Category("box", (0.015, 0.06, 0.07), (0.10, 0.10, 0.10)),
    "chefmate_8_frypan": Category("pan", (0.09, 0.09, 0.02), (0.15, 0.15, 0.16), 0.4),
    "basket": Category("basket", (0.09, 0.12, 0.005), (0.70, 0.55, 0.35), 0.5),
    # ---- fixtures
    "wooden_cabinet": Category("cabinet", (0.1, 0.14, 0.11), WOOD, facing=np.pi, fixture=True),
    "white_cabinet": Category("cabinet", (0.1, 0.14, 0.11), WHITE, facing=0.0, fixture=True),
    "flat_stove": Category("stove", (0.1, 0.1, 0.015), (0.25, 0.25, 0.27), fixture=True),
    "wine_rack": Category("rack", (0.07, 0.07, 0.04), DARK_WOOD, facing=np.pi, fixture=True),
    "microwave": Category("microwave", (0.12, 0.16, 0.1), (0.85, 0.85, 0.85), fixture=True),
    "desk_caddy": Category("caddy", (0.08, 0.1, 0.03), (0.55, 0.40, 0.25), facing=np.pi, fixture=True),
}
GENERIC_OBJECT = Category("box", (0.03, 0.03, 0.03), (0.6, 0.6, 0.6))  # categories outside the table
GENERIC_FIXTURE = Category("box", (0.08, 0.08, 0.05), (0.5, 0.45, 0.4), fixture=True)


def category(name: str, fixture: bool) -> Category:
    return CATEGORIES.get(name, GENERIC_FIXTURE if fixture else GENERIC_OBJECT)


CABINET_DRAWERS = ("top", "middle", "bottom")


def cabinet_dims(cat: Category) -> tuple[float, float, float, float]:
    """A cabinet's half extents (x, y, z) and the height of each of its CABINET_DRAWERS."""
    hx, hy, hz = cat.half
    drawer_h = 2 * hz / 3
    return hx, hy, hz, drawer_h



# ---------------------------------------------------------------- MJCF builders
def _box(name, half, rgb, pos=(0, 0, 0), **kw) -> str:
    return vis(name, "box", rgb, size=vec(*half), pos=vec(*pos), **kw)


def _support(name, half, pos) -> str:
    """An invisible collision box objects rest on (its pairs are in the contact list)."""
    return (
        f'<geom name="{name}" type="box" size="{vec(*half)}" pos="{vec(*pos)}" contype="0" conaffinity="0" '
        f'group="{COLLISION_GROUP}" rgba="1 1 1 0"/>'
    )


def _object_visual(name: str, cat: Category) -> str:
    hx, hy, hz = cat.half
    rgb = cat.rgb
    if cat.shape == "bowl":
        return bowl(name, cat.half).replace('rgba="0.2 0.2 0.2 1"', f'rgba="{vec(*rgb, 1)}"')
    if cat.shape == "plate":
        return "\n".join(
            [
                vis(f"{name}_geom", "ellipsoid", rgb, size=vec(hx + 0.01, hy + 0.01, hz)),
                vis(
                    f"{name}_rim",
                    "ellipsoid",
                    tuple(c * 0.9 for c in rgb),
                    size=vec(hx * 0.6, hy * 0.6, hz + 0.001),
                ),
            ]
        )
    if cat.shape == "can":
        r = min(hx, hy)
        return "\n".join(
            [
                vis(f"{name}_body", "capsule", rgb, size=vec(r, max(hz - r, 0.002))),
                _box(f"{name}_lid", (r * 0.7, r * 0.7, 0.003), (0.75, 0.75, 0.75), (0, 0, hz - 0.003)),
            ]
        )
    if cat.shape == "bottle":
        r = min(hx, hy)
        return "\n".join(
            [
                vis(
                    f"{name}_body",
                    "capsule",
                    rgb,
                    size=vec(r, max(hz * 0.55 - r, 0.002)),
                    pos=vec(0, 0, -hz * 0.3),
                ),
                vis(f"{name}_neck", "capsule", rgb, size=vec(r * 0.4, hz * 0.35), pos=vec(0, 0, hz * 0.55)),
            ]
        )
    if cat.shape == "mug":
        r = min(hx, hy)
        return "\n".join(
            [
                vis(
                    f"{name}_body",
                    "capsule",
                    rgb,
                    size=vec(r, max(hz - r * 0.6, 0.002)),
                    pos=vec(0, 0, r * 0.1),
                ),
                _box(f"{name}_handle", (0.012, 0.005, hz * 0.6), rgb, (r + 0.008, 0, 0)),
            ]
        )
    if cat.shape == "pan":
        return "\n".join(
            [
                vis(f"{name}_body", "ellipsoid", rgb, size=vec(hx, hy, hz)),
                _box(f"{name}_handle", (0.07, 0.012, 0.008), (0.1, 0.1, 0.1), (hx + 0.06, 0, hz * 0.5)),
            ]
        )
    if cat.shape == "basket":
        ix, iy = hx, hy
        h, t = 0.03, 0.006
        wicker = rgb
        return "\n".join(
            [
                _box(f"{name}_floor", (ix, iy, 0.004), tuple(c * 0.85 for c in rgb), (0, 0, 0)),
                _box(f"{name}_wall_px", (t, iy + t, h), wicker, (ix + t, 0, h)),
                _box(f"{name}_wall_nx", (t, iy + t, h), wicker, (-ix - t, 0, h)),
                _box(f"{name}_wall_py", (ix, t, h), wicker, (0, iy + t, h)),
                _box(f"{name}_wall_ny", (ix, t, h), wicker, (0, -iy - t, h)),
            ]
        )
    return _box(f"{name}_visual", cat.half, rgb)  # box, and categories outside the table


FOOT_RADIUS = 0.004  # m


def _has_feet(cat: Category) -> bool:
    """Thin, wide objects (the plate) stand on four small spheres rather than on their box: the plane-box
    contact (MJX's and MuJoCo's) keeps only the corners within 1 mm of the deepest, so a box this flat that is
    pushed down at a slight tilt rests on one corner and stays a centimetre deep in the table."""
    return min(cat.half[0], cat.half[1]) > 4 * cat.half[2]


def table_geoms(name: str, cat: Category) -> list[str]:
    """The geoms of an object that touch the table plane: its box, or its feet."""
    return [f"{name}_foot{k}" for k in range(4)] if _has_feet(cat) else [f"{name}_hull"]


def object_body(name: str, cat: Category) -> str:
    hx, hy, hz = cat.half
    geoms = [
        f'<geom name="{name}_hull" type="box" size="{vec(hx, hy, hz)}" mass="{cat.mass}" contype="0" '
        f'conaffinity="0" group="{COLLISION_GROUP}" rgba="1 1 1 0"/>'
    ]
    if _has_feet(cat):  # at the box's bottom corners, so the object stands as high as its box would
        r = FOOT_RADIUS
        corners = [(sx * (hx - r), sy * (hy - r), -hz + r) for sx in (-1, 1) for sy in (-1, 1)]
        geoms += [
            f'<geom name="{foot}" type="sphere" size="{r}" pos="{vec(*xyz)}" mass="0" contype="0" '
            f'conaffinity="0" group="{COLLISION_GROUP}" rgba="1 1 1 0"/>'
            for foot, xyz in zip(table_geoms(name, cat), corners, strict=True)
        ]
    return (
        f'<body name="{name}" pos="0 0 {hz}"><freejoint name="{name}_joint"/>{"".join(geoms)}\n'
        f"{_object_visual(name, cat)}</body>"
    )


def _handle(name: str, x: float, z: float) -> str:
    """A vertical bar standing off a front face (at -x), gripped between the fingers."""
    return "\n".join(
        [
            f'<geom name="{name}" type="box" size="0.008 0.008 0.02" pos="{vec(x - 0.025, 0, z)}" '
            f'rgba="{vec(*scene.COLOURS["grey"], 1)}" contype="0" conaffinity="0" '
            f'group="{RENDER_GROUP}"/>',
            _box(f"{name}_arm", (0.012, 0.005, 0.005), scene.COLOURS["grey"], (x - 0.008, 0, z + 0.015)),
        ]
    )


def _cabinet_parts(name: str, cat: Category) -> list[str]:
    """The carcass (top, sides, back) and CABINET_DRAWERS on slide joints, each with a handle."""
    rgb, t = cat.rgb, 0.008
    hx, hy, hz, dh = cabinet_dims(cat)
    dark = tuple(c * 0.7 for c in rgb)
    parts = [
        _box(f"{name}_top", (hx, hy, t), rgb, (0, 0, 2 * hz - t)),
        _support(f"{name}_top_support", (hx, hy, 0.005), (0, 0, 2 * hz - 0.005)),
        _box(f"{name}_left", (hx, t, hz), rgb, (0, hy - t, hz)),
        _box(f"{name}_right", (hx, t, hz), rgb, (0, -hy + t, hz)),
        _box(f"{name}_back", (t, hy, hz), rgb, (hx - t, 0, hz)),
    ]
    for k, level in enumerate(CABINET_DRAWERS):
        zc = 2 * hz - (k + 0.5) * dh
        parts += [
            f'<body name="{name}_drawer_{level}" pos="0 0 {zc:.5f}">',
            f'<joint name="{name}_drawer_{level}_slide" type="slide" axis="-1 0 0" '
            f'range="0 {DRAWER_TRAVEL}" damping="4" armature="0.05"/>',
            '<inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>',
            _box(f"{name}_drawer_{level}_front", (t, hy - 2 * t, dh / 2 - 0.004), dark, (-hx + t, 0, 0)),
            _box(
                f"{name}_drawer_{level}_floor",
                (hx - 2 * t, hy - 2 * t, 0.004),
                rgb,
                (0, 0, -dh / 2 + 0.008),
            ),
            _support(
                f"{name}_drawer_{level}_support", (hx - 2 * t, hy - 2 * t, 0.006), (0, 0, -dh / 2 + 0.006)
            ),
            _box(
                f"{name}_drawer_{level}_side_l",
                (hx - 2 * t, 0.004, 0.02),
                rgb,
                (0, hy - 2 * t, -dh / 2 + 0.02),
            ),
            _box(
                f"{name}_drawer_{level}_side_r",
                (hx - 2 * t, 0.004, 0.02),
                rgb,
                (0, -hy + 2 * t, -dh / 2 + 0.02),
            ),
            _handle(f"{name}_drawer_{level}_handle", -hx, 0.0),
            "</body>",
        ]
    return parts


def _stove_parts(name: str, cat: Category) -> list[str]:
    """A block with a burner on top and a knob on a hinge at its front corner."""
    rgb = cat.rgb
    hx, hy, hz = cat.half
    return [
        _box(f"{name}_base", (hx, hy, hz), rgb, (0, 0, hz)),
        _support(f"{name}_top_support", (hx, hy, 0.005), (0, 0, 2 * hz - 0.005)),
        vis(
            f"{name}_burner",
            "ellipsoid",
            (0.08, 0.08, 0.08),
            size=vec(0.055, 0.055, 0.003),
            pos=vec(0, 0.02, 2 * hz),
        ),
        f'<body name="{name}_knob" pos="{vec(-hx + 0.03, -hy + 0.025, 2 * hz + 0.012)}">',
        f'<joint name="{name}_knob_hinge" type="hinge" axis="0 0 1" range="0 {KNOB_RANGE}" '
        'damping="0.05" armature="0.002" frictionloss="0.02"/>',
        '<inertial pos="0 0 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>',
        f'<geom name="{name}_knob_grip" type="box" size="0.006 0.016 0.012" rgba="0.9 0.1 0.1 1" '
        f'contype="0" conaffinity="0" group="{RENDER_GROUP}"/>',
        "</body>",
    ]


def _rack_parts(name: str, cat: Category) -> list[str]:
    """A shelf on four legs."""
    rgb = cat.rgb
    hx, hy, hz = cat.half
    parts = [
        _box(f"{name}_shelf", (hx, hy, 0.006), rgb, (0, 0, 2 * hz - 0.006)),
        _support(f"{name}_shelf_support", (hx, hy, 0.006), (0, 0, 2 * hz - 0.006)),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _box(
                    f"{name}_leg_{sx}{sy}",
                    (0.006, 0.006, hz),
                    rgb,
                    (sx * (hx - 0.006), sy * (hy - 0.006), hz),
                )
            )
    return parts


def _microwave_parts(name: str, cat: Category) -> list[str]:
    """An open box with a control panel and a door on a hinge."""
    rgb = cat.rgb
    hx, hy, hz = cat.half
    return [
        _box(f"{name}_floor", (hx, hy, 0.01), rgb, (0, 0, 0.01)),
        _support(f"{name}_floor_support", (hx, hy, 0.01), (0, 0, 0.01)),
        _box(f"{name}_roof", (hx, hy, 0.01), rgb, (0, 0, 2 * hz - 0.01)),
        _box(f"{name}_back", (0.01, hy, hz), rgb, (hx - 0.01, 0, hz)),
        _box(f"{name}_left", (hx, 0.01, hz), rgb, (0, hy - 0.01, hz)),
        _box(f"{name}_panel", (hx, 0.03, hz), (0.2, 0.2, 0.22), (0, -hy + 0.03, hz)),
        # the door hinges on its -y edge (the robot's right), opening towards the robot
        f'<body name="{name}_door" pos="{vec(-hx - 0.008, -hy, hz)}">',
        f'<joint name="{name}_door_hinge" type="hinge" axis="0 0 1" range="0 {DOOR_RANGE}" damping="0.3" '
        'armature="0.01"/>',
        '<inertial pos="0 0.12 0" mass="0.3" diaginertia="0.002 0.002 0.002"/>',
        f'<geom name="{name}_door_panel" type="box" size="{vec(0.008, hy - 0.03, hz - 0.01)}" '
        f'pos="{vec(0, hy - 0.03, 0)}" rgba="0.15 0.15 0.18 1" contype="0" conaffinity="0" '
        f'group="{RENDER_GROUP}"/>',
        "</body>",
    ]


def _caddy_parts(name: str, cat: Category) -> list[str]:
    """A floor, four walls and two crossed dividers (four compartments)."""
    rgb, t = cat.rgb, 0.008
    hx, hy, hz = cat.half
    parts = [_box(f"{name}_floor", (hx, hy, 0.004), rgb, (0, 0, 0.004))]
    for k, (size, pos) in enumerate(
        [
            ((t / 2, hy, hz), (hx, 0, hz)),
            ((t / 2, hy, hz), (-hx, 0, hz)),
            ((hx, t / 2, hz), (0, hy, hz)),
            ((hx, t / 2, hz), (0, -hy, hz)),
            ((t / 2, hy, hz * 0.8), (0, 0, hz * 0.8)),
            ((hx, t / 2, hz * 0.8), (0, 0, hz * 0.8)),
        ]
    ):
        parts.append(_box(f"{name}_wall{k}", size, rgb, pos))
    return parts


def _block_parts(name: str, cat: Category) -> list[str]:
    """A generic fixture: a block."""
    hx, hy, hz = cat.half
    return [_box(f"{name}_block", (hx, hy, hz), cat.rgb, (0, 0, hz))]


_FIXTURE_PARTS = {"cabinet": _cabinet_parts, "stove": _stove_parts, "rack": _rack_parts,
                  "microwave": _microwave_parts, "caddy": _caddy_parts}


def fixture_body(name: str, cat: Category) -> str:
    """A fixture facing -x (the robot) in its own frame; placed per world by body_pos / body_quat."""
    parts = _FIXTURE_PARTS.get(cat.shape, _block_parts)(name, cat)
    return f'<body name="{name}" pos="0 0 0">' + "\n".join(parts) + "</body>"
