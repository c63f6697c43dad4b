"""The client side of a policy served elsewhere over openpi's websocket protocol (`server.py`).

- `RemoteClient(uri, timeout=, retries=)`: one websocket per connection slot; `infer(obs)` sends one
  msgpack-numpy request and waits for its reply, reconnecting and resending on a timeout or a dropped
  connection up to `retries` times; `infer_many(list of obs)` sends them over concurrent connections.
  A server that stays dead or slow ends in a `RemoteError` naming the address and what happened.
- Conventions, because a VLA trained on LIBERO does not speak the env's units:
  actions  "sedino" (5-D: dx, dy, dz, dyaw, gripper; what `sedino serve policy` returns) or "libero"
           (7-D: dx, dy, dz, droll, dpitch, dyaw, gripper; roll and pitch are dropped, with a warning the
           first time they are not zero: the env's gripper always points down);
  state    "sedino" (the 12-D proprioception) or "libero" (8-D: TCP position, the gripper's axis-angle,
           the two finger positions);
  images   optional rotation (0 or 180 degrees: openpi's LIBERO example turns frames upside down) and an
           optional resize with padding to a square side (openpi's `resize_with_pad`).
- `ChunkExecutor`: how the returned chunks become one action per step, per world: "first" (ask every
  step, run the chunk's first action), "ensemble" (ask every step, ACT's temporal ensemble over the
  chunks of the last H steps: the arithmetic of `LearnedPolicy.act`), or `replan_steps` K > 0 (openpi:
  ask every K steps and run the chunk's first K actions in order).
"""

from __future__ import annotations

import concurrent.futures
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.policies import wire
from sedino_jax.policies.server import IMAGE_KEYS, PROMPT_KEY, STATE_KEY

ACTION_CONVENTIONS = ("sedino", "libero")
STATE_CONVENTIONS = ("sedino", "libero")
EXECUTIONS = ("first", "ensemble")
LIBERO_KEEP = (0, 1, 2, 5, 6)  # dx, dy, dz, dyaw, gripper of LIBERO's 7-D action


class RemoteError(SedinoError):
    """The policy server is unreachable, too slow, or answered with an error."""


# ------------------------------------------------------------------------------------------ conventions
def to_env_actions(
    actions: np.ndarray, convention: str = "sedino", *, warn: list | None = None
) -> np.ndarray:
    """(..., A) actions of `convention` -> (..., 5) env actions. "libero" drops droll and dpitch (indices 3
    and 4), warning once (per `warn` list, which records that it did) when any of them is not zero."""
    actions = np.asarray(actions, np.float32)
    if convention == "sedino":
        if actions.shape[-1] != 5:
            raise RemoteError(f"the server returned {actions.shape[-1]}-D actions; --actions sedino takes 5")
        return actions
    if convention != "libero":
        raise SedinoError(f"unknown action convention {convention!r}; expected one of {ACTION_CONVENTIONS}")
    if actions.shape[-1] != 7:
        raise RemoteError(f"the server returned {actions.shape[-1]}-D actions; --actions libero expects 7")
    dropped = actions[..., 3:5]
    if np.any(dropped != 0) and (warn is None or not warn):
        warnings.warn(
            "the remote policy commands roll/pitch (LIBERO action dims 3 and 4, up to "
            f"{float(np.abs(dropped).max()):.3g}); the env's gripper always points down, so they are dropped",
            stacklevel=2,
        )
        if warn is not None:
            warn.append(True)
    return actions[..., list(LIBERO_KEEP)]


def axis_angle_of_yaw(yaw: np.ndarray) -> np.ndarray:
    """(N,) gripper yaw -> (N, 3) axis-angle of its orientation R_z(yaw) @ R_DOWN (env.py)."""
    from sedino_jax.sim.env import R_DOWN

    out = np.zeros((len(yaw), 3), np.float32)
    for i, a in enumerate(np.asarray(yaw, np.float64)):
        c, s = np.cos(a), np.sin(a)
        r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_DOWN
        angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
        if angle < 1e-6:
            continue
        if np.pi - angle < 1e-4:  # a half turn: the axis from the diagonal of (R + I) / 2
            axis = np.sqrt(np.maximum((np.diag(r) + 1) / 2, 0.0))
            k = int(np.argmax(axis))
            axis = (r[:, k] + np.eye(3)[k]) / (2 * axis[k])  # column k of (R + I) / 2, normalised
        else:
            axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
        out[i] = axis / np.linalg.norm(axis) * angle
    return out


def to_remote_state(proprio: np.ndarray, convention: str = "sedino") -> np.ndarray:
    """(N, 12) env proprioception -> (N, 12) "sedino" or (N, 8) "libero" state."""
    proprio = np.asarray(proprio, np.float32)
    if convention == "sedino":
        return proprio
    if convention != "libero":
        raise SedinoError(f"unknown state convention {convention!r}; expected one of {STATE_CONVENTIONS}")
    from sedino_jax.sim.scene import FINGER_OPEN_HALF_GAP

    yaw = np.arctan2(proprio[:, 3], proprio[:, 4])  # proprio holds sin, cos of the yaw
    half_gap = (1.0 - proprio[:, 5]) * FINGER_OPEN_HALF_GAP  # opening 0..1 -> finger offset (m)
    fingers = np.stack([half_gap, -half_gap], -1)  # LIBERO: left finger +, right finger -
    return np.concatenate([proprio[:, :3], axis_angle_of_yaw(yaw), fingers], -1).astype(np.float32)


def resize_with_pad(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3): scaled (bilinear) to fit, then zero-padded to a square,
    centred (the arithmetic of openpi_client.image_tools.resize_with_pad)."""
    from PIL import Image

    n, h, w, _ = images.shape
    if (h, w) == (size, size):
        return images
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    out = np.zeros((n, size, size, 3), np.uint8)
    top, left = (size - rh) // 2, (size - rw) // 2
    for i in range(n):
        im = Image.fromarray(images[i]).resize((rw, rh), resample=Image.BILINEAR)
        out[i, top : top + rh, left : left + rw] = np.asarray(im)
    return out


def transform_images(images: np.ndarray, rotate: int = 0, size: int | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8 frames as the server expects them: rotated by `rotate` degrees (0 or 180), then
    resized with padding to `size` (None: unchanged)."""
    if rotate not in (0, 180):
        raise SedinoError(f"--image-rotate must be 0 or 180, got {rotate}")
    if rotate == 180:
        images = images[:, ::-1, ::-1]
    if size is not None:
        images = resize_with_pad(np.ascontiguousarray(images), int(size))
    return np.ascontiguousarray(images)


def make_requests(
    obs: dict[str, np.ndarray],
    prompts: Sequence[str],
    *,
    state: str = "sedino",
    rotate: int = 0,
    image_size: int | None = None,
    batch: bool = True,
) -> dict | list[dict]:
    """The env's per-world observations of N worlds ({"proprio" (N, 12), "image_<camera>" (N, S, S, 3)})
    -> one batched openpi request (arrays (N, ...), N prompts) or N unbatched ones."""
    req: dict[str, Any] = {STATE_KEY: to_remote_state(obs["proprio"], state)}
    for camera, key in IMAGE_KEYS.items():
        if f"image_{camera}" in obs:
            req[key] = transform_images(np.asarray(obs[f"image_{camera}"]), rotate, image_size)
    if batch:
        req[PROMPT_KEY] = list(prompts)
        return req
    return [{**{k: v[i] for k, v in req.items()}, PROMPT_KEY: p} for i, p in enumerate(prompts)]


# ------------------------------------------------------------------------------------------ client
class RemoteClient:
    """Synchronous websocket client of an openpi policy server with per-request timeouts and retries.
    `slots` connections are opened lazily (one per concurrent request of `infer_many`)."""

    def __init__(self, uri: str, *, timeout: float = 30.0, retries: int = 2, backoff: float = 0.5,
                 connect_timeout: float = 10.0):
        if not uri.startswith(("ws://", "wss://")):
            raise SedinoError(f"--remote must be a websocket address ws://HOST:PORT, got {uri!r}")
        self.uri, self.timeout, self.retries, self.backoff = uri, float(timeout), int(retries), float(backoff)
        self.connect_timeout = float(connect_timeout)
        self._conns: dict[int, Any] = {}
        self.metadata: dict = {}
        self.requests = 0
        self.seconds = 0.0  # wall time spent in requests (round trips)
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    # ---- connections
    def _connect(self, slot: int):
        from websockets.sync.client import connect

        conn = connect(self.uri, compression=None, max_size=None, open_timeout=self.connect_timeout)
        metadata = wire.unpackb(conn.recv(timeout=self.timeout))
        if isinstance(metadata, dict):
            self.metadata = metadata
        self._conns[slot] = conn
        return conn

    def _drop(self, slot: int) -> None:
        conn = self._conns.pop(slot, None)
        if conn is not None:
            try:
                conn.close()
            except Exception:  # already gone
                pass

    def connect(self) -> dict:
        """Open the first connection (with retries) and return the server's metadata."""
        self._with_retries(0, None)
        return self.metadata

    def close(self) -> None:
        for slot in list(self._conns):
            self._drop(slot)
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __enter__(self) -> RemoteClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- requests
    def _with_retries(self, slot: int, payload: bytes | None) -> Any:
        import websockets

        last = "no attempt"
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff * attempt)
            try:
                conn = self._conns.get(slot) or self._connect(slot)
                if payload is None:
                    return None
                conn.send(payload)
                reply = conn.recv(timeout=self.timeout)
            except TimeoutError:
                last = f"no reply within {self.timeout:g} s"
                self._drop(slot)
                continue
            except (OSError, websockets.ConnectionClosed, websockets.InvalidHandshake, EOFError) as error:
                last = f"{type(error).__name__}: {error}".strip()
                self._drop(slot)
                continue
            if isinstance(reply, str):  # openpi's servers send their traceback as a text frame
                self._drop(slot)
                lines = [x for x in reply.strip().splitlines() if x.strip()]
                raise RemoteError(f"the policy server at {self.uri} failed: {lines[-1] if lines else reply}")
            return wire.unpackb(reply)
        raise RemoteError(
            f"the policy server at {self.uri} did not answer after {self.retries + 1} attempts "
            f"(timeout {self.timeout:g} s per request): {last}"
        )

    def infer(self, obs: dict, slot: int = 0) -> dict:
        payload = wire.packb(obs)
        t0 = time.perf_counter()
        reply = self._with_retries(slot, payload)
        self.seconds += time.perf_counter() - t0
        self.requests += 1
        if not isinstance(reply, dict) or "actions" not in reply:
            raise RemoteError(f"the policy server at {self.uri} replied without 'actions'")
        return reply

    def infer_many(self, requests: Sequence[dict]) -> list[dict]:
        """Unbatched requests over concurrent connections (slot i for request i); replies in order."""
        if self._pool is None or self._pool._max_workers < len(requests):
            if self._pool is not None:
                self._pool.shutdown(wait=True)
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(requests)))
        payloads = [wire.packb(r) for r in requests]
        t0 = time.perf_counter()
        futures = [self._pool.submit(self._with_retries, i, p) for i, p in enumerate(payloads)]
        replies = [f.result() for f in futures]
        self.seconds += time.perf_counter() - t0
        self.requests += len(requests)
        for r in replies:
            if not isinstance(r, dict) or "actions" not in r:
                raise RemoteError(f"the policy server at {self.uri} replied without 'actions'")
        return replies


# ------------------------------------------------------------------------------------------ execution
class ChunkExecutor:
    """Per world, the action to run this step from the chunks the server returned.

    `needs(t)`: the worlds that must be asked this step; `update(worlds, chunks (n, H, 5))` stores their new
    chunks; `actions()` (N, 5) this step's actions, after which the step counter advances."""

    def __init__(
        self, n: int, execution: str = "first", *, ensemble_decay: float = 0.01, replan_steps: int = 0
    ):
        if execution not in EXECUTIONS:
            raise SedinoError(f"unknown --execution {execution!r}; expected one of {', '.join(EXECUTIONS)}")
        if replan_steps < 0:
            raise SedinoError(f"--replan-steps must be >= 0, got {replan_steps}")
        if replan_steps and execution == "ensemble":
            raise SedinoError("--replan-steps runs chunks open-loop; it excludes --execution ensemble")
        self.n, self.execution, self.decay = n, execution, float(ensemble_decay)
        self.replan = int(replan_steps)
        self.chunk: np.ndarray | None = None  # (N, H, A) newest chunk per world
        self.age = np.zeros(n, np.int64)  # steps since the newest chunk arrived
        self.history: np.ndarray | None = None  # (N, H, H, A) ensemble: chunks by age k (0 newest)
        self.count = np.zeros(n, np.int64)

    def needs(self) -> np.ndarray:
        """(N,) bool: worlds whose next action needs a fresh chunk."""
        if self.chunk is None or not self.replan:
            return np.ones(self.n, bool)
        horizon = self.chunk.shape[1]
        return self.age >= min(self.replan, horizon)

    def update(self, worlds: np.ndarray, chunks: np.ndarray) -> None:
        chunks = np.asarray(chunks, np.float32)  # (n, H, A)
        if self.chunk is None:
            self.chunk = np.zeros((self.n, *chunks.shape[1:]), np.float32)
            h, a = chunks.shape[1:]
            self.history = np.zeros((self.n, h, h, a), np.float32)
        self.chunk[worlds] = chunks
        self.age[worlds] = 0
        if self.execution == "ensemble":
            hist = self.history[worlds]
            self.history[worlds] = np.concatenate([chunks[:, None], hist[:, :-1]], 1)
            self.count[worlds] += 1

    def actions(self) -> np.ndarray:
        """(N, A) this step's actions; advances every world by one step."""
        if self.execution == "ensemble":
            h = self.history.shape[1]
            count = np.minimum(self.count, h)  # (N,) chunks held, newest included
            ages = np.arange(h)
            valid = ages[None] < count[:, None]  # (N, H)
            order = (count[:, None] - 1) - ages[None]  # 0 for the oldest held chunk
            decay = np.exp(-np.float32(self.decay) * order.astype(np.float32))
            w = np.where(valid, decay, 0.0).astype(np.float32)
            now = self.history[:, ages, ages]  # (N, H, A): what the chunk of age k predicted for this step
            # a world that holds no chunk (it finished, or pads the last round) gets zeros, not 0 / 0
            out = (w[..., None] * now).sum(1) / np.maximum(w.sum(1, keepdims=True), 1e-12)
        else:
            idx = np.minimum(self.age, self.chunk.shape[1] - 1)
            out = self.chunk[np.arange(self.n), idx]
        self.age += 1
        return out.astype(np.float32)
