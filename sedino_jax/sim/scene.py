"""The tabletop scene, written as MJCF by Python: a UR5e-kinematics arm with a parallel-jaw gripper, a table,
movable objects (two bowls, a mug, two boxes) and receptacles (a plate, a basket, a cabinet with a drawer).

Design choices that keep MJX fast and the grasp honest:
- every collision geom is a primitive and collisions come only from explicit `<pair>`s: finger capsules vs.
  the movable objects' collision boxes, the drawer handle and the table plane; the objects against the table
  plane. The arm links, the plate, the basket walls and the cabinet are visual only (no contact rows), so
  receptacles are judged by geometric containment, and objects placed on them rest on the table plane.
- the grasp is a real friction grasp: two capsule fingers on slide joints squeeze the object with a
  force-limited position servo; there is no weld or attachment.
- render-visible geoms are boxes, capsules, spheres, ellipsoids and planes (`mjx.ray` has no cylinders).
- the table top is the plane z = 0; receptacles are mocap bodies so that a reset can move them per world.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from sedino_jax.sim.mjcf import COLLISION_GROUP, RENDER_GROUP, bowl, look_at, vec, vis

# UR5e kinematics (Universal Robots' DH table): d1, a2, a3, d4, d5, d6 in metres.
UR5E_D1, UR5E_A2, UR5E_A3, UR5E_D4, UR5E_D5, UR5E_D6 = 0.1625, 0.425, 0.3922, 0.1333, 0.0997, 0.0996
# The shoulder and elbow offsets along the joint axes (sum = d4), as in UR's link drawings.
UR5E_SHOULDER_OFFSET, UR5E_ELBOW_OFFSET = 0.138, 0.131

ROBOT_BASE = (-0.5, 0.0, 0.0)
ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# the arm's bodies from the first joint to the gripper, in chain order
ARM_LINKS = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
    "gripper",
)
FINGER_OPEN_HALF_GAP = 0.055  # finger-centre distance from the gripper axis when fully open (m)
FINGER_RADIUS = 0.008
FINGER_HALF_LENGTH = 0.02
FINGER_FORCE = 15.0  # squeeze force limit per finger (N)

# Movable objects: name -> (category, collision half-sizes of their box hull, mass).
MOVABLE = {
    "bowl_1": ("bowl", (0.032, 0.032, 0.02), 0.08),
    "bowl_2": ("bowl", (0.032, 0.032, 0.02), 0.08),
    "mug": ("mug", (0.028, 0.028, 0.035), 0.08),
    "box_1": ("box", (0.024, 0.024, 0.03), 0.08),
    "box_2": ("box", (0.02, 0.03, 0.025), 0.08),
}
# Static receptacles, moved per world through their mocap bodies.
PLATE_RADIUS = 0.075
BASKET_HALF = (0.09, 0.12)  # inner half extents (x, y)
BASKET_WALL_HEIGHT = 0.05
CABINET_HALF = (0.09, 0.13, 0.09)  # outer half extents of the carcass (x depth, y width, z height)
DRAWER_TRAVEL = 0.16
DRAWER_Z = 0.07  # height of the drawer's centre
RECEPTACLES = ("plate", "basket", "cabinet")
MOCAP_RECEPTACLES = ("plate", "basket")
CABINET_POS = (0.2, 0.24)  # fixed, as LIBERO's fixtures

OBJECT_NAMES = ("background", "table", "robot") + tuple(MOVABLE) + RECEPTACLES

COLOURS = {
    "black": (0.12, 0.12, 0.13),
    "white": (0.92, 0.92, 0.90),
    "red": (0.85, 0.15, 0.12),
    "green": (0.20, 0.65, 0.25),
    "blue": (0.15, 0.35, 0.85),
    "yellow": (0.95, 0.80, 0.15),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.55, 0.25, 0.70),
    "pink": (0.95, 0.55, 0.70),
    "brown": (0.50, 0.32, 0.18),
    "grey": (0.55, 0.55, 0.58),
}



def _movable_body(name: str) -> str:
    category, half, mass = MOVABLE[name]
    hull = (
        f'<geom name="{name}_hull" type="box" size="{vec(*half)}" mass="{mass}" contype="0" conaffinity="0" '
        f'group="{COLLISION_GROUP}" rgba="1 1 1 0"/>'
    )
    if category == "bowl":
        visual = bowl(name, half)
    elif category == "mug":
        r, _, hz = half
        visual = "\n".join(
            [
                vis(
                    f"{name}_body",
                    "capsule",
                    (0.2, 0.2, 0.2),
                    size=vec(r, hz - r * 0.5),
                    pos=vec(0, 0, r * 0.1),
                ),
                vis(
                    f"{name}_handle",
                    "box",
                    (0.2, 0.2, 0.2),
                    size=vec(0.012, 0.005, hz * 0.6),
                    pos=vec(r + 0.008, 0, 0),
                ),
            ]
        )
    else:
        visual = vis(f"{name}_visual", "box", (0.2, 0.2, 0.2), size=vec(*half))
    # The hull is the collision geom and also carries the mass; the visual geoms are massless.
    return f'<body name="{name}" pos="0 0 {half[2]}"><freejoint name="{name}_joint"/>{hull}\n{visual}</body>'


def _cabinet() -> str:
    """A cabinet facing the robot (-x) whose drawer slides out along -x; only its handle takes contacts."""
    hx, hy, hz = CABINET_HALF
    wood, dark = COLOURS["brown"], (0.35, 0.22, 0.12)
    t = 0.008  # panel half-thickness
    parts = [
        vis("cabinet_top", "box", wood, size=vec(hx, hy, t), pos=vec(0, 0, 2 * hz - t)),
        vis("cabinet_left", "box", wood, size=vec(hx, t, hz), pos=vec(0, hy - t, hz)),
        vis("cabinet_right", "box", wood, size=vec(hx, t, hz), pos=vec(0, -hy + t, hz)),
        vis("cabinet_back", "box", wood, size=vec(t, hy, hz), pos=vec(hx - t, 0, hz)),
    ]
    dz = DRAWER_Z
    drawer = [
        f'<body name="drawer" pos="0 0 {dz}">',
        f'<joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {DRAWER_TRAVEL}" limited="true" '
        'damping="4" armature="0.05"/>',
        '<inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>',
        vis("drawer_front", "box", dark, size=vec(t, hy - 2 * t, 0.05), pos=vec(-hx + t, 0, 0)),
        vis("drawer_floor", "box", wood, size=vec(hx - 2 * t, hy - 2 * t, t), pos=vec(0, 0, -0.045)),
        # handle: a vertical bar standing off the front, gripped from above between the fingers
        (
            f'<geom name="drawer_handle" type="box" size="0.008 0.008 0.025" pos="{-hx - 0.025} 0 0.0" '
            f'rgba="{vec(*COLOURS["grey"], 1)}" contype="0" conaffinity="0" group="{RENDER_GROUP}"/>'
        ),
        vis(
            "drawer_handle_arm",
            "box",
            COLOURS["grey"],
            size=vec(0.012, 0.005, 0.005),
            pos=vec(-hx - 0.008, 0, 0.02),
        ),
        "</body>",
    ]
    return "\n".join(parts + drawer)


def _basket() -> str:
    hx, hy = BASKET_HALF
    h, t = BASKET_WALL_HEIGHT / 2, 0.006
    wicker = (0.70, 0.55, 0.35)
    return "\n".join(
        [
            vis("basket_floor", "box", (0.6, 0.46, 0.28), size=vec(hx, hy, 0.002), pos=vec(0, 0, 0.002)),
            vis("basket_wall_px", "box", wicker, size=vec(t, hy + t, h), pos=vec(hx + t, 0, h)),
            vis("basket_wall_nx", "box", wicker, size=vec(t, hy + t, h), pos=vec(-hx - t, 0, h)),
            vis("basket_wall_py", "box", wicker, size=vec(hx, t, h), pos=vec(0, hy + t, h)),
            vis("basket_wall_ny", "box", wicker, size=vec(hx, t, h), pos=vec(0, -hy - t, h)),
        ]
    )


def _arm() -> str:
    """UR5e links as capsules (visual), position-servoed joints, and the parallel-jaw gripper."""
    grey, blue, dark = (0.75, 0.77, 0.80), (0.30, 0.55, 0.80), (0.15, 0.15, 0.17)
    so, eo = UR5E_SHOULDER_OFFSET, UR5E_ELBOW_OFFSET
    wrist_offset = UR5E_D4 - so + eo  # y offset to wrist_2 so that the total y offset equals d4
    joint = 'type="hinge" damping="2" armature="0.1"'
    f = FINGER_OPEN_HALF_GAP
    finger_geom = (
        f'type="capsule" size="{FINGER_RADIUS} {FINGER_HALF_LENGTH}" rgba="{vec(*dark, 1)}" '
        f'contype="0" conaffinity="0" group="{RENDER_GROUP}" mass="0.05"'
    )
    return f"""
<body name="robot_base" pos="{vec(*ROBOT_BASE)}">
  {vis("base_geom", "capsule", dark, size=vec(0.07, 0.03), pos=vec(0, 0, 0.04))}
  <body name="shoulder_link" gravcomp="1" pos="0 0 {UR5E_D1}">
    <inertial pos="0 0 0" mass="3.7" diaginertia="0.0103 0.0103 0.0067"/>
    <joint name="shoulder_pan" axis="0 0 1" {joint}/>
    {vis("shoulder_geom", "capsule", blue, fromto=vec(0, 0, -0.07, 0, 0, 0.03), size="0.06")}
    <body name="upper_arm_link" gravcomp="1" pos="0 {so} 0" quat="1 0 1 0">
      <inertial pos="0 0 0.2125" mass="8.393" diaginertia="0.133 0.133 0.0151"/>
      <joint name="shoulder_lift" axis="0 1 0" {joint}/>
      {vis("upper_arm_geom", "capsule", grey, fromto=vec(0, 0, 0, 0, 0, UR5E_A2), size="0.05")}
      {vis("shoulder_knuckle", "capsule", blue, fromto=vec(0, -0.06, 0, 0, 0.03, 0), size="0.058")}
      <body name="forearm_link" gravcomp="1" pos="0 {-eo} {UR5E_A2}">
        <inertial pos="0 0 0.196" mass="2.275" diaginertia="0.0312 0.0312 0.004"/>
        <joint name="elbow" axis="0 1 0" {joint}/>
        {vis("forearm_geom", "capsule", grey, fromto=vec(0, 0, 0, 0, 0, UR5E_A3), size="0.04")}
        {vis("elbow_knuckle", "capsule", blue, fromto=vec(0, -0.02, 0, 0, 0.07, 0), size="0.05")}
        <body name="wrist_1_link" gravcomp="1" pos="0 0 {UR5E_A3}" quat="1 0 1 0">
          <inertial pos="0 0.127 0" mass="1.219" diaginertia="0.0026 0.0026 0.0021"/>
          <joint name="wrist_1" axis="0 1 0" {joint}/>
          {
        vis("wrist_1_geom", "capsule", blue, fromto=vec(0, -0.02, 0, 0, wrist_offset + 0.03, 0), size="0.04")
    }
          <body name="wrist_2_link" gravcomp="1" pos="0 {wrist_offset} 0">
            <inertial pos="0 0 0.1" mass="1.219" diaginertia="0.0026 0.0026 0.0021"/>
            <joint name="wrist_2" axis="0 0 1" {joint}/>
            {vis("wrist_2_geom", "capsule", blue, fromto=vec(0, 0, 0.02, 0, 0, UR5E_D5 + 0.03), size="0.038")}
            <body name="wrist_3_link" gravcomp="1" pos="0 0 {UR5E_D5}">
              <inertial pos="0 0.07 0" mass="0.1889" diaginertia="0.0001 0.0001 0.0001"/>
              <joint name="wrist_3" axis="0 1 0" {joint}/>
              {vis("wrist_3_geom", "capsule", grey, fromto=vec(0, 0.03, 0, 0, UR5E_D6, 0), size="0.035")}
              <body name="gripper" gravcomp="1" pos="0 {UR5E_D6} 0" quat="-1 1 0 0">
                <inertial pos="0 0 0.05" mass="0.6" diaginertia="0.001 0.001 0.001"/>
                {vis("palm", "box", dark, size=vec(0.025, f + 0.015, 0.015), pos=vec(0, 0, 0.075))}
                {vis("coupling", "capsule", grey, fromto=vec(0, 0, 0.0, 0, 0, 0.06), size="0.035")}
                <camera name="wrist" pos="0.06 0 0.05" xyaxes="0 1 0 1 0 0.3" fovy="80"/>
                <site name="tcp" pos="0 0 0.135" size="0.005" rgba="1 0 0 0"/>
                <body name="finger_left" gravcomp="1" pos="0 {f} 0.135">
                  <joint name="finger_left" type="slide" axis="0 -1 0" range="0 {f}" damping="3"
                         armature="0.02"/>
                  <geom name="finger_left_pad" {finger_geom}/>
                  {
        vis("finger_left_knuckle", "box", dark, size=vec(0.012, 0.008, 0.035), pos=vec(0, 0.004, -0.045))
    }
                </body>
                <body name="finger_right" gravcomp="1" pos="0 {-f} 0.135">
                  <joint name="finger_right" type="slide" axis="0 1 0" range="0 {f}" damping="3"
                         armature="0.02"/>
                  <geom name="finger_right_pad" {finger_geom}/>
                  {
        vis("finger_right_knuckle", "box", dark, size=vec(0.012, 0.008, 0.035), pos=vec(0, -0.004, -0.045))
    }
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Physics settings. `timestep * n_substeps` is the control period. `friction` is the sliding friction of
    the finger pads against the objects and the drawer handle (EnvConfig.friction sets it)."""

    timestep: float = 0.01
    iterations: int = 4
    ls_iterations: int = 8
    friction: float = 1.5


def scene_xml(config: SceneConfig = SceneConfig()) -> str:
    """The whole scene as an MJCF string."""
    table_rgb, floor_rgb = (0.78, 0.68, 0.55), (0.35, 0.36, 0.40)
    movable = "\n".join(_movable_body(name) for name in MOVABLE)
    pairs = []
    fr = vec(config.friction, config.friction, 0.005, 0.0001, 0.0001)
    for name in MOVABLE:
        pairs.append(
            f'<pair geom1="table_plane" geom2="{name}_hull" condim="3" friction="1 1 0.005 0.0001 0.0001"/>'
        )
        for side in ("left", "right"):
            pairs.append(f'<pair geom1="finger_{side}_pad" geom2="{name}_hull" condim="3" friction="{fr}"/>')
    for side in ("left", "right"):
        pairs.append(f'<pair geom1="finger_{side}_pad" geom2="drawer_handle" condim="3" friction="{fr}"/>')
        pairs.append(f'<pair geom1="table_plane" geom2="finger_{side}_pad" condim="1"/>')
    arm_actuators = "\n".join(
        f'<position name="{j}" joint="{j}" kp="{kp}" kv="{kv}" ctrlrange="-6.2832 6.2832" '
        f'forcerange="-{fmax} {fmax}"/>'
        for j, kp, kv, fmax in zip(
            ARM_JOINTS,
            (2000, 2000, 1500, 500, 500, 500),
            (200, 200, 150, 50, 50, 50),
            (150, 150, 150, 28, 28, 28),
            strict=False,
        )
    )
    agent_pos, agent_target = (0.62, 0.0, 0.58), (-0.08, 0.0, 0.0)
    side_pos = (0.35, -0.75, 0.55)
    return f"""<mujoco model="sedino_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep}" iterations="{config.iterations}" ls_iterations="{config.ls_iterations}"
          integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <!-- at least one material: mjx.ray (mujoco-mjx 3.17) fails inside jit for a model without any -->
    <material name="table_material" rgba="{vec(*table_rgb, 1)}"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0.3 -0.3 2.0" dir="-0.2 0.2 -1" directional="true"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 -0.75" rgba="{vec(*floor_rgb, 1)}" contype="0"
          conaffinity="0" group="{RENDER_GROUP}"/>
    <geom name="table_top" type="box" size="0.55 0.75 0.02" pos="-0.05 0 -0.02" material="table_material"
          contype="0" conaffinity="0" group="{RENDER_GROUP}"/>
    <geom name="table_plane" type="plane" size="0 0 0.1" rgba="1 1 1 0" contype="0" conaffinity="0"
          group="{COLLISION_GROUP}"/>
    <camera name="agentview" pos="{vec(*agent_pos)}" xyaxes="{look_at(agent_pos, agent_target)}" fovy="55"/>
    <camera name="sideview" pos="{vec(*side_pos)}" xyaxes="{look_at(side_pos, (0.0, 0.0, 0.05))}" fovy="55"/>
    {_arm()}
    {movable}
    <body name="plate" mocap="true" pos="0 0 0">
      {vis("plate_geom", "ellipsoid", COLOURS["white"], size=vec(PLATE_RADIUS, PLATE_RADIUS, 0.006))}
      {vis("plate_rim", "ellipsoid", (0.8, 0.8, 0.78), size=vec(0.05, 0.05, 0.0075))}
    </body>
    <body name="basket" mocap="true" pos="0 0 0">{_basket()}</body>
    <!-- a static body, not mocap: MJX's kinematics does not carry a mocap body's pose to its children -->
    <body name="cabinet" pos="{vec(*CABINET_POS, 0)}">{_cabinet()}</body>
  </worldbody>
  <contact>
    {chr(10).join(pairs)}
  </contact>
  <actuator>
    {arm_actuators}
    <position name="finger_left" joint="finger_left" kp="800" kv="20" ctrlrange="0 {FINGER_OPEN_HALF_GAP}"
              forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    <position name="finger_right" joint="finger_right" kp="800" kv="20" ctrlrange="0 {FINGER_OPEN_HALF_GAP}"
              forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
  </actuator>
</mujoco>"""


@lru_cache(maxsize=4)
def build_model(config: SceneConfig = SceneConfig()):
    """The compiled `mujoco.MjModel` of the scene (cached per config)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(scene_xml(config))


def geom_object_ids(model) -> np.ndarray:
    """(ngeom,) int32: the index into OBJECT_NAMES of the object each geom belongs to (segmentation ids)."""
    import mujoco

    ids = np.zeros(model.ngeom, np.int32)
    robot_bodies = {
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        for n in ("robot_base", *ARM_LINKS, "finger_left", "finger_right")
    }
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while model.body_parentid[body] != 0 and body not in robot_bodies:
            body = model.body_parentid[body]
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or "world"
        if body in robot_bodies:
            ids[g] = OBJECT_NAMES.index("robot")
        elif name in OBJECT_NAMES:
            ids[g] = OBJECT_NAMES.index(name)
        else:  # world geoms: the table and the floor
            ids[g] = OBJECT_NAMES.index("table")
    return ids
