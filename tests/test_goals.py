"""The BDDL goal predicates (sim/goals.py) on constructed states, against hand computations."""

from __future__ import annotations

import numpy as np
import pytest

from sedino_jax.sim import goals


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


EYE = np.eye(3, dtype=np.float32)
PLATE = dict(
    frame_pos=np.array([0.2, 0.1, 0.008], np.float32),
    frame_mat=EYE,
    centre=np.zeros(3, np.float32),
    half=np.array([0.08, 0.08, 0.008], np.float32),
)


def _on(pos, half_z=0.025, speed=0.0, **region):
    args = {**PLATE, **region}
    return bool(
        goals.on(
            np.asarray(pos, np.float32),
            np.float32(half_z),
            np.float32(speed),
            args["frame_pos"],
            args["frame_mat"],
            args["centre"],
            args["half"],
        )
    )


def test_on_an_object():
    """A bowl (half height 2.5 cm) on a plate at (0.2, 0.1) whose box is 8 x 8 x 0.8 cm (half)."""
    assert _on([0.2, 0.1, 0.016 + 0.025])  # resting on the plate's top
    assert _on([0.27, 0.03, 0.025])  # sunk to the table inside the footprint (no contact pair): LIBERO's too
    assert not _on([0.29, 0.1, 0.041])  # 9 cm off-centre: outside the 8 cm footprint
    assert not _on([0.2, 0.1, 0.016 + 0.025 + 0.02])  # bottom 2 cm above the plate top: no contact
    assert not _on([0.2, 0.1, 0.041], speed=0.06)  # still moving
    assert not _on([0.2, 0.1, -0.01])  # centre below the plate's bottom


def test_on_a_rotated_surface_region():
    """A cabinet top 0.22 m high, turned by 30 degrees, region 9 x 13 cm (half) at its centre."""
    top = dict(
        frame_pos=np.array([0.2, -0.25, 0.0], np.float32),
        frame_mat=_rot_z(np.pi / 6),
        centre=np.array([0.0, 0.0, 0.22], np.float32),
        half=np.array([0.09, 0.13, 0.0], np.float32),
    )
    local = np.array([0.08, 0.0, 0.0])  # 8 cm along the cabinet's own x: inside
    world = top["frame_pos"] + _rot_z(np.pi / 6) @ local
    assert _on([world[0], world[1], 0.22 + 0.025], **top)
    # the same 8 cm along world x is 6.9 cm along the cabinet's x and 4 cm along its y: still inside
    assert _on([0.28, -0.25, 0.245], **top)
    outside = top["frame_pos"] + _rot_z(np.pi / 6) @ np.array([0.1, 0.0, 0.0])
    assert not _on([outside[0], outside[1], 0.245], **top)
    assert not _on([world[0], world[1], 0.025], **top)  # on the table below the top: not touching it
    assert _on([world[0], world[1], 0.22 + 0.025 + 0.014], **top)  # 1.4 cm gap: within LIBERO-like tolerance
    assert not _on([world[0], world[1], 0.22 + 0.025 + 0.016], **top)


def test_in_region_volume():
    drawer = dict(
        frame_pos=np.array([0.1, 0.2, 0.15], np.float32),
        frame_mat=EYE,
        centre=np.array([0.0, 0.0, -0.01], np.float32),
        half=np.array([0.08, 0.11, 0.03], np.float32),
    )

    def inside(pos, speed=0.0):
        return bool(goals.inside(np.asarray(pos, np.float32), np.float32(speed), *drawer.values()))

    assert inside([0.1, 0.2, 0.14])
    assert inside([0.17, 0.3, 0.102])  # near a corner, 0.8 cm under the floor (1 cm allowed: LIBERO's in_box)
    assert not inside([0.1, 0.2, 0.095])  # 1.5 cm under the floor (at 0.11)
    assert not inside([0.19, 0.2, 0.14])  # 1 cm beyond the side
    assert not inside([0.1, 0.2, 0.18])  # above the box
    assert not inside([0.1, 0.2, 0.14], speed=0.1)


@pytest.mark.parametrize(
    "kind, q, door, expected",
    [
        (goals.OPEN, 0.141, False, True),
        (goals.OPEN, 0.139, False, False),  # LIBERO: drawer qpos < -0.14
        (goals.CLOSE, 0.004, False, True),
        (goals.CLOSE, 0.006, False, False),
        (goals.OPEN, 1.31, True, True),
        (goals.OPEN, 1.29, True, False),  # microwave: qpos < -1.3 rad
        (goals.CLOSE, 0.004, True, True),
        (goals.CLOSE, 0.2, True, False),
        (goals.TURNON, 0.5, False, True),
        (goals.TURNON, 0.49, False, False),  # stove: >= 0.5 rad
        (goals.TURNOFF, 0.0, False, True),
        (goals.TURNOFF, 0.6, False, False),
    ],
)
def test_joint_thresholds(kind, q, door, expected):
    assert bool(goals.joint(np.int32(kind), np.float32(q), np.bool_(door))) is expected
