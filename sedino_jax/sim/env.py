"""The environment, MuJoCo Playground style: `reset(rng) -> State` and `step(state, action) -> State` are pure
functions of one world; batch them with `jax.vmap` (see wrappers.py for auto-reset and episode limits).

Action (ACTION_SIZE,) = (5,), clipped to [-1, 1]: end-effector delta position (x, y, z), delta yaw, gripper
(-1 open, 1 shut). `env.action_size` and `env.observation_spec` describe one world's action and observation.
A differential-IK controller inside `step` turns the integrated end-effector target (position, yaw, gripper
pointing down) into joint position targets for the arm's position servos, once per control period; the
physics then runs `n_substeps` MJX steps.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import render, scene, tasks, xla

CAMERAS = ("agentview", "wrist", "sideview")
HOME_TCP = (-0.17, 0.0, 0.25)
ACTION_SIZE = 5  # dx, dy, dz, dyaw, gripper
PROPRIO_SIZE = 6 + len(scene.ARM_JOINTS)  # TCP position, sin/cos yaw, gripper opening, arm joints


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    suite: str = "spatial"
    ctrl_dt: float = 0.05  # 20 Hz, as LIBERO
    timestep: float = 0.01
    iterations: int = 4
    ls_iterations: int = 8
    pos_scale: float = 0.025  # metres per step at |action| = 1
    yaw_scale: float = 0.15  # radians per step at |action| = 1
    camera: str | None = None  # None: proprioception only; else render this camera every step
    image_size: tuple[int, int] = (64, 64)  # (height, width)
    ray_caster: str = "fused"  # a key of render.RAY_CASTERS ("mjx": mjx.ray per pixel, the slow reference)
    workspace_lo: tuple = (-0.35, -0.42, 0.02)
    workspace_hi: tuple = (0.3, 0.42, 0.4)
    friction: float = 1.5  # sliding friction of the finger pads on the objects and the drawer handle

    @property
    def n_substeps(self) -> int:
        return max(1, round(self.ctrl_dt / self.timestep))


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class State:
    """One world: MJX data, observation dict, reward, done flag, metrics and bookkeeping `info`."""

    data: Any
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict

    def replace(self, **changes) -> State:
        return dataclasses.replace(self, **changes)


def _rot_z(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


# Gripper pointing down with its finger axis (local y) along world y at yaw 0: columns are local x, y, z.
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]).T


def gripper_yaw(xmat: jax.Array) -> jax.Array:
    """Yaw of the finger axis (the gripper's local y) in the world xy plane; 0 when it is along world y."""
    y_axis = xmat[:, 1]
    return jnp.arctan2(-y_axis[0], y_axis[1])


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def quat_yaw(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# suite -> the TabletopEnv subclass that builds its worlds; LIBERO's suites are registered by
# sim/libero_env.py (imported with the package), so this module needs no import of its subclasses
SUITE_ENVS: dict[str, type] = {}


class TabletopEnv:
    """A suite of language-instructed tabletop tasks. Per-world functions; compose with jax.vmap / jax.jit.
    A LIBERO suite (`libero_spatial`, ...) builds a `libero_env.LiberoEnv`, a subclass read from BDDL."""

    def __new__(cls, config: EnvConfig = EnvConfig()):
        if cls is TabletopEnv and config.suite in SUITE_ENVS:
            return super().__new__(SUITE_ENVS[config.suite])
        return super().__new__(cls)

    def __init__(self, config: EnvConfig = EnvConfig()):
        from mujoco import mjx

        if config.camera is not None and config.camera not in CAMERAS:
            raise SedinoError(
                f"unknown camera {config.camera!r}; expected one of {', '.join(CAMERAS)} or none"
            )
        render.check_ray_caster(config.ray_caster)
        h, w = config.image_size
        if not (1 <= h <= 224 and 1 <= w <= 224):
            raise SedinoError(f"image size {h}x{w} out of range; expected 1..224 per side")
        self.config = config
        self.workspace_lo, self.workspace_hi = config.workspace_lo, config.workspace_hi
        if not (np.isfinite(config.friction) and config.friction > 0):
            raise SedinoError(f"friction must be a positive number, got {config.friction}")
        self.scene_config = scene.SceneConfig(
            config.timestep, config.iterations, config.ls_iterations, config.friction
        )
        self.mj_model = scene.build_model(self.scene_config)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.tables = tasks.suite_tables(config.suite)
        self.task_list = tasks.suite_tasks(config.suite)
        self.instructions = [t.instruction for t in self.task_list]
        self.num_tasks = len(self.task_list)
        m = self.mj_model
        name = lambda kind, n: m.__getattribute__(kind)(n).id  # noqa: E731
        self.tcp_site = name("site", "tcp")
        self.gripper_body = name("body", "gripper")
        self.arm_qpos = np.array([m.jnt_qposadr[name("joint", j)] for j in scene.ARM_JOINTS])
        self.arm_dofs = np.array([m.jnt_dofadr[name("joint", j)] for j in scene.ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[name("joint", f"finger_{s}")] for s in ("left", "right")])
        self.drawer_qpos = int(m.jnt_qposadr[name("joint", "drawer_slide")])
        self.slot_bodies = np.array([name("body", s) for s in tasks.SLOTS])
        self.slot_qpos = np.array([m.jnt_qposadr[name("joint", f"{s}_joint")] for s in tasks.SLOTS])
        self.slot_dofs = np.array([m.jnt_dofadr[name("joint", f"{s}_joint")] for s in tasks.SLOTS])
        self.receptacle_mocap = np.array([m.body_mocapid[name("body", r)] for r in scene.MOCAP_RECEPTACLES])
        self.handle_geom = name("geom", "drawer_handle")
        self.camera_id = None if config.camera is None else name("camera", config.camera)
        self.geom_object = scene.geom_object_ids(m)
        # per-geom colour table; a world recolours the geoms of its movable slots
        self.base_rgb = np.array(m.geom_rgba[:, :3], np.float32)
        mat = m.geom_matid >= 0
        self.base_rgb[mat] = m.mat_rgba[m.geom_matid[mat], :3]
        slot_of_geom = np.full(m.ngeom, -1)
        for k, body in enumerate(self.slot_bodies):
            slot_of_geom[m.geom_bodyid == body] = k
        self.slot_of_geom = slot_of_geom
        self.home_qpos = self._solve_home()

    # ---------------------------------------------------------------- spaces
    @property
    def action_size(self) -> int:
        """Length of one world's action: dx, dy, dz, dyaw, gripper."""
        return ACTION_SIZE

    @property
    def observation_spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        """One world's observation: `proprio` (12,) float32, and with a camera configured `rgb` (H, W, 3)
        uint8, `depth` (H, W) float32 and `segmentation` (H, W) int32."""
        spec = {"proprio": jax.ShapeDtypeStruct((PROPRIO_SIZE,), jnp.float32)}
        if self.camera_id is not None:
            h, w = self.config.image_size
            spec["rgb"] = jax.ShapeDtypeStruct((h, w, 3), jnp.uint8)
            spec["depth"] = jax.ShapeDtypeStruct((h, w), jnp.float32)
            spec["segmentation"] = jax.ShapeDtypeStruct((h, w), jnp.int32)
        return spec

    def check_task_ids(self, task_id) -> None:
        """SedinoError for a concrete task id (or array of them) outside 0..num_tasks-1; traced ids (inside
        jit/vmap) cannot be read and pass unchecked."""
        if task_id is None or isinstance(task_id, jax.core.Tracer):
            return
        ids = np.asarray(task_id)
        if not np.issubdtype(ids.dtype, np.integer):
            raise SedinoError(f"task ids must be integers, got dtype {ids.dtype}")
        bad = ids[(ids < 0) | (ids >= self.num_tasks)]
        if bad.size:
            raise SedinoError(
                f"task id {int(bad.flat[0])} out of range for suite {self.config.suite!r}; "
                f"expected 0..{self.num_tasks - 1}"
            )

    # ---------------------------------------------------------------- kinematics helpers
    def _solve_home(self) -> np.ndarray:
        """Arm joint angles putting the TCP at HOME_TCP pointing down (damped least squares on CPU MuJoCo)."""
        import mujoco

        m, d = self.mj_model, None
        d = mujoco.MjData(m)
        q = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(200):
            d.qpos[self.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, self.tcp_site)
            err = np.concatenate(
                [
                    np.asarray(HOME_TCP) - d.site_xpos[self.tcp_site],
                    _rot_error_np(d.site_xmat[self.tcp_site].reshape(3, 3), R_DOWN),
                ]
            )
            jac = np.concatenate([jacp, jacr])[:, self.arm_dofs]
            q = q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        return q

    def tcp_pose(self, data) -> tuple[jax.Array, jax.Array]:
        """(3,) TCP position and () yaw."""
        return data.site_xpos[self.tcp_site], gripper_yaw(data.site_xmat[self.tcp_site])

    def ik(self, data, target_pos: jax.Array, target_yaw: jax.Array) -> jax.Array:
        """(6,) arm joint targets moving the TCP towards the target pose (one damped least-squares step)."""
        from mujoco import mjx

        pos, xmat = data.site_xpos[self.tcp_site], data.site_xmat[self.tcp_site]
        desired = _rot_z(target_yaw) @ jnp.asarray(R_DOWN)
        err_rot = 0.5 * jnp.sum(jnp.cross(xmat.T, desired.T), axis=0)
        err = jnp.concatenate([target_pos - pos, err_rot])
        jacp, jacr = mjx._src.support.jac(self.mjx_model, data, pos, self.gripper_body)
        jac = jnp.concatenate([jacp.T, jacr.T])[:, self.arm_dofs]  # (6, 6)
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-3 * jnp.eye(6), err)
        return data.qpos[self.arm_qpos] + jnp.clip(dq, -0.3, 0.3)

    # ---------------------------------------------------------------- state readers
    def slot_state(self, data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(S, 3) positions, (S,) yaws, (S, 3) linear velocities of the movable objects."""
        pos = data.xpos[self.slot_bodies]
        yaw = quat_yaw(data.xquat[self.slot_bodies])
        vel = data.qvel[self.slot_dofs[:, None] + np.arange(3)]
        return pos, yaw, vel

    def receptacle_xy(self, data) -> jax.Array:
        """(R, 2): the plate and basket (mocap bodies), then the fixed cabinet."""
        cabinet = jnp.asarray([scene.CABINET_POS], jnp.float32)
        return jnp.concatenate([data.mocap_pos[self.receptacle_mocap, :2], cabinet])

    def drawer_opening(self, data) -> jax.Array:
        return data.qpos[self.drawer_qpos]

    def goals_met(self, state: State) -> jax.Array:
        pos, _, vel = self.slot_state(state.data)
        return tasks.goals_met(
            self.tables,
            state.info["task_id"],
            pos,
            vel,
            self.receptacle_xy(state.data),
            self.drawer_opening(state.data),
        )

    def world_model(self, info: dict):
        """The MJX model a world steps with (LiberoEnv places its fixtures per world)."""
        return self.mjx_model

    # ---------------------------------------------------------------- API
    def reset(self, rng: jax.Array, task_id: jax.Array | int | None = None) -> State:
        """A fresh world of task `task_id` (0..num_tasks-1; None draws one) with a layout drawn from `rng`."""
        from mujoco import mjx

        self.check_task_ids(task_id)
        rng, k_task, k_layout = jax.random.split(rng, 3)
        if task_id is None:
            task_id = jax.random.randint(k_task, (), 0, self.num_tasks)
        task_id = jnp.asarray(task_id, jnp.int32)
        layout = tasks.sample_layout(self.tables, task_id, k_layout)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.arm_qpos].set(jnp.asarray(self.home_qpos, jnp.float32))
        rest_z = jnp.asarray([h[2] for _, h, _ in scene.MOVABLE.values()])
        for k in range(len(tasks.SLOTS)):
            adr = int(self.slot_qpos[k])
            qpos = qpos.at[adr : adr + 3].set(jnp.concatenate([layout.slot_xy[k], rest_z[k : k + 1]]))
            qpos = qpos.at[adr + 3 : adr + 7].set(yaw_quat(layout.slot_yaw[k]))
        qpos = qpos.at[self.drawer_qpos].set(layout.drawer)
        mocap_pos = (
            jnp.zeros((self.mj_model.nmocap, 3))
            .at[self.receptacle_mocap, :2]
            .set(layout.receptacle_xy[: len(self.receptacle_mocap)])
        )
        ctrl = jnp.concatenate([jnp.asarray(self.home_qpos, jnp.float32), jnp.zeros(2)])
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos, mocap_pos=mocap_pos, ctrl=ctrl)
        data = mjx.forward(self.mjx_model, data)
        slot_rgb = jnp.where(
            jnp.asarray(self.slot_of_geom >= 0)[:, None],
            layout.colours[jnp.asarray(np.maximum(self.slot_of_geom, 0))],
            self.base_rgb,
        )
        tcp_pos, tcp_yaw = self.tcp_pose(data)
        info = {
            "rng": rng,
            "task_id": task_id,
            "step": jnp.zeros((), jnp.int32),
            "target_pos": tcp_pos,
            "target_yaw": tcp_yaw,
            "geom_rgb": slot_rgb,  # (ngeom, 3)
            "success": jnp.zeros((), bool),
        }
        state = State(data, {}, jnp.zeros(()), jnp.zeros(()), {"success": jnp.zeros(())}, info)
        return state.replace(obs=self.observe(state))

    def step(self, state: State, action: jax.Array) -> State:
        """One control period of one world; `action` (5,) is clipped to [-1, 1]."""
        from mujoco import mjx

        if jnp.shape(action) != (ACTION_SIZE,):  # shapes are static: checked under jit and vmap too
            raise SedinoError(
                f"action of shape {tuple(jnp.shape(action))} for one world; expected ({ACTION_SIZE},) "
                "(dx, dy, dz, dyaw, gripper), or (N, 5) through jax.vmap / VmapWrapper"
            )
        cfg, info, data = self.config, state.info, state.data
        action = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        tcp_pos, _ = self.tcp_pose(data)
        target = info["target_pos"] + action[:3] * cfg.pos_scale
        target = jnp.clip(target, jnp.asarray(self.workspace_lo), jnp.asarray(self.workspace_hi))
        target = tcp_pos + jnp.clip(target - tcp_pos, -0.06, 0.06)  # no wind-up when the arm is held back
        yaw = jnp.clip(info["target_yaw"] + action[3] * cfg.yaw_scale, -np.pi / 2, np.pi / 2)
        arm_ctrl = self.ik(data, target, yaw)
        finger_ctrl = (action[4] + 1.0) * 0.5 * scene.FINGER_OPEN_HALF_GAP  # 0 open .. max closed
        data = data.replace(ctrl=jnp.concatenate([arm_ctrl, jnp.stack([finger_ctrl, finger_ctrl])]))
        model = self.world_model(info)
        data = jax.lax.fori_loop(0, cfg.n_substeps, lambda _, d: mjx.step(model, d), data)
        info = dict(info, step=info["step"] + 1, target_pos=target, target_yaw=yaw)
        state = state.replace(data=data, info=info)
        success = jnp.all(self.goals_met(state))
        info["success"] = success
        obs = self.observe(state)
        return state.replace(
            obs=obs,
            reward=success.astype(jnp.float32),
            done=success.astype(jnp.float32),
            metrics={"success": success.astype(jnp.float32)},
            info=info,
        )

    def observe(self, state: State) -> dict:
        """proprio (12,) = TCP position, sin/cos yaw, gripper opening (0..1), arm joints; optional images."""
        data = state.data
        tcp_pos, tcp_yaw = self.tcp_pose(data)
        opening = 1.0 - jnp.mean(data.qpos[self.finger_qpos]) / scene.FINGER_OPEN_HALF_GAP
        proprio = jnp.concatenate(
            [tcp_pos, jnp.stack([jnp.sin(tcp_yaw), jnp.cos(tcp_yaw), opening]), data.qpos[self.arm_qpos]]
        )
        obs = {"proprio": proprio}
        if self.camera_id is not None:
            cfg = self.config
            obs.update(
                render.render(
                    self, data, self.camera_id, cfg.image_size, state.info["geom_rgb"], cfg.ray_caster
                )
            )
        return obs


RENDER_CHUNK = 8  # worlds per call of the reset renderer: one compiled program serves every count


@functools.lru_cache(maxsize=8)
def _reset_renderer(suite: str, camera: str, size: int) -> Any:
    """jit(vmap(seed, index -> reset world (seed, task index % tasks), its obs images)), built and compiled
    once per setting."""
    env = TabletopEnv(EnvConfig(suite=suite, camera=camera, image_size=(size, size)))

    def one(seed, index):
        state = env.reset(jax.random.PRNGKey(seed), index % env.num_tasks)
        return {"rgb": state.obs["rgb"], "segmentation": state.obs["segmentation"]}

    return xla.jit(jax.vmap(one))


def reset_renders(suite: str, camera: str, size: int, seeds: Any, indices: Any) -> dict[str, np.ndarray]:
    """World k = `reset(PRNGKey(seeds[k]), task indices[k] % tasks)` of `suite`, seen from `camera`:
    {"rgb": (N, S, S, 3) uint8, "segmentation": (N, S, S) int32 object ids}. The worlds go through in chunks
    of RENDER_CHUNK (the last one padded), so the segmentation datasets and the trainer's sim captions share
    one compiled program per (suite, camera, size)."""
    seeds, indices = np.asarray(seeds, np.int32), np.asarray(indices, np.int32)
    run = _reset_renderer(suite, camera, int(size))
    parts = []
    for start in range(0, len(seeds), RENDER_CHUNK):
        chunk = slice(start, start + RENDER_CHUNK)
        n = len(seeds[chunk])
        pad = RENDER_CHUNK - n
        out = run(np.pad(seeds[chunk], (0, pad), mode="edge"), np.pad(indices[chunk], (0, pad), mode="edge"))
        parts.append({k: np.asarray(v)[:n] for k, v in out.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in ("rgb", "segmentation")}


def _rot_error_np(current: np.ndarray, desired: np.ndarray) -> np.ndarray:
    return 0.5 * np.sum(np.cross(current.T, desired.T), axis=0)
