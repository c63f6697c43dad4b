"""A trained policy served over openpi's websocket protocol (`sedino serve policy`).

The protocol (openpi's `WebsocketPolicyServer` / `openpi_client.WebsocketClientPolicy`): on connect the
server sends its metadata (a msgpack-numpy map, `wire.py`); then each binary frame from the client is one
observation and each reply one `{"actions": (H, A) float32}`. A reply sent as a text frame is an error (the
server's traceback); the server then closes that connection, as openpi's does. `GET /healthz` answers OK.

Observations are keyed as openpi's LIBERO example keys them:

    observation/image        (S, S, 3) uint8   the agentview camera
    observation/wrist_image  (S, S, 3) uint8   the wrist camera
    observation/state        (12,) float32     the env's proprioception (sim/env.py `observe`)
    prompt                   str               the instruction

A batched request gives every array a leading batch axis (B, ...) and `prompt` a list of B strings; it is
answered with actions (B, H, A) from one jitted call. The policy reads the camera it was trained on; the
other image key may be absent. Actions are in the env's convention: (dx, dy, dz, dyaw, gripper), in [-1, 1].
"""

from __future__ import annotations

import asyncio
import http
import logging
import threading
import time
import traceback
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.policies import wire

IMAGE_KEYS = {"agentview": "observation/image", "wrist": "observation/wrist_image"}
STATE_KEY, PROMPT_KEY = "observation/state", "prompt"
PROTOCOL = "openpi-websocket/msgpack-numpy"

logger = logging.getLogger(__name__)


class ServedPolicy:
    """A `PolicyModel` answering openpi observations: `infer(obs) -> {"actions": (H, A) or (B, H, A)}`."""

    def __init__(self, model: Any, name: str = "policy"):
        self.model, self.name = model, name
        self.config = model.config
        if model.privileged:
            raise SedinoError(
                f"the {self.config.encoder!r} policy reads the simulator's privileged state, which openpi "
                "requests do not carry; serve a policy that sees camera images or proprioception only"
            )
        self.cameras = tuple(self.config.all_cameras)
        other = [c for c in self.cameras if c not in IMAGE_KEYS]
        if other:
            raise SedinoError(f"openpi requests carry agentview and wrist images, not {other[0]!r}")
        self._rows: dict[str, np.ndarray] = {}

    def metadata(self) -> dict:
        cfg = self.config
        cameras = list(self.cameras)
        return {
            "protocol": PROTOCOL,
            "policy": self.name,
            "encoder": cfg.encoder,
            "action_horizon": int(cfg.horizon),
            "action_dim": int(cfg.action_size),
            "action_convention": "sedino-5d",  # dx, dy, dz, dyaw, gripper
            "state_dim": int(cfg.proprio_size),
            "state_convention": "sedino-12d",
            "cameras": cameras,
            "image_keys": [IMAGE_KEYS[c] for c in cameras],
            "image_size": int(cfg.image_size),
            "execution": cfg.execution,
            "ensemble_decay": float(cfg.ensemble_decay),
        }

    def _instruction_rows(self, prompts: list[str]) -> np.ndarray:
        missing = [p for p in dict.fromkeys(prompts) if p not in self._rows]
        if missing:
            self._rows.update(zip(missing, self.model.instruction_table(missing), strict=True))
        return np.stack([self._rows[p] for p in prompts])  # (B, F)

    def infer(self, obs: dict) -> dict:
        """One request (arrays unbatched, or with a leading batch axis) -> {"actions"}; bad requests raise
        SedinoError naming the key and the shape expected."""
        cfg = self.config
        if not isinstance(obs, dict):
            raise SedinoError(f"a request must be a map of observations, got {type(obs).__name__}")
        if STATE_KEY not in obs or PROMPT_KEY not in obs:
            raise SedinoError(f"a request needs {STATE_KEY!r} and {PROMPT_KEY!r}; got keys {sorted(obs)}")
        state = np.asarray(obs[STATE_KEY], np.float32)
        batched = state.ndim == 2
        if state.shape[-1:] != (cfg.proprio_size,) or state.ndim not in (1, 2):
            raise SedinoError(
                f"{STATE_KEY} of shape {state.shape}; expected ({cfg.proprio_size},) or "
                f"(B, {cfg.proprio_size})"
            )
        state = state if batched else state[None]  # (B, 12)
        b = state.shape[0]
        prompts = obs[PROMPT_KEY]
        prompts = [prompts] if isinstance(prompts, str) else list(prompts)
        if len(prompts) != b or not all(isinstance(p, str) for p in prompts):
            expected = f"a list of {b} strings" if batched else "a string"
            raise SedinoError(f"{PROMPT_KEY} must be {expected}")
        images = {}
        for camera in self.cameras:
            key = IMAGE_KEYS[camera]
            if key not in obs:
                raise SedinoError(f"this policy reads the {camera} camera: the request needs {key!r}")
            frames = np.asarray(obs[key])
            frames = frames if batched else frames[None]
            if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != b or frames.shape[-1] != 3:
                raise SedinoError(
                    f"{key} of shape {frames.shape} and dtype {frames.dtype}; expected uint8 (H, W, 3) "
                    f"or (B, H, W, 3) with B = {b}"
                )
            images[camera] = frames
        model_obs = {"proprio": state, "images": images}
        rows = self._instruction_rows(prompts)
        actions = np.asarray(self.model.sample_actions(model_obs, rows), np.float32)
        return {"actions": actions if batched else actions[0]}  # (B, H, A) or (H, A)


class PolicyServer:
    """An asyncio websockets server of one `ServedPolicy`, run in the foreground (`serve_forever`) or in a
    background thread (`start` / `stop`, for tests and benchmarks). Requests are answered one at a time:
    the policy is one jitted program on one device."""

    def __init__(self, policy: ServedPolicy, host: str = "0.0.0.0", port: int = 8000):
        self.policy, self.host, self.port = policy, host, int(port)
        self.requests = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    async def _handler(self, websocket) -> None:
        import websockets

        await websocket.send(wire.packb(self.policy.metadata()))
        while True:
            try:
                message = await websocket.recv()
                start = time.monotonic()
                if isinstance(message, str):
                    raise SedinoError("requests must be binary msgpack frames, got a text frame")
                result = self.policy.infer(wire.unpackb(message))
                result["server_timing"] = {"infer_ms": (time.monotonic() - start) * 1000}
                self.requests += 1
                await websocket.send(wire.packb(result))
            except websockets.ConnectionClosed:
                break
            except Exception:  # the client sees the traceback as a text frame (openpi's convention)
                logger.exception("request failed")
                await websocket.send(traceback.format_exc())
                await websocket.close(
                    code=websockets.frames.CloseCode.INTERNAL_ERROR,
                    reason="Internal server error. Traceback included in previous frame.",
                )
                break

    @staticmethod
    def _health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def _run(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=None,
            process_request=self._health,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]  # the bound port (port 0 picks a free one)
            self._ready.set()
            await self._stop.wait()

    def serve_forever(self) -> None:
        try:
            asyncio.run(self._run())
        except OSError as error:
            reason = error.strerror or error
            raise SedinoError(f"cannot listen on {self.host}:{self.port}: {reason}") from None

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serve from a daemon thread; returns once the port is bound (self.port holds it)."""

        def run():
            self._loop = asyncio.new_event_loop()
            try:
                self._loop.run_until_complete(self._run())
            except BaseException as error:  # reported by start()
                self._error = error
                self._ready.set()
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="sedino-policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise SedinoError(f"the policy server did not start on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10)

    @property
    def uri(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"ws://{host}:{self.port}"


def load_served_policy(checkpoint: str, **paths: Any) -> ServedPolicy:
    """A `sedino train policy` checkpoint (OUT or OUT/policy) ready to serve; `paths` replace the tower
    checkpoints it records (dinov2=, clip=, aligner=)."""
    from sedino_jax.policies.model import PolicyModel

    model = PolicyModel.load(checkpoint, **{k: v for k, v in paths.items() if v})
    return ServedPolicy(model, name=f"policy-{model.config.encoder}")


def warm_up(policy: ServedPolicy, batch_sizes: tuple[int, ...] = (1,)) -> None:
    """Compile the policy for these batch sizes before the first client comes (an XLA compile per shape)."""
    cfg = policy.config
    for b in batch_sizes:
        obs = {STATE_KEY: np.zeros((b, cfg.proprio_size), np.float32), PROMPT_KEY: ["warm up"] * b}
        for camera in policy.cameras:
            obs[IMAGE_KEYS[camera]] = np.zeros((b, cfg.image_size, cfg.image_size, 3), np.uint8)
        policy.infer(obs)
