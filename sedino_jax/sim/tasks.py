"""Four task suites that mirror LIBERO's (spatial, object, goal, long): layouts, colours, instructions,
goals, randomised initial states from a seed, and success predicates computed from the simulator state.

Every task has one or two goals; the task succeeds when all its goals hold at the same time. A goal is
- PLACE: a movable object rests on the table inside a rectangle fixed to a receptacle (plate, basket, ...);
- OPEN / CLOSE: the cabinet's drawer is pulled out past `DRAWER_OPEN` / pushed in below `DRAWER_CLOSED`.
Directions follow the robot's view: the robot stands at -x facing +x, so its left is +y.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import scene

SUITES = ("spatial", "object", "goal", "long")
SLOTS = tuple(scene.MOVABLE)  # movable objects: bowl_1, bowl_2, mug, box_1, box_2
RECEPTACLES = scene.RECEPTACLES  # plate, basket, cabinet
NONE, PLACE, OPEN, CLOSE = 0, 1, 2, 3
MAX_GOALS = 2
DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.015
REST_TOLERANCE = 0.012  # an object rests when its centre is this close to its resting height (m)
REST_SPEED = 0.05  # ... and it moves slower than this (m/s)

# Grid of object spots on the table (x towards the far side, y to the robot's left).
GRID_X = (-0.24, -0.11, 0.02)
GRID_Y = (-0.26, -0.13, 0.0, 0.13, 0.26)
SPOTS = {
    f"{r}{c}": (x, y)
    for r, x in zip("nmf", GRID_X, strict=False)
    for c, y in zip("abcde", GRID_Y, strict=False)
}  # n=near, f=far
BASKET_SPOT, CABINET_SPOT = (0.17, -0.19), (0.19, 0.2)
JITTER = 0.015  # uniform position jitter (m)
YAW_JITTER = 0.35  # uniform yaw jitter of movable objects (rad)

PLATE_REGION = (0.05, 0.05)
BASKET_REGION = (scene.BASKET_HALF[0] - 0.015, scene.BASKET_HALF[1] - 0.015)


@dataclasses.dataclass(frozen=True)
class Goal:
    kind: int
    obj: str = "bowl_1"
    ref: str = "plate"  # the receptacle the region is fixed to
    offset: tuple = (0.0, 0.0)  # region centre relative to the receptacle
    half: tuple = PLATE_REGION  # region half extents
    place: tuple = (0.0, 0.0)  # where the expert sets the object down, relative to the region centre


def on_plate(obj: str) -> Goal:
    return Goal(PLACE, obj, "plate", half=PLATE_REGION)


def in_basket(obj: str, place: tuple = (0.0, 0.0)) -> Goal:
    return Goal(PLACE, obj, "basket", half=BASKET_REGION, place=place)


def beside(obj: str, ref: str, offset: tuple) -> Goal:
    return Goal(PLACE, obj, ref, offset=offset, half=(0.05, 0.05))


@dataclasses.dataclass(frozen=True)
class Task:
    instruction: str
    goals: tuple
    layout: dict  # object or receptacle name -> spot name or (x, y)
    colours: dict  # movable slot -> colour name
    shuffle: bool = False  # permute the movable objects and the plate over the layout's spots per seed
    drawer: tuple = (0.0, 0.0)  # initial drawer opening range (m)
    max_steps: int = 160


SPATIAL_COLOURS = {"bowl_1": "black", "bowl_2": "black", "mug": "white", "box_1": "red", "box_2": "yellow"}
OBJECT_COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "white", "black", "grey")


def _spatial() -> list[Task]:
    pick = "pick up the black bowl {} and place it on the plate"
    rows = [  # relation, bowl_1 (target), bowl_2, plate, mug, box_1, box_2
        ("between the plate and the mug", "mc", "fa", "nc", "fc", "ne", "ma"),
        ("next to the red box", "md", "mb", "nb", "fa", "me", "fc"),
        ("at the table centre", "mc", "na", "ne", "fb", "fc", "nb"),
        ("next to the mug", "ma", "ne", "nc", "mb", "fc", "md"),
        ("on the left side of the table", "me", "ma", "nc", "fb", "fc", "nb"),
        ("on the right side of the table", "ma", "me", "nc", "fc", "fb", "nd"),
        ("next to the cabinet", "fd", "nb", "mc", "ma", "ne", "fb"),
        ("next to the basket", "fb", "nd", "mc", "me", "na", "fc"),
        ("between the red box and the yellow box", "mb", "me", "nd", "fd", "ma", "mc"),
        ("closest to the robot", "nc", "fb", "me", "ma", "fc", "nb"),
    ]
    tasks = []
    for relation, b1, b2, plate, mug, box1, box2 in rows:
        layout = {
            "bowl_1": b1,
            "bowl_2": b2,
            "plate": plate,
            "mug": mug,
            "box_1": box1,
            "box_2": box2,
            "basket": BASKET_SPOT,
            "cabinet": CABINET_SPOT,
        }
        tasks.append(Task(pick.format(relation), (on_plate("bowl_1"),), layout, SPATIAL_COLOURS))
    return tasks


def _object() -> list[Task]:
    """Ten target objects (category x colour) with distractors in other colours; target into the basket."""
    spots = {
        "bowl_1": "na",
        "bowl_2": "ne",
        "mug": "mc",
        "box_1": "ma",
        "box_2": "me",
        "plate": "fc",
        "basket": BASKET_SPOT,
        "cabinet": CABINET_SPOT,
    }
    targets = [
        ("box_1", "red"),
        ("box_1", "green"),
        ("box_2", "blue"),
        ("box_2", "yellow"),
        ("mug", "white"),
        ("mug", "orange"),
        ("bowl_1", "black"),
        ("bowl_1", "pink"),
        ("box_1", "purple"),
        ("bowl_1", "grey"),
    ]
    tasks = []
    for k, (slot, colour) in enumerate(targets):
        others = [c for c in OBJECT_COLOURS if c != colour]
        colours = {s: others[(k + i) % len(others)] for i, s in enumerate(SLOTS)}
        colours[slot] = colour
        if slot.startswith("box"):  # the other box must not share the target's colour
            other = "box_2" if slot == "box_1" else "box_1"
            colours[other] = others[(k + 7) % len(others)]
        if slot == "bowl_1":
            colours["bowl_2"] = others[(k + 3) % len(others)]
        category = scene.MOVABLE[slot][0]
        tasks.append(
            Task(
                f"pick up the {colour} {category} and place it in the basket",
                (in_basket(slot),),
                spots,
                colours,
                shuffle=True,
            )
        )
    return tasks


GOAL_COLOURS = {"bowl_1": "black", "bowl_2": "white", "mug": "yellow", "box_1": "red", "box_2": "blue"}
GOAL_LAYOUT = {
    "bowl_1": "mc",
    "bowl_2": "na",
    "mug": "ne",
    "box_1": "ma",
    "box_2": "fb",
    "plate": "nc",
    "basket": BASKET_SPOT,
    "cabinet": CABINET_SPOT,
}


def _goal() -> list[Task]:
    """One layout (the drawer half open), ten goals."""
    rows = [
        ("open the drawer of the cabinet", (Goal(OPEN),)),
        ("close the drawer of the cabinet", (Goal(CLOSE),)),
        ("put the black bowl on the plate", (on_plate("bowl_1"),)),
        ("put the black bowl in the basket", (in_basket("bowl_1"),)),
        ("put the red box in the basket", (in_basket("box_1"),)),
        ("put the red box on the plate", (on_plate("box_1"),)),
        ("put the yellow mug on the plate", (on_plate("mug"),)),
        ("put the yellow mug in the basket", (in_basket("mug"),)),
        ("put the blue box on the plate", (on_plate("box_2"),)),
        ("put the white bowl to the right of the plate", (beside("bowl_2", "plate", (0.0, -0.14)),)),
    ]
    return [Task(text, goals, GOAL_LAYOUT, GOAL_COLOURS, drawer=(0.06, 0.09)) for text, goals in rows]


def _long() -> list[Task]:
    """Two-stage tasks in the goal suite's scene, with the movable objects shuffled per seed."""
    rows = [
        (
            "put both the red box and the blue box in the basket",
            (in_basket("box_1", (0.0, 0.05)), in_basket("box_2", (0.0, -0.05))),
        ),
        (
            "put the black bowl on the plate and put the red box in the basket",
            (on_plate("bowl_1"), in_basket("box_1")),
        ),
        ("open the drawer of the cabinet and put the yellow mug on the plate", (Goal(OPEN), on_plate("mug"))),
        (
            "close the drawer of the cabinet and put the black bowl in the basket",
            (Goal(CLOSE), in_basket("bowl_1")),
        ),
        (
            "put both the black bowl and the yellow mug in the basket",
            (in_basket("bowl_1", (0.0, 0.05)), in_basket("mug", (0.0, -0.05))),
        ),
        (
            "put the yellow mug on the plate and put the blue box in the basket",
            (on_plate("mug"), in_basket("box_2")),
        ),
        (
            "put the red box on the plate and close the drawer of the cabinet",
            (on_plate("box_1"), Goal(CLOSE)),
        ),
        (
            "open the drawer of the cabinet and put the blue box in the basket",
            (Goal(OPEN), in_basket("box_2")),
        ),
        (
            "put the white bowl on the plate and put the yellow mug in the basket",
            (on_plate("bowl_2"), in_basket("mug")),
        ),
        (
            "put the red box in the basket and put the black bowl to the left of the plate",
            (in_basket("box_1"), beside("bowl_1", "plate", (0.0, 0.14))),
        ),
    ]
    layout = dict(GOAL_LAYOUT, plate="nb", bowl_2="nd")
    return [
        Task(text, goals, layout, GOAL_COLOURS, shuffle=True, drawer=(0.06, 0.09), max_steps=300)
        for text, goals in rows
    ]


_BUILDERS = {"spatial": _spatial, "object": _object, "goal": _goal, "long": _long}


def suite_tasks(suite: str) -> list[Task]:
    """The tasks of a suite; "all" = the four suites in a row (task 10 k + i is task i of SUITES[k])."""
    if suite == "all":
        return [t for name in SUITES for t in _BUILDERS[name]()]
    if suite not in _BUILDERS:
        raise SedinoError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)} or all")
    return _BUILDERS[suite]()


def goal_text(task: Task) -> str:
    """The task's goal written as BDDL, e.g. "(And (On bowl_1 plate))"."""
    parts = []
    for g in task.goals:
        if g.kind == OPEN:
            parts.append("(Open cabinet_drawer)")
        elif g.kind == CLOSE:
            parts.append("(Close cabinet_drawer)")
        elif g.ref == "basket":
            parts.append(f"(In {g.obj} basket)")
        elif g.offset == (0.0, 0.0):
            parts.append(f"(On {g.obj} {g.ref})")
        else:  # a region beside the receptacle; the robot's left is +y
            side = "left" if g.offset[1] > 0 else "right"
            parts.append(f"(On {g.obj} {g.ref}_{side}_region)")
    return "(And " + " ".join(parts) + ")"


class SuiteTables(NamedTuple):
    """A suite as arrays indexed by task id (T tasks, S = 5 slots, R = 3 receptacles, G = 2 goals)."""

    positions: jax.Array  # (T, S + R, 2) nominal xy of slots then receptacles
    colours: jax.Array  # (T, S, 3)
    shuffle: jax.Array  # (T,) bool
    drawer: jax.Array  # (T, 2) initial opening range
    goal_kind: jax.Array  # (T, G) int32
    goal_obj: jax.Array  # (T, G) int32 slot index
    goal_ref: jax.Array  # (T, G) int32 receptacle index
    goal_offset: jax.Array  # (T, G, 2)
    goal_half: jax.Array  # (T, G, 2)
    goal_place: jax.Array  # (T, G, 2)
    max_steps: jax.Array  # (T,) int32


def _xy(where) -> tuple:
    return SPOTS[where] if isinstance(where, str) else tuple(where)


def suite_tables(suite: str) -> SuiteTables:
    tasks = suite_tasks(suite)
    names = SLOTS + RECEPTACLES
    positions = np.array([[_xy(t.layout[n]) for n in names] for t in tasks], np.float32)
    for t, p in zip(
        tasks, positions, strict=False
    ):  # the fixed layouts must keep objects apart (the grid spacing)
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(names))
        assert d[:6, :6].min() > 0.11, (t.instruction, d)
    colours = np.array([[scene.COLOURS[t.colours[s]] for s in SLOTS] for t in tasks], np.float32)
    goals = [list(t.goals) + [Goal(NONE)] * (MAX_GOALS - len(t.goals)) for t in tasks]
    return SuiteTables(
        positions=jnp.asarray(positions),
        colours=jnp.asarray(colours),
        shuffle=jnp.asarray([t.shuffle for t in tasks]),
        drawer=jnp.asarray([t.drawer for t in tasks], jnp.float32),
        goal_kind=jnp.asarray([[g.kind for g in gs] for gs in goals], jnp.int32),
        goal_obj=jnp.asarray([[SLOTS.index(g.obj) for g in gs] for gs in goals], jnp.int32),
        goal_ref=jnp.asarray([[RECEPTACLES.index(g.ref) for g in gs] for gs in goals], jnp.int32),
        goal_offset=jnp.asarray([[g.offset for g in gs] for gs in goals], jnp.float32),
        goal_half=jnp.asarray([[g.half for g in gs] for gs in goals], jnp.float32),
        goal_place=jnp.asarray([[g.place for g in gs] for gs in goals], jnp.float32),
        max_steps=jnp.asarray([t.max_steps for t in tasks], jnp.int32),
    )


class Layout(NamedTuple):
    """One world's initial state: slot poses, receptacle positions, drawer opening, colours."""

    slot_xy: jax.Array  # (S, 2)
    slot_yaw: jax.Array  # (S,)
    receptacle_xy: jax.Array  # (R, 2)
    drawer: jax.Array  # ()
    colours: jax.Array  # (S, 3)


def sample_layout(tables: SuiteTables, task_id: jax.Array, rng: jax.Array) -> Layout:
    """The randomised initial state of task `task_id` from `rng`: jittered spots (maybe shuffled)."""
    k_perm, k_jit, k_yaw, k_drawer = jax.random.split(rng, 4)
    positions = tables.positions[task_id]  # (S + R, 2)
    n_slots = len(SLOTS)
    # shuffle: the movable objects and the plate swap spots
    movers = positions[: n_slots + 1]
    perm = jnp.where(
        tables.shuffle[task_id], jax.random.permutation(k_perm, n_slots + 1), jnp.arange(n_slots + 1)
    )
    positions = positions.at[: n_slots + 1].set(movers[perm])
    movable = jnp.arange(positions.shape[0]) < positions.shape[0] - 1  # the cabinet is fixed
    positions = positions + movable[:, None] * jax.random.uniform(
        k_jit, positions.shape, minval=-JITTER, maxval=JITTER
    )
    lo, hi = tables.drawer[task_id]
    return Layout(
        slot_xy=positions[:n_slots],
        slot_yaw=jax.random.uniform(k_yaw, (n_slots,), minval=-YAW_JITTER, maxval=YAW_JITTER),
        receptacle_xy=positions[n_slots:],
        drawer=jax.random.uniform(k_drawer, (), minval=lo, maxval=hi),
        colours=tables.colours[task_id],
    )


def goal_regions(
    tables: SuiteTables, task_id: jax.Array, receptacle_xy: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(G, 2) region centres in world xy and (G, 2) half extents for the task's goals."""
    centres = receptacle_xy[tables.goal_ref[task_id]] + tables.goal_offset[task_id]
    return centres, tables.goal_half[task_id]


def goals_met(
    tables: SuiteTables,
    task_id: jax.Array,
    slot_pos: jax.Array,
    slot_vel: jax.Array,
    receptacle_xy: jax.Array,
    drawer: jax.Array,
) -> jax.Array:
    """(G,) bool: which goals hold (NONE goals always hold). slot_pos (S, 3), slot_vel (S, 3) world frame."""
    rest_z = jnp.asarray([h[2] for _, h, _ in scene.MOVABLE.values()])  # (S,)
    centres, half = goal_regions(tables, task_id, receptacle_xy)
    obj = tables.goal_obj[task_id]
    pos, vel = slot_pos[obj], slot_vel[obj]  # (G, 3)
    inside = jnp.all(jnp.abs(pos[:, :2] - centres) <= half, axis=-1)
    resting = (jnp.abs(pos[:, 2] - rest_z[obj]) < REST_TOLERANCE) & (
        jnp.linalg.norm(vel, axis=-1) < REST_SPEED
    )
    kind = tables.goal_kind[task_id]
    return jnp.select(
        [kind == PLACE, kind == OPEN, kind == CLOSE],
        [
            inside & resting,
            jnp.broadcast_to(drawer > DRAWER_OPEN, kind.shape),
            jnp.broadcast_to(drawer < DRAWER_CLOSED, kind.shape),
        ],
        default=True,
    )
