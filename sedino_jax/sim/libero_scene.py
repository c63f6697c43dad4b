"""LIBERO scenes in MJX: one model per suite holding every object and fixture instance its tasks use, built
from primitives by the category table (`libero_categories.CATEGORIES`, with each category's MJCF body); per
task, the instances it does not use are parked far from the table (behind every camera), and the used ones
are placed per world from the BDDL regions (the named regions of each fixture: `sub_regions`).

Fixtures are static bodies moved per world (their body_pos / body_quat are per-world model fields), with
articulated parts on joints: drawers (slide), the microwave door (hinge), the stove knob (hinge), listed by
`fixture_joints`. Collisions come only from explicit pairs, as in scene.py: each movable object against
the table plane, the finger pads and the support surfaces of the suite's fixtures (cabinet top, drawer
floors, stove top, rack shelf, microwave floor), and against the objects some task stacks it on at reset;
the finger pads against handles, the knob and the door. Everything else is visual, and a goal is judged
geometrically (goals.py).

LIBERO's region coordinates are on the table with the robot's base at x = -0.66 (table and kitchen scenes),
-0.51 (living room), -0.55 (study) or -0.6 (floor); our robot stands at x = -0.5, so regions are shifted by
`ROBOT_SHIFT` to keep LIBERO's robot-to-object distances.
"""

from __future__ import annotations

import dataclasses
import functools

from sedino_jax.sim import bddl, libero, scene
from sedino_jax.sim.libero_categories import (
    CABINET_DRAWERS,
    cabinet_dims,
    category,
    fixture_body,
    object_body,
    table_geoms,
)
from sedino_jax.sim.mjcf import vec

# x shift (m) from LIBERO's region frame to ours, by the file's problem class
ROBOT_SHIFT = {
    "LIBERO_Tabletop_Manipulation": 0.16,
    "LIBERO_Kitchen_Tabletop_Manipulation": 0.16,
    "LIBERO_Living_Room_Tabletop_Manipulation": 0.01,
    "LIBERO_Study_Tabletop_Manipulation": 0.05,
    "LIBERO_Floor_Manipulation": 0.10,
}
TABLE_CATEGORIES = ("table", "kitchen_table", "living_room_table", "study_table", "floor", "coffee_table")
PARK_X = 8.0  # absent instances stand in a row from here, behind the cameras (which look towards -x)


# ---------------------------------------------------------------- regions of fixtures and objects
@dataclasses.dataclass(frozen=True)
class SubRegion:
    """A box in the frame of `body` (a part of the instance, "" for its root): centre and half extents.
    `support`: the box's bottom is a surface objects rest on (On); `joint`: the articulated joint it opens."""

    body: str
    centre: tuple
    half: tuple
    joint: str = ""



def sub_regions(instance: str, cat_name: str) -> dict[str, SubRegion]:
    """The named regions of an instance, keyed by LIBERO's full region name (INSTANCE_LOCAL)."""
    cat = category(cat_name, True)
    out = {}
    if cat.shape == "cabinet":
        hx, hy, hz, dh = cabinet_dims(cat)
        for level in CABINET_DRAWERS:
            out[f"{instance}_{level}_region"] = SubRegion(
                f"{instance}_drawer_{level}",
                (0.0, 0.0, -dh / 2 + 0.012 + 0.03),
                (hx - 0.02, hy - 0.03, 0.03),
                f"{instance}_drawer_{level}_slide",
            )
        out[f"{instance}_top_side"] = SubRegion("", (0.0, 0.0, 2 * hz), (hx - 0.01, hy - 0.01, 0.0))
    elif cat.shape == "stove":
        out[f"{instance}_cook_region"] = SubRegion("", (0.0, 0.02, 2 * cat.half[2]), (0.06, 0.06, 0.0))
    elif cat.shape == "rack":
        out[f"{instance}_top_region"] = SubRegion("", (0.0, 0.0, 2 * cat.half[2]), (0.05, 0.05, 0.0))
    elif cat.shape == "basket":
        hx, hy, _ = cat.half
        out[f"{instance}_contain_region"] = SubRegion("", (0.0, 0.0, 0.05), (hx - 0.01, hy - 0.01, 0.06))
    elif cat.shape == "microwave":
        hx, hy, hz = cat.half
        out[f"{instance}_heating_region"] = SubRegion("", (0.0, 0.02, hz), (hx - 0.03, hy - 0.06, hz - 0.02))
    elif cat.shape == "caddy":
        hx, hy, hz = cat.half
        q = (hx / 2 - 0.005, hy / 2 - 0.005, hz + 0.04)
        for local, (cx, cy) in {
            "front": (-hx / 2, 0),
            "back": (hx / 2, 0),
            "left": (0, hy / 2),
            "right": (0, -hy / 2),
        }.items():
            out[f"{instance}_{local}_contain_region"] = SubRegion("", (cx, cy, hz), q)
    return out


def fixture_joints(instance: str, cat_name: str) -> tuple[str, ...]:
    """The instance's articulated joints (Open/Close/TurnOn act on them)."""
    shape = category(cat_name, True).shape
    if shape == "cabinet":
        return tuple(f"{instance}_drawer_{level}_slide" for level in CABINET_DRAWERS)
    if shape == "microwave":
        return (f"{instance}_door_hinge",)
    if shape == "stove":
        return (f"{instance}_knob_hinge",)
    return ()


def joint_grip(joint: str) -> str:
    """The geom of an articulated joint that the fingers hold or push (grip_geoms names them all)."""
    grips = (("_slide", "_handle"), ("_knob_hinge", "_knob_grip"), ("_door_hinge", "_door_panel"))
    for suffix, grip in grips:
        if joint.endswith(suffix):
            return joint[: -len(suffix)] + grip
    raise ValueError(f"no grip geom for joint {joint!r}")


# ---------------------------------------------------------------- the suite's instances
@dataclasses.dataclass(frozen=True)
class SuiteScene:
    suite: str
    objects: tuple[tuple[str, str], ...]  # (instance, category) of the movable objects
    fixtures: tuple[tuple[str, str], ...]  # (instance, category) of the fixtures (tables excluded)
    stacks: tuple[tuple[str, str], ...]  # (object, object below) pairs that some task stacks at reset
    xml: str


def _instances(tasks: tuple[bddl.Task, ...]):
    objects: dict[str, str] = {}
    fixtures: dict[str, str] = {}
    for t in tasks:
        for name, cat in t.objects.items():
            objects.setdefault(name, cat)
        for name, cat in t.fixtures.items():
            if cat not in TABLE_CATEGORIES:
                fixtures.setdefault(name, cat)
    stacks = set()
    for t in tasks:
        for p in t.init:
            if p.name == "on" and p.args[0] in t.objects and p.args[1] in t.objects:
                stacks.add((p.args[0], p.args[1]))
    return tuple(objects.items()), tuple(fixtures.items()), tuple(sorted(stacks))


def region_support(region: str, fixtures) -> str | None:
    """The collision geom an object rests on in a fixture's region (None: the region has no surface)."""
    for name, cat_name in fixtures:
        if not region.startswith(name + "_"):
            continue
        local, shape = region[len(name) + 1 :], category(cat_name, True).shape
        if shape == "cabinet" and local == "top_side":
            return f"{name}_top_support"
        if shape == "cabinet" and local.endswith("_region") and local[: -len("_region")] in CABINET_DRAWERS:
            return f"{name}_drawer_{local[: -len('_region')]}_support"
        if shape == "stove":
            return f"{name}_top_support"
        if shape == "rack":
            return f"{name}_shelf_support"
        if shape == "microwave":
            return f"{name}_floor_support"
    return None


def support_pairs(tasks, objects, fixtures) -> list[tuple[str, str]]:
    """(object, support geom) pairs: an object collides with a fixture's surface when some task of the suite
    puts it there (init or goal), which keeps the pair count (MJX's cost) to what the tasks use."""
    names = {n for n, _ in objects}
    pairs = set()
    for t in tasks:
        for p in t.init + t.goal:
            if p.name in ("on", "in") and p.args[0] in names:
                support = region_support(p.args[1], fixtures)
                if support is not None:
                    pairs.add((p.args[0], support))
    return sorted(pairs)


def grip_geoms(fixtures) -> list[str]:
    """Fixture geoms the finger pads touch: drawer handles, the stove knob, the microwave door."""
    names = []
    for name, cat_name in fixtures:
        shape = category(cat_name, True).shape
        if shape == "cabinet":
            names += [f"{name}_drawer_{lv}_handle" for lv in CABINET_DRAWERS]
        elif shape == "stove":
            names.append(f"{name}_knob_grip")
        elif shape == "microwave":
            names.append(f"{name}_door_panel")
    return names


def scene_xml(objects, fixtures, stacks, supports, config: scene.SceneConfig) -> str:
    """The suite's MJCF: scene.py's arm and table with these objects and fixtures."""
    base = scene.scene_xml(config)
    # keep the arm, table, cameras, lights and actuators; replace the hand-written objects and contacts
    head, rest = base.split('    <body name="bowl_1"', 1)
    tail = rest[rest.index("  </worldbody>") :]
    tail = tail[: tail.index("  <contact>")] + tail[tail.index("  </contact>") + len("  </contact>\n") :]
    bodies = [object_body(n, category(c, False)) for n, c in objects]
    bodies += [fixture_body(n, category(c, True)) for n, c in fixtures]
    fr = vec(config.friction, config.friction, 0.005, 0.0001, 0.0001)
    pairs = []
    for name, cat in objects:
        hull = f"{name}_hull"
        for geom in table_geoms(name, category(cat, False)):
            pairs.append(
                f'<pair geom1="table_plane" geom2="{geom}" condim="3" friction="1 1 0.005 0.0001 0.0001"/>'
            )
        for side in ("left", "right"):
            pairs.append(f'<pair geom1="finger_{side}_pad" geom2="{hull}" condim="3" friction="{fr}"/>')
    for obj, support in supports:
        pairs.append(
            f'<pair geom1="{support}" geom2="{obj}_hull" condim="3" friction="1 1 0.005 0.0001 0.0001"/>'
        )
    for top, below in stacks:
        pairs.append(
            f'<pair geom1="{below}_hull" geom2="{top}_hull" condim="3" friction="1 1 0.005 0.0001 0.0001"/>'
        )
    for g in grip_geoms(fixtures):
        for side in ("left", "right"):
            pairs.append(f'<pair geom1="finger_{side}_pad" geom2="{g}" condim="3" friction="{fr}"/>')
    for side in ("left", "right"):
        pairs.append(f'<pair geom1="table_plane" geom2="finger_{side}_pad" condim="1"/>')
    contact = "  <contact>\n    " + "\n    ".join(pairs) + "\n  </contact>\n"
    actuator_at = tail.index("  <actuator>")
    tail = tail[:actuator_at] + contact + tail[actuator_at:]
    return head + "\n".join(bodies) + "\n" + tail


DEFAULT_SCENE = scene.SceneConfig()


@functools.lru_cache(maxsize=8)
def suite_scene(suite: str, config: scene.SceneConfig = DEFAULT_SCENE) -> SuiteScene:
    tasks = libero.suite_tasks(suite)
    objects, fixtures, stacks = _instances(tasks)
    supports = tuple(support_pairs(tasks, objects, fixtures))
    return SuiteScene(
        suite, objects, fixtures, stacks, scene_xml(objects, fixtures, stacks, supports, config)
    )


@functools.lru_cache(maxsize=8)
def build_model(suite: str, config: scene.SceneConfig = DEFAULT_SCENE):
    import mujoco

    return mujoco.MjModel.from_xml_string(suite_scene(suite, config).xml)
