"""Checks against references outside the package, where the code was checked against itself before:

- the arm's forward kinematics against the UR5e's published Denavit–Hartenberg table (Universal Robots:
  d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m,
  alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]), computed here from the table alone;
- DINOv2's position-embedding interpolation by facebookresearch's rule (`scale_factor=(n + 0.1) / M`,
  antialias off; register models `size=n` with antialias) written with `torch.nn.functional.interpolate`
  into transformers' models, for models with and without registers, at two interpolated grids.
"""

from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np
import pytest
import torch
import torch.nn.functional as F
import transformers

# --------------------------------------------------------------------------------------- UR5e kinematics
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)


def dh_flange(theta: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the flange (DH frame 6) in the base frame: Π Rz(θ) Tz(d) Tx(a) Rx(α)."""
    pose = np.eye(4)
    for t, d, a, alpha in zip(theta, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(t), np.sin(t), np.cos(alpha), np.sin(alpha)
        pose = pose @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                                [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])
    return pose


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_ur5e_forward_kinematics_matches_the_dh_table():
    """The scene's flange (the `gripper` body) and TCP equal the DH chain for random joint angles, with
    the scene's joint angles as the DH θ (no offsets, same signs). The base pose (the `robot_base` body's
    position; its yaw relative to DH frame 0) and the tool offset (TCP along the flange's z axis) are
    derived once from the home pose and then held fixed: they come out as a base turned by 180° about z
    (DH's x axis points away from the table) and a 13.5 cm tool."""
    from sedino_jax.sim import scene
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite="goal"))
    m = env.mj_model
    d = mujoco.MjData(m)
    flange_id, tcp_id = m.body("gripper").id, m.site("tcp").id

    def scene_pose(q):
        d.qpos[env.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        return d.xpos[flange_id].copy(), d.xmat[flange_id].reshape(3, 3).copy(), d.site_xpos[tcp_id].copy()

    home = np.asarray(env.home_qpos)
    flange, _, tcp = scene_pose(home)
    base = d.xpos[m.body("robot_base").id].copy()
    dh = dh_flange(home)
    # base yaw: the angle turning the DH flange's horizontal offset onto the scene's
    rel = flange - base
    yaw = np.arctan2(rel[1], rel[0]) - np.arctan2(dh[1, 3], dh[0, 3])
    rotation = _rot_z(yaw)
    tool = float((tcp - flange) @ (rotation @ dh[:3, 2]))  # TCP distance along the flange's z axis
    np.testing.assert_allclose(tcp, flange + tool * (rotation @ dh[:3, 2]), atol=1e-9)  # along z only
    assert 0.05 < tool < 0.3
    assert abs(np.cos(yaw) + 1) < 1e-9  # the base turned by 180° about z

    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (25, 6)):
        flange, frame, tcp = scene_pose(q)
        pose = dh_flange(q)
        np.testing.assert_allclose(flange, base + rotation @ pose[:3, 3], atol=1e-6)
        z_axis = rotation @ pose[:3, 2]
        np.testing.assert_allclose(tcp, base + rotation @ pose[:3, 3] + tool * z_axis, atol=1e-6)
        # the tool axis is the flange's z axis (up to the scene's own roll about it)
        assert abs(abs(frame[:, 2] @ z_axis) - 1.0) < 1e-6
    assert base.tolist() == pytest.approx(list(scene.ROBOT_BASE))


# ------------------------------------------------------------------------ DINOv2 interpolation rules
TRAIN_GRID = 9  # image_size 126 / patch 14: the checkpoint's grid M
GRIDS = [(8, 8), (10, 13)]  # both need interpolation; square-down and non-square-up


def _facebookresearch_interpolation(antialias: bool, offset: float):
    """facebookresearch's `interpolate_pos_encoding`, with the original arguments, as a method for
    transformers' embeddings (which pass the image height and width)."""

    def interpolate(self, embeddings, height, width):
        pos = self.position_embeddings.float()
        n = pos.shape[1] - 1
        h0, w0 = height // 14, width // 14
        if embeddings.shape[1] - 1 == n and height == width:
            return self.position_embeddings
        grid = int(np.sqrt(n))
        patch = pos[:, 1:].reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        kwargs = ({"scale_factor": ((h0 + offset) / grid, (w0 + offset) / grid)} if offset
                  else {"size": (h0, w0)})
        patch = F.interpolate(patch, mode="bicubic", antialias=antialias, **kwargs)
        assert patch.shape[-2:] == (h0, w0)
        patch = patch.permute(0, 2, 3, 1).reshape(1, h0 * w0, -1)
        return torch.cat([pos[:, :1], patch], dim=1)

    return interpolate


def _hf_model(registers: bool, tmp_path):
    config_class = transformers.Dinov2WithRegistersConfig if registers else transformers.Dinov2Config
    model_class = transformers.Dinov2WithRegistersModel if registers else transformers.Dinov2Model
    torch.manual_seed(5 + registers)
    model = model_class(config_class(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                     intermediate_size=64, image_size=14 * TRAIN_GRID, patch_size=14))
    with torch.no_grad():
        model.embeddings.position_embeddings.normal_()  # a grid that changes under resampling
        for name, p in model.named_parameters():
            if "layer_scale" in name:
                p.fill_(1.0)
    model.eval().save_pretrained(tmp_path / "hf")
    return model


def _outputs(model, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        tokens = model(pixel_values=torch.from_numpy(images.transpose(0, 3, 1, 2).copy())).last_hidden_state
    return tokens[:, 0].numpy(), tokens[:, -images.shape[1] // 14 * images.shape[2] // 14 :].numpy()


def _rel(got, expected) -> float:
    got, expected = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    return float(np.abs(got - expected).max() / np.abs(expected).max())


@pytest.mark.parametrize("registers", [False, True])
def test_interpolation_rules_against_transformers_and_facebookresearch(registers, photos, tmp_path,
                                                                       monkeypatch):
    from sedino_jax import load_dinov2
    from sedino_jax.towers.dinov2 import INTERPOLATION_RULES, Dinov2Model
    from sedino_jax.towers.preprocessing import preprocess

    hf = _hf_model(registers, tmp_path)
    ours = load_dinov2(tmp_path / "hf")  # converted by the package from the saved files
    assert ours.config.num_register_tokens == (4 if registers else 0)
    fb_rule = (True, 0.0) if registers else (False, 0.1)  # facebookresearch's hub models
    # the package's rule for facebookresearch checkpoints (what its converter puts in their configs)
    origin = "facebookresearch-registers" if registers else "facebookresearch"
    antialias, offset = INTERPOLATION_RULES[origin]
    fb_config = dataclasses.replace(ours.config, interpolate_antialias=antialias, interpolate_offset=offset,
                                    origin=origin)
    fb_ours = Dinov2Model(config=fb_config, params=ours.params)
    embeddings_class = type(hf.embeddings)
    for grid in GRIDS:
        images = preprocess(photos["astronaut"], shortest_edge=14 * max(grid),
                            crop_size=(14 * grid[0], 14 * grid[1]))
        with jax.default_matmul_precision("highest"):
            out, fb_out = ours(images), fb_ours(images)
        hf_cls, hf_patches = _outputs(hf, images)  # transformers' own rule
        assert _rel(out.cls_token, hf_cls) < 1e-5, grid
        assert _rel(out.patch_tokens.reshape(hf_patches.shape), hf_patches) < 1e-5, grid
        with monkeypatch.context() as patch:
            patch.setattr(embeddings_class, "interpolate_pos_encoding",
                          _facebookresearch_interpolation(*fb_rule))
            fb_cls, fb_patches = _outputs(hf, images)
        assert _rel(fb_out.cls_token, fb_cls) < 1e-5, grid
        assert _rel(fb_out.patch_tokens.reshape(fb_patches.shape), fb_patches) < 1e-5, grid
        if not registers:  # the +0.1 offset really gives other numbers than size=n
            assert _rel(fb_patches, hf_patches) > 1e-4, grid
