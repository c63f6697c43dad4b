"""Pure-JAX images by ray casting, vmapped over pixels (and worlds by the caller).

Returns RGB (Lambert shading of a directional light plus ambient, normals computed analytically from the hit
geom's primitive), depth (distance along the camera axis, 0 where nothing is hit) and segmentation (object
ids, the indices of scene.OBJECT_NAMES; 0 = background). Works on CPU, GPU and TPU.

Two ray casters give the same hits (the geoms `mjx.ray` would test, by the same rules):
- "fused" (default): the closed-form ray/primitive tests written as elementwise array maths over
  (pixels, geoms), so that XLA fuses the whole cast into a single kernel per primitive type that keeps
  every intermediate in registers. Each ray is turned into each geom's frame by one 3×3 product with the
  camera-to-geom rotation, and pixel directions are compile-time constants.
- "mjx": `mjx.ray` per pixel (the reference; its per-ray matmuls, concatenations and gathers go through
  device memory, so it is several times slower on a GPU: bench/env.py times both).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.sim import mjcf

LIGHT_DIR = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])  # towards the light
AMBIENT, DIFFUSE = 0.4, 0.6
SKY = np.array([0.55, 0.62, 0.72], np.float32)
# Only render-group geoms are visible; collision hulls live in mjcf.COLLISION_GROUP.
GEOMGROUP = tuple(int(g == mjcf.RENDER_GROUP) for g in range(6))
RAY_CASTERS = ("fused", "mjx")
PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX = 0, 2, 3, 4, 6  # mjtGeom
_MINVAL = 1e-15  # mujoco.mjMINVAL


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera frame (MuJoCo: looking along -z, y up), row-major pixels."""
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    cols = (np.arange(width) + 0.5 - width / 2) / focal
    rows = -(np.arange(height) + 0.5 - height / 2) / focal
    x, y = np.meshgrid(cols, rows)
    dirs = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
    return (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def visible_geoms(mj_model) -> dict[int, np.ndarray]:
    """{geom type: geom ids} a ray can hit, by mj_ray's rules: render group, not fully transparent."""
    m = mj_model
    alpha = np.where(m.geom_matid >= 0, m.mat_rgba[np.maximum(m.geom_matid, 0), 3], m.geom_rgba[:, 3])
    visible = (m.geom_group == mjcf.RENDER_GROUP) & (alpha != 0)
    supported = (PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX)
    others = sorted(set(m.geom_type[visible].tolist()) - set(supported))
    if others:
        raise SedinoError(f"the fused ray caster handles geom types {supported}; the scene has {others}")
    return {
        t: np.flatnonzero(visible & (m.geom_type == t))
        for t in supported
        if (visible & (m.geom_type == t)).any()
    }


# ---------------------------------------------------------------- closed-form ray/primitive tests
# Each takes the geom's size (3 arrays), the ray origin o and direction d in the geom's frame (3 arrays
# each, broadcasting), and returns the distance to the first hit in front of the origin, inf for a miss.


def _first_root(a, b, c):
    """The roots x0 <= x1 of a x² + 2 b x + c = 0, each inf where it is behind the origin or not real (as
    mjx's quadratic)."""
    det = b * b - a * c
    root = jnp.sqrt(jnp.maximum(det, 0.0))
    x0, x1 = (-b - root) / a, (-b + root) / a
    miss = det < _MINVAL
    x0 = jnp.where(miss | (x0 < 0), jnp.inf, x0)
    x1 = jnp.where(miss | (x1 < 0), jnp.inf, x1)
    return x0, x1


def _sphere_hit(size, o, d):
    x0, x1 = _first_root(_dot(d, d), _dot(d, o), _dot(o, o) - size[0] * size[0])
    return jnp.minimum(x0, x1)


def _capsule_hit(size, o, d):
    radius, half = size[0], size[1]
    x0, x1 = _first_root(
        d[0] * d[0] + d[1] * d[1], d[0] * o[0] + d[1] * o[1], o[0] * o[0] + o[1] * o[1] - radius * radius
    )
    x = jnp.where(jnp.isinf(x0), x1, x0)  # the cylinder, cut at |z| <= half
    x = jnp.where(jnp.abs(o[2] + x * d[2]) <= half, x, jnp.inf)
    for sign in (1.0, -1.0):  # the two end caps
        shifted = (o[0], o[1], o[2] - sign * half)
        c0, c1 = _first_root(_dot(d, d), _dot(d, shifted), _dot(shifted, shifted) - radius * radius)
        for c in (c0, c1):
            on_cap = sign * (o[2] + c * d[2]) >= half
            x = jnp.where(on_cap & (c < x), c, x)
    return x


def _ellipsoid_hit(size, o, d):
    s = [1.0 / (size[i] * size[i]) for i in range(3)]
    sd = [s[i] * d[i] for i in range(3)]
    x0, x1 = _first_root(_dot(sd, d), _dot(sd, o), _dot([s[i] * o[i] for i in range(3)], o) - 1.0)
    return jnp.where(jnp.isinf(x0), x1, x0)


def _box_hit(size, o, d):
    near, far = -jnp.inf, jnp.inf
    for i in range(3):  # slabs; a zero direction component becomes a tiny one of the same sign
        inv = 1.0 / jnp.where(jnp.abs(d[i]) < _MINVAL, jnp.where(d[i] < 0, -_MINVAL, _MINVAL), d[i])
        t1, t2 = (-size[i] - o[i]) * inv, (size[i] - o[i]) * inv
        near, far = jnp.maximum(near, jnp.minimum(t1, t2)), jnp.minimum(far, jnp.maximum(t1, t2))
    x = jnp.where(near >= 0, near, far)  # from inside: the exit face, as mj_ray
    return jnp.where((near <= far) & (far >= 0), x, jnp.inf)


def _plane_hit(size, o, d):
    x = -o[2] / jnp.where(d[2] == 0, -_MINVAL, d[2])
    valid = (d[2] <= -_MINVAL) & (x >= 0)  # hit from the front only
    for i in range(2):  # size <= 0: infinite along that axis
        valid &= (size[i] <= 0) | (jnp.abs(o[i] + x * d[i]) <= size[i])
    return jnp.where(valid, x, jnp.inf)


_HIT = {
    PLANE: _plane_hit,
    SPHERE: _sphere_hit,
    CAPSULE: _capsule_hit,
    ELLIPSOID: _ellipsoid_hit,
    BOX: _box_hit,
}


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def ray_geom(geom_type: int, size: jax.Array, pnt: jax.Array, vec: jax.Array) -> jax.Array:
    """Distance along `vec` (..., 3) from `pnt` (..., 3) to a primitive of `size` (3,) at the origin of its
    own frame (inf for a miss): the test the fused caster runs per (pixel, geom), as `mju_rayGeom`."""
    if geom_type not in _HIT:
        raise SedinoError(f"no ray test for geom type {geom_type}; expected one of {sorted(_HIT)}")
    size = jnp.asarray(size, jnp.float32)
    pnt, vec = jnp.asarray(pnt, jnp.float32), jnp.asarray(vec, jnp.float32)
    return _HIT[geom_type](
        [size[i] for i in range(3)], [pnt[..., i] for i in range(3)], [vec[..., i] for i in range(3)]
    )


def cast_rays(
    mj_model, data, origin: jax.Array, cam_mat: jax.Array, dirs_cam: np.ndarray
) -> tuple[jax.Array, jax.Array]:
    """(dist (P,), geom (P,)) of rays from `origin` along `cam_mat @ dirs_cam` (P, 3); -1 for a miss.

    Between the constant pixel directions and the result there is only elementwise maths and a min over
    each primitive type's geoms, no matmul or gather, so XLA fuses each type's cast into one kernel.
    """
    num_rays = dirs_cam.shape[0]
    best = jnp.full((num_rays,), jnp.inf)  # (P,)
    best_id = jnp.full((num_rays,), -1, jnp.int32)
    sizes = np.asarray(mj_model.geom_size, np.float32)
    for geom_type, ids in visible_geoms(mj_model).items():
        xmat, xpos = data.geom_xmat[ids], data.geom_xpos[ids]  # (G, 3, 3), (G, 3)
        to_geom = jnp.einsum("gji,jk->gik", xmat, cam_mat)  # (G, 3, 3): camera frame -> geom frame
        origin_geom = jnp.einsum("gji,gj->gi", xmat, origin - xpos)  # (G, 3)
        d = [
            sum(jnp.asarray(dirs_cam[:, k, None]) * to_geom[None, :, i, k] for k in range(3))
            for i in range(3)
        ]
        size = [jnp.asarray(sizes[ids, i])[None] for i in range(3)]  # 3 × (1, G)
        dist = _HIT[geom_type](size, [origin_geom[None, :, i] for i in range(3)], d)  # (P, G)
        dist, idx = jax.lax.reduce(
            (dist, jnp.broadcast_to(jnp.asarray(ids, jnp.int32), dist.shape)),
            (jnp.float32(jnp.inf), jnp.int32(-1)),
            _nearest,
            (1,),
        )  # (P,) each
        closer = dist < best  # ties go to the earlier type and geom, as mjx's argmin
        best, best_id = jnp.where(closer, dist, best), jnp.where(closer, idx, best_id)
    return jnp.where(best_id >= 0, best, -1.0), best_id


def _nearest(a, b):
    """Reduction of (distance, id) pairs to the nearest; ties go to the lower id, as argmin's first."""
    (da, ia), (db, ib) = a, b
    take_b = (db < da) | ((db == da) & (ib < ia) & (ib >= 0))
    return jnp.where(take_b, db, da), jnp.where(take_b, ib, ia)


def _normals(geom_type: jax.Array, size: jax.Array, local: jax.Array) -> jax.Array:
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
        [gt == PLANE, gt == SPHERE, gt == CAPSULE, gt == ELLIPSOID, gt == BOX],
        [plane, sphere, capsule, ellipsoid, face],
        default=plane,
    )
    return normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)


MJX_PIXEL_CHUNK = 4096  # rays per vectorised mjx.ray batch: bounds its (rays x geoms) intermediates


def _cast_mjx(env, data, origin: jax.Array, dirs: jax.Array) -> tuple[jax.Array, jax.Array]:
    from mujoco import mjx

    cast = lambda v: mjx.ray(env.mjx_model, data, origin, v, geomgroup=GEOMGROUP)  # noqa: E731
    if dirs.shape[0] <= MJX_PIXEL_CHUNK:
        return jax.vmap(cast)(dirs)
    return jax.lax.map(cast, dirs, batch_size=MJX_PIXEL_CHUNK)  # chunks, one after another


def check_ray_caster(name: str) -> None:
    if name not in RAY_CASTERS:
        raise SedinoError(f"unknown ray caster {name!r}; expected one of {', '.join(RAY_CASTERS)}")


def render(
    env, data, camera_id: int, image_size: tuple[int, int], geom_rgb: jax.Array, ray_caster: str = "fused"
) -> dict:
    """{'rgb': (H, W, 3) uint8, 'depth': (H, W) float32 metres, 'segmentation': (H, W) int32} of one world."""
    check_ray_caster(ray_caster)
    m = env.mj_model
    height, width = image_size
    dirs_cam = camera_rays(float(m.cam_fovy[camera_id]), height, width)  # (P, 3) constants
    origin, cam_mat = data.cam_xpos[camera_id], data.cam_xmat[camera_id]
    dirs = jnp.asarray(dirs_cam) @ cam_mat.T  # (P, 3) world frame
    if ray_caster == "fused":
        dist, geom = cast_rays(m, data, origin, cam_mat, dirs_cam)
    else:
        dist, geom = _cast_mjx(env, data, origin, dirs)
    hit = geom >= 0
    g = jnp.maximum(geom, 0)
    point = origin + dist[:, None] * dirs  # (P, 3)
    xmat = data.geom_xmat[g]  # (P, 3, 3)
    local = jnp.einsum("pji,pj->pi", xmat, point - data.geom_xpos[g])
    geom_type = jnp.asarray(m.geom_type)[g]
    normal = jnp.einsum("pij,pj->pi", xmat, _normals(geom_type, jnp.asarray(m.geom_size)[g], local))
    normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)  # face the camera
    shade = AMBIENT + DIFFUSE * jnp.clip(normal @ jnp.asarray(LIGHT_DIR, jnp.float32), 0.0, 1.0)
    rgb = jnp.where(hit[:, None], geom_rgb[g] * shade[:, None], jnp.asarray(SKY))
    depth = jnp.where(hit, dist * -jnp.asarray(dirs_cam[:, 2]), 0.0)
    seg = jnp.where(hit, jnp.asarray(env.geom_object)[g], 0)
    return {
        "rgb": (jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8).reshape(height, width, 3),
        "depth": depth.reshape(height, width).astype(jnp.float32),
        "segmentation": seg.reshape(height, width).astype(jnp.int32),
    }
