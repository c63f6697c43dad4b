"""Pure-JAX images by ray casting: one `mjx.ray` per pixel, vmapped over pixels (and worlds by the caller).

Returns RGB (Lambert shading of a directional light plus ambient, normals computed analytically from the hit
geom's primitive), depth (distance along the camera axis, 0 where nothing is hit) and segmentation (object
ids, the indices of scene.OBJECT_NAMES; 0 = background). Works on CPU, GPU and TPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.sim import scene

LIGHT_DIR = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])  # towards the light
AMBIENT, DIFFUSE = 0.4, 0.6
SKY = np.array([0.55, 0.62, 0.72], np.float32)
# Only render-group geoms are visible; collision hulls live in scene.COLLISION_GROUP.
GEOMGROUP = tuple(int(g == scene.RENDER_GROUP) for g in range(6))


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera frame (MuJoCo: looking along -z, y up), row-major pixels."""
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    cols = (np.arange(width) + 0.5 - width / 2) / focal
    rows = -(np.arange(height) + 0.5 - height / 2) / focal
    x, y = np.meshgrid(cols, rows)
    dirs = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
    return (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).astype(np.float32)


def _normals(geom_type: np.ndarray, size: jax.Array, local: jax.Array) -> jax.Array:
    """(N, 3) outward normals in the geoms' frames at local hit points (N, 3) of geoms of type (N,)."""
    sphere = local
    capsule = local - jnp.stack(
        [0 * local[:, 0], 0 * local[:, 1], jnp.clip(local[:, 2], -size[:, 1], size[:, 1])], -1
    )
    ellipsoid = local / jnp.maximum(size, 1e-6) ** 2
    scaled = jnp.abs(local) / jnp.maximum(size, 1e-6)
    face = jax.nn.one_hot(jnp.argmax(scaled, -1), 3) * jnp.sign(local)
    plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)
    gt = geom_type[:, None]
    normal = jnp.select(
        [gt == 0, gt == 2, gt == 3, gt == 4, gt == 6],
        [plane, sphere, capsule, ellipsoid, face],
        default=plane,
    )
    return normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)


PIXEL_CHUNK = 4096  # rays cast per vectorised batch: bounds the (rays x geoms) intermediates at 224 x 224


def render(env, data, camera_id: int, image_size: tuple[int, int], geom_rgb: jax.Array) -> dict:
    """{'rgb': (H, W, 3) uint8, 'depth': (H, W) float32 metres, 'segmentation': (H, W) int32} of one world."""
    from mujoco import mjx

    m = env.mjx_model
    height, width = image_size
    dirs_cam = jnp.asarray(camera_rays(float(env.mj_model.cam_fovy[camera_id]), height, width))  # (P, 3)
    origin, cam_mat = data.cam_xpos[camera_id], data.cam_xmat[camera_id]
    dirs = dirs_cam @ cam_mat.T  # (P, 3) world frame
    cast = lambda v: mjx.ray(m, data, origin, v, geomgroup=GEOMGROUP)  # noqa: E731
    if dirs.shape[0] <= PIXEL_CHUNK:
        dist, geom = jax.vmap(cast)(dirs)
    else:  # batches of PIXEL_CHUNK rays, one after another
        dist, geom = jax.lax.map(cast, dirs, batch_size=PIXEL_CHUNK)
    hit = geom >= 0
    g = jnp.maximum(geom, 0)
    point = origin + dist[:, None] * dirs  # (P, 3)
    xmat = data.geom_xmat[g]  # (P, 3, 3)
    local = jnp.einsum("pji,pj->pi", xmat, point - data.geom_xpos[g])
    geom_type = jnp.asarray(env.mj_model.geom_type)[g]
    normal = jnp.einsum(
        "pij,pj->pi", xmat, _normals(geom_type, jnp.asarray(env.mj_model.geom_size)[g], local)
    )
    normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)  # face the camera
    shade = AMBIENT + DIFFUSE * jnp.clip(normal @ jnp.asarray(LIGHT_DIR, jnp.float32), 0.0, 1.0)
    rgb = jnp.where(hit[:, None], geom_rgb[g] * shade[:, None], jnp.asarray(SKY))
    depth = jnp.where(hit, dist * -dirs_cam[:, 2], 0.0)
    seg = jnp.where(hit, jnp.asarray(env.geom_object)[g], 0)
    return {
        "rgb": (jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8).reshape(height, width, 3),
        "depth": depth.reshape(height, width).astype(jnp.float32),
        "segmentation": seg.reshape(height, width).astype(jnp.int32),
    }
