"""A LIBERO suite's tasks as arrays (`LiberoTables`), read once from the BDDL files when the env is built:
where each instance of each task is placed at reset (a table region, on another object, or on a fixture's
region), the initial states of the articulated joints, and the goal predicates with the frame, centre and
half extents of each goal's region, and the scripted expert's plan: the goal predicates in the order it
works on them (Open and TurnOn first, then the placements, each into a drawer preceded by opening that
drawer, then Close and TurnOff), in the same columns as the goals.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import bddl, goals, libero, libero_scene
from sedino_jax.sim.env import EnvConfig
from sedino_jax.sim.libero_categories import category

MAX_GOALS = 3
MAX_PLAN = 2 * MAX_GOALS  # each goal, and before each placement into a drawer the drawer's Open
# initial joint states for Open/Close/TurnOn in :init (drawers m, door and knob rad)
INIT_OPEN = {"drawer": (0.145, 0.16), "door": (1.5, 2.0), "knob": (0.7, 1.0)}
PLACE_TABLE, PLACE_ON_OBJECT, PLACE_ON_REGION = 0, 1, 2


class LiberoTables(NamedTuple):
    """A suite as arrays by task (T tasks, M objects, F fixtures, J articulated joints, G goals)."""

    obj_present: jax.Array  # (T, M) bool
    fix_present: jax.Array  # (T, F) bool
    obj_place: jax.Array  # (T, M) int32 PLACE_*
    obj_rect: jax.Array  # (T, M, 4) x_min y_min x_max y_max (table regions, our frame)
    obj_yaw: jax.Array  # (T, M, 2)
    obj_target: jax.Array  # (T, M) int32: object index (PLACE_ON_OBJECT) or region slot (PLACE_ON_REGION)
    fix_rect: jax.Array  # (T, F, 4)
    fix_yaw: jax.Array  # (T, F, 2) body yaw range (BDDL yaw - the category's facing)
    joint_init: jax.Array  # (T, J, 2) initial range
    goal_kind: jax.Array  # (T, G) int32 goals.KINDS
    goal_obj: jax.Array  # (T, G) int32 object index (On / In)
    goal_joint: jax.Array  # (T, G) int32 joint index (Open / Close / TurnOn / TurnOff)
    region_body: jax.Array  # (T, G) int32 body id of the goal region's frame (0 = world: a table region)
    region_centre: jax.Array  # (T, G, 3)
    region_half: jax.Array  # (T, G, 3)
    max_steps: jax.Array  # (T,) int32
    # the expert's plan, P = MAX_PLAN steps, the goal columns' meanings (kind NONE pads)
    plan_kind: jax.Array  # (T, P) int32
    plan_obj: jax.Array  # (T, P) int32
    plan_joint: jax.Array  # (T, P) int32
    plan_body: jax.Array  # (T, P) int32
    plan_centre: jax.Array  # (T, P, 3)
    plan_half: jax.Array  # (T, P, 3)


class BodyRegion(NamedTuple):
    """A fixture's or object's sub-region in the frame of one of its bodies."""

    body: int
    centre: tuple
    half: tuple
    support_z: float  # height of the surface in the body frame (for placing)
    joint: str = ""  # the articulated joint that opens the region (a drawer's slide)


class SuiteIndex(Protocol):
    """What the tables are read from: the env's suite scene, compiled model and instance indices."""

    config: EnvConfig  # its suite names the step limit
    mj_model: object
    suite_scene: libero_scene.SuiteScene
    task_list: tuple[bddl.Task, ...]
    num_tasks: int
    object_instances: tuple[str, ...]
    fixture_instances: tuple[str, ...]
    obj_bodies: np.ndarray  # (M,) body ids
    fix_bodies: np.ndarray  # (F,) body ids
    obj_half: np.ndarray  # (M, 3) collision box half extents
    joint_names: tuple[str, ...]
    joint_kind: tuple[str, ...]  # "drawer" | "door" | "knob" per joint


def _rect(region: bddl.Region, shift: float) -> tuple:
    x0, y0, x1, y1 = region.ranges[0]
    return (x0 + shift, y0, x1 + shift, y1)


def body_regions(env: SuiteIndex) -> dict[str, BodyRegion]:
    """Every fixture and object sub-region of the suite by LIBERO's full name, in its body's frame."""
    m, out = env.mj_model, {}
    for name, cat in env.suite_scene.fixtures + env.suite_scene.objects:
        for full, sub in libero_scene.sub_regions(name, cat).items():
            body = m.body(sub.body or name).id
            out[full] = BodyRegion(body, sub.centre, sub.half, sub.centre[2] - sub.half[2], sub.joint)
    return out


def region_owner(env: SuiteIndex, region: str):
    """(body id, half extents) of the instance a region name starts with: its whole block stands for a
    region the category table does not describe (libero_90's other fixtures and objects)."""
    sc = env.suite_scene
    for (n, cat), fixture in [(x, True) for x in sc.fixtures] + [(x, False) for x in sc.objects]:
        if region.startswith(n + "_"):
            return env.mj_model.body(n).id, category(cat, fixture).half
    return None


def joints_of(env: SuiteIndex, name: str) -> list[int]:
    """Joint indices an Open/Close/TurnOn argument acts on: a drawer region, or a fixture's joints."""
    for n, cat in env.suite_scene.fixtures:
        if name == n:
            return [
                env.joint_names.index(j)
                for j in libero_scene.fixture_joints(n, cat)
                if "drawer" not in j or len(libero_scene.fixture_joints(n, cat)) == 1
            ]
        if name.startswith(n + "_"):
            level = name[len(n) + 1 :].removesuffix("_region")
            joint = f"{n}_drawer_{level}_slide"
            if joint in env.joint_names:
                return [env.joint_names.index(joint)]
    return []


class _Rows:
    """The tables being filled, as numpy arrays, with the lookups the rows of one task need."""

    def __init__(self, env: SuiteIndex):
        T, M, F, J, G = (
            env.num_tasks,
            len(env.obj_bodies),
            len(env.fix_bodies),
            len(env.joint_names),
            MAX_GOALS,
        )
        self.env = env
        self.obj_index = {n: i for i, n in enumerate(env.object_instances)}
        self.fix_index = {n: i for i, n in enumerate(env.fixture_instances)}
        self.regions = body_regions(env)
        self.slots: list[BodyRegion] = []  # region slots that objects are placed on at reset
        self.a = {
            k: np.zeros(s, np.float32)
            for k, s in dict(
                obj_rect=(T, M, 4),
                obj_yaw=(T, M, 2),
                fix_rect=(T, F, 4),
                fix_yaw=(T, F, 2),
                joint_init=(T, J, 2),
                goal_centre=(T, G, 3),
                goal_half=(T, G, 3),
                plan_centre=(T, MAX_PLAN, 3),
                plan_half=(T, MAX_PLAN, 3),
            ).items()
        }
        self.i = {
            k: np.zeros(s, np.int32)
            for k, s in dict(
                obj_place=(T, M),
                obj_target=(T, M),
                goal_kind=(T, G),
                goal_obj=(T, G),
                goal_joint=(T, G),
                goal_body=(T, G),
                plan_kind=(T, MAX_PLAN),
                plan_obj=(T, MAX_PLAN),
                plan_joint=(T, MAX_PLAN),
                plan_body=(T, MAX_PLAN),
            ).items()
        }
        self.obj_present, self.fix_present = np.zeros((T, M), bool), np.zeros((T, F), bool)

    def slot(self, region: BodyRegion) -> int:
        self.slots.append(region)
        return len(self.slots) - 1

    def init(self, t: int, task: bddl.Task, shift: float) -> None:
        """Task t's instances and :init predicates: where each instance stands, the joints' initial ranges."""
        a, i, obj_index, fix_index, regions = self.a, self.i, self.obj_index, self.fix_index, self.regions
        for n in task.objects:
            self.obj_present[t, obj_index[n]] = True
        for n in task.fixtures:
            if n in fix_index:
                self.fix_present[t, fix_index[n]] = True
        for p in task.init:
            target = p.args[-1]
            if p.name in ("on", "in"):
                n = p.args[0]
                region = task.regions.get(target)
                if region is not None and region.ranges:  # a table region
                    rect = _rect(region, shift)
                    yaw = region.yaw_rotation[0] if region.yaw_rotation else (0.0, 0.0)
                    if n in fix_index:
                        k = fix_index[n]
                        facing = category(self.env.suite_scene.fixtures[k][1], True).facing
                        a["fix_rect"][t, k], a["fix_yaw"][t, k] = rect, (yaw[0] - facing, yaw[1] - facing)
                    elif n in obj_index:
                        k = obj_index[n]
                        a["obj_rect"][t, k], a["obj_yaw"][t, k] = rect, yaw
                elif n in obj_index and target in obj_index:
                    i["obj_place"][t, obj_index[n]] = PLACE_ON_OBJECT
                    i["obj_target"][t, obj_index[n]] = obj_index[target]
                elif n in obj_index and target in regions:
                    i["obj_place"][t, obj_index[n]] = PLACE_ON_REGION
                    i["obj_target"][t, obj_index[n]] = self.slot(regions[target])
            elif p.name in ("open", "close", "turnon", "turnoff"):
                for j in joints_of(self.env, target):
                    rng = INIT_OPEN[self.env.joint_kind[j]] if p.name in ("open", "turnon") else (0.0, 0.0)
                    a["joint_init"][t, j] = rng

    def _row(self, task: bddl.Task, p: bddl.Predicate, shift: float) -> dict:
        """One goal predicate as a row: kind, object, joint, and an On/In region's frame body, centre, half
        extents and opening joint (-1: none)."""
        obj_index, regions = self.obj_index, self.regions
        row = dict(kind=goals.KINDS[p.name], obj=0, joint=0, body=0, centre=(0.0, 0.0, 0.0),
                   half=(0.0, 0.0, 0.0), opens=-1)
        if p.name not in ("on", "in"):
            joints = joints_of(self.env, p.args[0])
            if not joints:
                raise SedinoError(f"{task.source}:{p.line}: {p.args[0]!r} has no joint for {p.name}")
            return row | dict(joint=joints[0])
        n, target = p.args
        if n not in obj_index:
            raise SedinoError(f"{task.source}:{p.line}: {p.name} of {n!r}; expected a movable object")
        row["obj"] = obj_index[n]
        region = task.regions.get(target)
        if target in obj_index:  # On another object: its collision box
            k = obj_index[target]
            row |= dict(body=self.env.obj_bodies[k], half=tuple(self.env.obj_half[k]))
        elif target in regions:
            r = regions[target]
            opens = self.env.joint_names.index(r.joint) if r.joint in self.env.joint_names else -1
            row |= dict(body=r.body, centre=r.centre, half=r.half, opens=opens)
        elif region is not None and region.ranges:  # a table region
            x0, y0, x1, y1 = _rect(region, shift)
            row |= dict(centre=((x0 + x1) / 2, (y0 + y1) / 2, 0.0), half=((x1 - x0) / 2, (y1 - y0) / 2, 0.0))
        elif region_owner(self.env, target) is not None:  # a region of a category outside the table
            body, half = region_owner(self.env, target)
            row |= dict(body=body, centre=(0.0, 0.0, half[2]), half=tuple(half))
        else:
            raise SedinoError(f"{task.source}:{p.line}: no region {target!r} in this scene")
        return row

    def _write(self, prefix: str, t: int, k: int, row: dict) -> None:
        a, i = self.a, self.i
        i[f"{prefix}_kind"][t, k], i[f"{prefix}_obj"][t, k] = row["kind"], row["obj"]
        i[f"{prefix}_joint"][t, k], i[f"{prefix}_body"][t, k] = row["joint"], row["body"]
        a[f"{prefix}_centre"][t, k], a[f"{prefix}_half"][t, k] = row["centre"], row["half"]

    def goals(self, t: int, task: bddl.Task, shift: float) -> None:
        """Task t's goal predicates (their kinds, objects, joints, each On/In region's frame and box), and
        the expert's plan of them."""
        if len(task.goal) > MAX_GOALS:
            raise SedinoError(
                f"{task.source}: {len(task.goal)} goal predicates; at most {MAX_GOALS} are supported"
            )
        rows = [self._row(task, p, shift) for p in task.goal]
        for g, row in enumerate(rows):
            self._write("goal", t, g, row)
        first = [r for r in rows if r["kind"] in (goals.OPEN, goals.TURNON)]
        last = [r for r in rows if r["kind"] in (goals.CLOSE, goals.TURNOFF)]
        plan = list(first)
        for r in rows:
            if r["kind"] in (goals.ON, goals.IN):
                if r["opens"] >= 0:  # into a drawer: open it first (skipped when it already is)
                    plan.append(dict(r, kind=goals.OPEN, joint=r["opens"]))
                plan.append(r)
        for k, row in enumerate(plan + last):
            self._write("plan", t, k, row)


def build_tables(env: SuiteIndex) -> tuple[LiberoTables, list[BodyRegion]]:
    """The suite's tables, and the region slots objects are placed on at reset (`obj_target` of
    PLACE_ON_REGION indexes them); a task with more than MAX_GOALS goals or a goal this scene cannot judge
    is a SedinoError naming the file and line."""
    rows = _Rows(env)
    for t, task in enumerate(env.task_list):
        shift = libero_scene.ROBOT_SHIFT.get(task.problem, 0.16)
        rows.init(t, task, shift)
        rows.goals(t, task, shift)
    max_steps = np.full(env.num_tasks, libero.MAX_STEPS[env.config.suite], np.int32)
    renamed = {"goal_body": "region_body", "goal_centre": "region_centre", "goal_half": "region_half"}
    columns = {renamed.get(k, k): jnp.asarray(v) for k, v in (rows.a | rows.i).items()}
    tables = LiberoTables(
        obj_present=jnp.asarray(rows.obj_present),
        fix_present=jnp.asarray(rows.fix_present),
        **columns,
        max_steps=jnp.asarray(max_steps),
    )
    return tables, rows.slots
