"""LIBERO's suites as a TabletopEnv: the same arm, actions, controller, cameras and State, with the scene,
initial layouts and goals read from the suite's BDDL files (libero_scene.py, libero_tables.py, goals.py).

`TabletopEnv(EnvConfig(suite="libero_goal"))` builds a LiberoEnv. A world holds one task of the suite: the
task's instances are placed from its regions (uniform in the ranges and yaw ranges, rejection of overlaps,
then the objects the init puts On/In another thing placed there), the others are parked behind the cameras.
Fixture poses are per-world model fields (body_pos / body_quat in `info`), so one compiled program steps
worlds of every task of the suite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import goals, libero, libero_scene, render, scene
from sedino_jax.sim.env import SUITE_ENVS, EnvConfig, State, TabletopEnv, yaw_quat
from sedino_jax.sim.libero_categories import category
from sedino_jax.sim.libero_tables import (
    PLACE_ON_OBJECT,
    PLACE_ON_REGION,
    PLACE_TABLE,
    build_tables,
)

CANDIDATES = 16  # rejection sampling: candidate positions drawn per instance
WORKSPACE_LO, WORKSPACE_HI = (-0.4, -0.45, 0.02), (0.4, 0.45, 0.45)


LIBERO_GOAL = EnvConfig(suite="libero_goal")


class LiberoEnv(TabletopEnv):
    def __init__(self, config: EnvConfig = LIBERO_GOAL):
        from mujoco import mjx

        libero.check_suite(config.suite)
        self._check_config(config)
        self.config = config
        self.scene_config = scene.SceneConfig(
            config.timestep, config.iterations, config.ls_iterations, config.friction
        )
        self.suite_scene = libero_scene.suite_scene(config.suite, self.scene_config)
        self.mj_model = libero_scene.build_model(config.suite, self.scene_config)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.workspace_lo, self.workspace_hi = WORKSPACE_LO, WORKSPACE_HI
        self.task_list = libero.suite_tasks(config.suite)
        self.instructions = libero.instructions(config.suite)
        self.num_tasks = len(self.task_list)
        m = self.mj_model
        self._ids(m)
        sc = self.suite_scene
        self.object_instances = tuple(n for n, _ in sc.objects)
        self.fixture_instances = tuple(n for n, _ in sc.fixtures)
        self.object_names = ("background", "table", "robot") + self.object_instances + self.fixture_instances
        self.obj_bodies = np.array([m.body(n).id for n in self.object_instances], np.int32)
        self.obj_qpos = np.array([m.jnt_qposadr[m.joint(f"{n}_joint").id] for n in self.object_instances])
        self.obj_dofs = np.array([m.jnt_dofadr[m.joint(f"{n}_joint").id] for n in self.object_instances])
        self.obj_half = np.array([category(c, False).half for _, c in sc.objects], np.float32)
        self.fix_bodies = np.array([m.body(n).id for n in self.fixture_instances], np.int32)
        self.fix_height = np.array([2 * category(c, True).half[2] for _, c in sc.fixtures], np.float32)
        self.joint_names = tuple(j for n, c in sc.fixtures for j in libero_scene.fixture_joints(n, c))
        self.joint_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in self.joint_names], np.int32)
        self.joint_is_door = np.array(["door" in j for j in self.joint_names])
        joint_ids = [m.joint(j).id for j in self.joint_names]
        self.joint_ids = np.array(joint_ids or [0], np.int32)  # (J,) for data.xaxis / data.xanchor
        self.joint_body = np.array([m.jnt_bodyid[j] for j in joint_ids] or [0], np.int32)  # (J,)
        self.joint_grip = np.array(  # (J,) the geom the fingers hold or push: handle, knob grip, door panel
            [m.geom(libero_scene.joint_grip(j)).id for j in self.joint_names] or [0], np.int32
        )
        self.joint_kind = tuple(
            "drawer" if "drawer" in j else "door" if "door" in j else "knob" for j in self.joint_names
        )
        self.geom_object = self._geom_objects(m)
        grips = libero_scene.grip_geoms(sc.fixtures)
        self.handle_geom = m.geom(grips[0]).id if grips else 0
        self.base_rgb = np.array(m.geom_rgba[:, :3], np.float32)
        mat = m.geom_matid >= 0
        self.base_rgb[mat] = m.mat_rgba[m.geom_matid[mat], :3]
        self.tables, self.place_slots = build_tables(self)  # the task tables, and the region slots of reset
        self.slot_body = np.array([r.body for r in self.place_slots] or [0], np.int32)
        self.slot_centre = np.array([r.centre for r in self.place_slots] or [(0, 0, 0)], np.float32)
        self.slot_surface = np.array([r.support_z for r in self.place_slots] or [0.0], np.float32)
        self.home_qpos = self._solve_home()

    @staticmethod
    def _check_config(config: EnvConfig) -> None:
        from sedino_jax.sim.env import CAMERAS

        if config.camera is not None and config.camera not in CAMERAS:
            raise SedinoError(
                f"unknown camera {config.camera!r}; expected one of {', '.join(CAMERAS)} or none"
            )
        render.check_ray_caster(config.ray_caster)
        h, w = config.image_size
        if not (1 <= h <= 224 and 1 <= w <= 224):
            raise SedinoError(f"image size {h}x{w} out of range; expected 1..224 per side")
        if not (np.isfinite(config.friction) and config.friction > 0):
            raise SedinoError(f"friction must be a positive number, got {config.friction}")

    def _ids(self, m) -> None:
        self.tcp_site = m.site("tcp").id
        self.gripper_body = m.body("gripper").id
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in scene.ARM_JOINTS])
        self.arm_dofs = np.array([m.jnt_dofadr[m.joint(j).id] for j in scene.ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(f"finger_{s}").id] for s in ("left", "right")])
        self.camera_id = None if self.config.camera is None else m.camera(self.config.camera).id

    def _geom_objects(self, m) -> np.ndarray:
        """(ngeom,) int32 index into `object_names` of each geom's instance (its root body's name)."""
        import mujoco

        robot = {m.body(n).id for n in ("robot_base", *scene.ARM_LINKS, "finger_left", "finger_right")}
        ids = np.zeros(m.ngeom, np.int32)
        for g in range(m.ngeom):
            body = m.geom_bodyid[g]
            while m.body_parentid[body] != 0 and body not in robot:
                body = m.body_parentid[body]
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body) or "world"
            if body in robot:
                ids[g] = self.object_names.index("robot")
            elif name in self.object_names:
                ids[g] = self.object_names.index(name)
            else:
                ids[g] = self.object_names.index("table")
        return ids

    # ---------------------------------------------------------------- per-world model
    def world_model(self, info: dict):
        """The MJX model with this world's fixture poses."""
        return self.mjx_model.replace(body_pos=info["body_pos"], body_quat=info["body_quat"])

    def sample_layout(self, task_id: jax.Array, rng: jax.Array):
        """(fixture xy (F, 2), yaw (F,), object xyz (M, 3), yaw (M,), joint q (J,)) of one world."""
        tb = self.tables
        F, M = len(self.fix_bodies), len(self.obj_bodies)
        k_fix, k_obj, k_yaw, k_joint = jax.random.split(rng, 4)
        fix_present, obj_present = tb.fix_present[task_id], tb.obj_present[task_id]
        fix_r = jnp.asarray(
            [category(c, True).half[:2] for _, c in self.suite_scene.fixtures]
            or np.zeros((0, 2)),
            jnp.float32,
        )
        fix_radius = jnp.linalg.norm(fix_r, axis=-1) * 0.8 if F else jnp.zeros((0,))
        obj_radius = jnp.linalg.norm(jnp.asarray(self.obj_half[:, :2]), axis=-1) * 0.8

        def uniform(key, rect, n):  # (n, 2) points in x_min y_min x_max y_max
            u = jax.random.uniform(key, (n, 2))
            return rect[:2] + u * (rect[2:] - rect[:2])

        placed_xy, placed_r = [], []
        fix_xy = []
        keys = jax.random.split(k_fix, max(F, 1))
        for k in range(F):
            cand = uniform(keys[k], tb.fix_rect[task_id, k], CANDIDATES)
            xy = self._pick(cand, fix_radius[k], placed_xy, placed_r)
            xy = jnp.where(fix_present[k], xy, jnp.asarray([libero_scene.PARK_X + 0.6 * k, -6.0]))
            fix_xy.append(xy)
            placed_xy.append(xy)
            placed_r.append(jnp.where(fix_present[k], fix_radius[k], 0.0))
        fix_yaw = jax.random.uniform(
            k_yaw,
            (max(F, 1),),
            minval=tb.fix_yaw[task_id, :, 0] if F else 0.0,
            maxval=tb.fix_yaw[task_id, :, 1] if F else 0.0,
        )[:F]
        k_obj_yaw, k_obj = jax.random.split(k_obj)
        obj_yaw = jax.random.uniform(
            k_obj_yaw, (M,), minval=tb.obj_yaw[task_id, :, 0], maxval=tb.obj_yaw[task_id, :, 1]
        )
        keys = jax.random.split(k_obj, M)
        obj_xy = []
        on_table = (tb.obj_place[task_id] == PLACE_TABLE) & obj_present
        for k in range(M):
            cand = uniform(keys[k], tb.obj_rect[task_id, k], CANDIDATES)
            xy = self._pick(cand, obj_radius[k], placed_xy, placed_r)
            xy = jnp.where(obj_present[k], xy, jnp.asarray([libero_scene.PARK_X + 0.3 * k, 6.0]))
            obj_xy.append(xy)
            placed_xy.append(xy)
            placed_r.append(jnp.where(on_table[k], obj_radius[k], 0.0))
        obj_xy = jnp.stack(obj_xy) if M else jnp.zeros((0, 2))
        obj_z = jnp.asarray(self.obj_half[:, 2])
        q_lo, q_hi = tb.joint_init[task_id, :, 0], tb.joint_init[task_id, :, 1]
        joint_q = q_lo + jax.random.uniform(k_joint, q_lo.shape) * (q_hi - q_lo)
        fix_xy = jnp.stack(fix_xy) if F else jnp.zeros((0, 2))
        return fix_xy, fix_yaw, jnp.concatenate([obj_xy, obj_z[:, None]], -1), obj_yaw, joint_q

    @staticmethod
    def _pick(cand: jax.Array, radius: jax.Array, placed_xy: list, placed_r: list) -> jax.Array:
        """The first candidate (K, 2) clear of every placed disc, else the one with the most clearance."""
        if not placed_xy:
            return cand[0]
        xy, r = jnp.stack(placed_xy), jnp.stack(placed_r)  # (P, 2), (P,)
        gap = jnp.linalg.norm(cand[:, None] - xy[None], axis=-1) - r[None] - radius  # (K, P)
        clearance = jnp.min(jnp.where(r[None] > 0, gap, jnp.inf), axis=1)  # (K,)
        clear = clearance > 0
        best = jnp.where(jnp.any(clear), jnp.argmax(clear), jnp.argmax(clearance))
        return cand[best]

    def _body_poses(self, fix_xy, fix_yaw):
        body_pos = jnp.asarray(self.mj_model.body_pos, jnp.float32)
        body_quat = jnp.asarray(self.mj_model.body_quat, jnp.float32)
        if len(self.fix_bodies):
            body_pos = body_pos.at[self.fix_bodies, :2].set(fix_xy)
            body_quat = body_quat.at[self.fix_bodies].set(jnp.stack([yaw_quat(y) for y in fix_yaw]))
        return body_pos, body_quat

    # ---------------------------------------------------------------- API
    def reset(self, rng: jax.Array, task_id: jax.Array | int | None = None) -> State:
        from mujoco import mjx

        self.check_task_ids(task_id)
        rng, k_task, k_layout = jax.random.split(rng, 3)
        if task_id is None:
            task_id = jax.random.randint(k_task, (), 0, self.num_tasks)
        task_id = jnp.asarray(task_id, jnp.int32)
        fix_xy, fix_yaw, obj_xyz, obj_yaw, joint_q = self.sample_layout(task_id, k_layout)
        body_pos, body_quat = self._body_poses(fix_xy, fix_yaw)
        info = {"body_pos": body_pos, "body_quat": body_quat}
        model = self.world_model(info)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.arm_qpos].set(jnp.asarray(self.home_qpos, jnp.float32))
        if len(self.joint_qpos):
            qpos = qpos.at[self.joint_qpos].set(joint_q)
        ctrl = jnp.concatenate([jnp.asarray(self.home_qpos, jnp.float32), jnp.zeros(2)])
        data = mjx.make_data(model).replace(qpos=qpos, ctrl=ctrl)
        data = self._set_objects(model, data, obj_xyz, obj_yaw)
        # stacked objects: placed on their target (an object or a fixture region) once the others stand
        tb = self.tables
        place, target = tb.obj_place[task_id], tb.obj_target[task_id]
        data = mjx.kinematics(model, data)
        qpos = data.qpos
        for k in range(len(self.obj_bodies)):
            below = target[k]
            on_obj = data.xpos[jnp.asarray(self.obj_bodies)[below]] + jnp.asarray([0.0, 0.0, 1.0]) * (
                jnp.asarray(self.obj_half[:, 2])[below] + self.obj_half[k, 2]
            )
            sb = jnp.asarray(self.slot_body)[below % len(self.slot_body)]
            surface = data.xpos[sb] + data.xmat[sb] @ jnp.concatenate(
                [
                    jnp.asarray(self.slot_centre)[below % len(self.slot_body), :2],
                    jnp.asarray(self.slot_surface)[below % len(self.slot_body)][None],
                ]
            )
            on_region = surface + jnp.asarray([0.0, 0.0, self.obj_half[k, 2] + 0.002])
            pos = jnp.where(
                place[k] == PLACE_ON_OBJECT,
                on_obj + jnp.asarray([0, 0, 0.002]),
                jnp.where(
                    place[k] == PLACE_ON_REGION, on_region, qpos[self.obj_qpos[k] : self.obj_qpos[k] + 3]
                ),
            )
            qpos = qpos.at[self.obj_qpos[k] : self.obj_qpos[k] + 3].set(pos)
        data = mjx.forward(model, data.replace(qpos=qpos))
        tcp_pos, tcp_yaw = self.tcp_pose(data)
        info.update(
            {
                "rng": rng,
                "task_id": task_id,
                "step": jnp.zeros((), jnp.int32),
                "target_pos": tcp_pos,
                "target_yaw": tcp_yaw,
                "geom_rgb": jnp.asarray(self.base_rgb),
                "success": jnp.zeros((), bool),
            }
        )
        state = State(data, {}, jnp.zeros(()), jnp.zeros(()), {"success": jnp.zeros(())}, info)
        return state.replace(obs=self.observe(state))

    def _set_objects(self, model, data, xyz, yaw):
        qpos = data.qpos
        for k in range(len(self.obj_bodies)):
            adr = int(self.obj_qpos[k])
            qpos = qpos.at[adr : adr + 3].set(xyz[k]).at[adr + 3 : adr + 7].set(yaw_quat(yaw[k]))
        return data.replace(qpos=qpos)

    # ---------------------------------------------------------------- state readers
    def object_state(self, data) -> tuple[jax.Array, jax.Array]:
        """(M, 3) positions and (M,) speeds of the movable objects."""
        pos = data.xpos[self.obj_bodies]
        vel = data.qvel[self.obj_dofs[:, None] + np.arange(3)]
        return pos, jnp.linalg.norm(vel, axis=-1)

    # the readers of the hand-written env that the rollout's privileged state (policies.encoders) reads: the
    # objects, the fixtures' positions, the first articulated joint and its grip geom
    def slot_state(self, data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(M, 3) positions, (M,) yaws, (M, 3) linear velocities of the movable objects."""
        from sedino_jax.sim.env import quat_yaw

        vel = data.qvel[self.obj_dofs[:, None] + np.arange(3)]
        return data.xpos[self.obj_bodies], quat_yaw(data.xquat[self.obj_bodies]), vel

    def receptacle_xy(self, data) -> jax.Array:
        """(F, 2) the fixtures' positions."""
        return data.xpos[self.fix_bodies, :2]

    def drawer_opening(self, data) -> jax.Array:
        """() the first articulated joint's position (0 when the suite has none)."""
        return data.qpos[self.joint_qpos[0]] if len(self.joint_qpos) else jnp.zeros(())

    def joint_state(self, data) -> jax.Array:
        """(J,) articulated joint positions (drawer openings in m, door and knob angles in rad)."""
        return data.qpos[self.joint_qpos]

    def goals_met(self, state: State) -> jax.Array:
        """(G,) bool per goal predicate of the world's task (padding goals hold)."""
        tb, t = self.tables, state.info["task_id"]
        rows = (tb.goal_kind, tb.goal_obj, tb.goal_joint, tb.region_body, tb.region_centre, tb.region_half)
        return self._predicates(state, *(column[t] for column in rows))

    def plan_met(self, state: State) -> jax.Array:
        """(P,) bool per step of the scripted expert's plan (tables.plan_*) of the world's task."""
        tb, t = self.tables, state.info["task_id"]
        rows = (tb.plan_kind, tb.plan_obj, tb.plan_joint, tb.plan_body, tb.plan_centre, tb.plan_half)
        return self._predicates(state, *(column[t] for column in rows))

    def _predicates(self, state: State, kind, obj, joint, body, centre, half) -> jax.Array:
        """(R,) bool: rows of predicates, each column (R,) (centre, half (R, 3)) as in the tables."""
        data = state.data
        pos, speed = self.object_state(data)
        q = self.joint_state(data) if len(self.joint_qpos) else jnp.zeros((1,))
        is_door = jnp.asarray(self.joint_is_door if len(self.joint_qpos) else np.zeros(1, bool))
        half_z = jnp.asarray(self.obj_half[:, 2])
        out = []
        for r in range(kind.shape[0]):
            o, b = obj[r], body[r]
            args = (data.xpos[b], data.xmat[b], centre[r], half[r])
            on = goals.on(pos[o], half_z[o], speed[o], *args)
            inside = goals.inside(pos[o], speed[o], *args)
            joint_holds = goals.joint(kind[r], q[joint[r]], is_door[joint[r]])
            out.append(
                jnp.select(
                    [kind[r] == goals.NONE, kind[r] == goals.ON, kind[r] == goals.IN],
                    [True, on, inside],
                    default=joint_holds,
                )
            )
        return jnp.stack(out)


SUITE_ENVS.update(dict.fromkeys(libero.LIBERO_SUITES, LiberoEnv))  # TabletopEnv(config) builds these
