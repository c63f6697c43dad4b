"""Four task suites that mirror LIBERO's (spatial, object, goal, long): layouts, colours, instructions,
goals, randomised initial states from a seed, and success predicates computed from the simulator state.

The suites are BDDL files, `bddl_files/sedino/SUITE/NN_*.bddl` (task NN of the suite), read by the same
reader as LIBERO's (`bddl.parse_file`). What a file says, in BDDL's terms:
- objects: the five movable slots under their names here (`bowl_1 bowl_2 mug box_1 box_2`), each of
  category COLOUR_KIND (`black_bowl`, `red_box`: a colour of `scene.COLOURS`, then the slot's kind), and
  `plate - plate`, `basket - basket`; fixtures `main_table - table` and `cabinet - cabinet`;
- `:init`: (On NAME main_table_REGION) for each of the eight. A grid spot's region is `spot_XX_region` (XX a
  key of SPOTS) with the range spot ± JITTER; the basket's and the cabinet's are named after them, the
  cabinet's range of zero size (it does not move); regions under a slot carry yaw_rotation ± YAW_JITTER;
- `:goal`: (On SLOT R) or (In SLOT R) with R a region on the plate or the basket whose one range, in the
  receptacle's frame, is the success rectangle; (Open cabinet_drawer_region), (Close cabinet_drawer_region);
- `(:sedino ...)` (bddl.py's docstring): `:shuffle` (the five slots and the plate, or absent), `:drawer`,
  `:place`, `:max_steps`.
A file that says anything else is refused with a SedinoError naming it (and the line where it is known).

Every task has one or two goals; the task succeeds when all its goals hold at the same time. A goal is
- PLACE: a movable object rests on the table inside a rectangle fixed to a receptacle (plate, basket, ...);
- OPEN / CLOSE: the cabinet's drawer is pulled out past `DRAWER_OPEN` / pushed in below `DRAWER_CLOSED`.
Directions follow the robot's view: the robot stands at -x facing +x, so its left is +y.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import bddl, scene

SUITES = ("spatial", "object", "goal", "long")
SUITE_ROOT = Path(__file__).resolve().parent / "bddl_files" / "sedino"
DOMAIN = "sedino_tabletop"
SLOTS = tuple(scene.MOVABLE)  # movable objects: bowl_1, bowl_2, mug, box_1, box_2
RECEPTACLES = scene.RECEPTACLES  # plate, basket, cabinet
SHUFFLED = (*SLOTS, "plate")  # what a shuffled task permutes over its spots (sample_layout)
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
JITTER = 0.015  # uniform position jitter (m)
YAW_JITTER = 0.35  # uniform yaw jitter of movable objects (rad)


@dataclasses.dataclass(frozen=True)
class Goal:
    kind: int
    obj: str = "bowl_1"
    ref: str = "plate"  # the receptacle the region is fixed to
    offset: tuple = (0.0, 0.0)  # region centre relative to the receptacle
    half: tuple = (0.05, 0.05)  # region half extents (OPEN / CLOSE goals keep these defaults, unused)
    place: tuple = (0.0, 0.0)  # where the expert sets the object down, relative to the region centre


@dataclasses.dataclass(frozen=True)
class Task:
    instruction: str
    goals: tuple
    layout: dict  # object or receptacle name -> spot name or (x, y)
    colours: dict  # movable slot -> colour name
    shuffle: bool = False  # permute the movable objects and the plate over the layout's spots per seed
    drawer: tuple = (0.0, 0.0)  # initial drawer opening range (m)
    max_steps: int = 160


# ---------------------------------------------------------------- reading a suite's BDDL files
def task_files(suite: str) -> list[Path]:
    """The suite's files in task order: `NN_*.bddl`, NN = 00, 01, ... without gaps."""
    files = sorted((SUITE_ROOT / suite).glob("*.bddl"))
    if not files:
        raise SedinoError(f"no task files in {SUITE_ROOT / suite}; expected NN_*.bddl files")
    for k, path in enumerate(files):
        if not path.name.startswith(f"{k:02d}_"):
            raise SedinoError(f"{path}: expected the name of task {k} to start with {k:02d}_")
    return files


def _fail(t: bddl.Task, line: int | None, message: str) -> SedinoError:
    return SedinoError(f"{t.source}:{line}: {message}" if line else f"{t.source}: {message}")


def _um(v: float) -> float:
    # to the micrometre, so that a range written as centre ± half gives back the decimals; + 0.0: no -0.0
    return round(v, 6) + 0.0


def _rectangle(t: bddl.Task, region: bddl.Region, line: int) -> tuple[tuple, tuple]:
    """(centre, half extents) of a region's single range."""
    if len(region.ranges) != 1:
        raise _fail(t, line, f"region {region.name} has {len(region.ranges)} ranges; expected one")
    x0, y0, x1, y1 = region.ranges[0]
    return (_um((x0 + x1) / 2), _um((y0 + y1) / 2)), (_um((x1 - x0) / 2), _um((y1 - y0) / 2))


def _layout(t: bddl.Task) -> dict:
    """name -> grid spot name or (x, y), from the (On NAME main_table_REGION) predicates of `:init`."""
    layout: dict = {}
    for p in t.init:
        name, where = (p.args + ("",))[:2]
        region = t.regions.get(where)
        if (
            p.name != "on"
            or name not in SLOTS + RECEPTACLES
            or region is None
            or region.target != "main_table"
        ):
            raise _fail(
                t, p.line, f"{p} in :init; expected (On OBJECT main_table_REGION) for a slot or receptacle"
            )
        if name in layout:
            raise _fail(t, p.line, f"{name} placed twice in :init")
        centre, half = _rectangle(t, region, p.line)
        jitter = 0.0 if name == "cabinet" else JITTER  # the cabinet is fixed
        yaw = ((-YAW_JITTER, YAW_JITTER),) if name in SLOTS else ()
        if half != (jitter, jitter) or region.yaw_rotation != yaw:
            raise _fail(
                t,
                p.line,
                f"region {where} of {name}: expected a range of its centre ± {jitter} m and "
                f"yaw_rotation {yaw[0] if yaw else 'none'}, as the env samples them",
            )
        spot = region.local.removeprefix("spot_").removesuffix("_region")
        if region.local.startswith("spot_"):
            if SPOTS.get(spot) != centre:
                raise _fail(t, p.line, f"region {where} centred at {centre}; expected a grid spot of SPOTS")
            layout[name] = spot
        else:
            layout[name] = centre
    missing = [n for n in SLOTS + RECEPTACLES if n not in layout]
    if missing:
        raise _fail(t, None, f"{', '.join(missing)} not placed in :init; expected every slot and receptacle")
    return layout


def _colours(t: bddl.Task) -> dict:
    """slot -> colour name, from the slots' categories COLOUR_KIND."""
    expected = {**{s: "" for s in SLOTS}, "plate": "plate", "basket": "basket"}
    if set(t.objects) != set(expected) or t.fixtures != {"main_table": "table", "cabinet": "cabinet"}:
        raise _fail(
            t, None, f"expected the objects {', '.join(expected)} and the fixtures main_table, cabinet"
        )
    colours = {}
    for s in SLOTS:
        colour, _, kind = t.objects[s].rpartition("_")
        if kind != scene.MOVABLE[s][0] or colour not in scene.COLOURS:
            raise _fail(t, None, f"{s} of category {t.objects[s]!r}; expected COLOUR_{scene.MOVABLE[s][0]}")
        colours[s] = colour
    if any(t.objects[r] != r for r in ("plate", "basket")):
        raise _fail(t, None, "expected the categories plate - plate and basket - basket")
    return colours


def _goal(t: bddl.Task, p: bddl.Predicate, place: dict) -> Goal:
    region = t.regions.get(p.args[-1])
    if p.name in ("open", "close") and region is not None and region.target == "cabinet":
        return Goal(OPEN if p.name == "open" else CLOSE)
    if p.name in ("on", "in") and p.args[0] in SLOTS and region is not None and region.target in RECEPTACLES:
        offset, half = _rectangle(t, region, p.line)
        return Goal(PLACE, p.args[0], region.target, offset, half, place.get(p.args[0], (0.0, 0.0)))
    raise _fail(
        t, p.line, f"goal {p}; expected (On|In SLOT RECEPTACLE_REGION) or (Open|Close cabinet_drawer_region)"
    )


def read_task(path: str | Path) -> Task:
    """One task of the hand-written suites from its BDDL file."""
    t = bddl.parse_file(path)
    if t.domain != DOMAIN:
        raise _fail(t, None, f"domain {t.domain!r}; expected (:domain {DOMAIN})")
    ext = t.sedino or bddl.Sedino()
    if ext.shuffle and sorted(ext.shuffle) != sorted(SHUFFLED):
        raise _fail(
            t, ext.line, f"(:shuffle {' '.join(ext.shuffle)}); expected (:shuffle {' '.join(SHUFFLED)})"
        )
    goals = tuple(_goal(t, p, ext.place) for p in t.goal)
    if len(goals) > MAX_GOALS or set(ext.place) - {g.obj for g in goals if g.kind == PLACE}:
        raise _fail(t, ext.line, f"expected at most {MAX_GOALS} goals and :place only for a goal's object")
    return Task(
        t.language,
        goals,
        _layout(t),
        _colours(t),
        shuffle=bool(ext.shuffle),
        drawer=ext.drawer or Task.drawer,
        max_steps=ext.max_steps or Task.max_steps,
    )


def suite_tasks(suite: str) -> list[Task]:
    """The tasks of a suite; "all" = the four suites in a row (task 10 k + i is task i of SUITES[k])."""
    if suite == "all":
        return [t for name in SUITES for t in suite_tasks(name)]
    if suite not in SUITES:
        raise SedinoError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)} or all")
    return [read_task(path) for path in task_files(suite)]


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
