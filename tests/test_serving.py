"""A policy trained here, served over openpi's websocket protocol and driven by the real `openpi-client`
(installed with `pip install --no-deps openpi-client`: its metadata pins numpy<2, but the client code runs
on numpy 2): served actions equal `PolicyModel.sample_actions` on the same observations, batched requests
answered in one call, errors as text frames. Our msgpack-numpy bytes against openpi-client's; the remote
client's timeouts and retries against servers that never answer or do not exist; the action, state and
image conventions against scipy and openpi-client's image tools; the chunk executor against the rollout's
own ensemble. The closed loop (`evaluate_remote` against the in-process evaluation of the same checkpoint,
and a server killed mid-run) is the slow test at the end.

Tiny towers (tests/tiny_towers.py, converted with `sedino convert`), 28x28 frames (2x2 DINOv2 patches),
a "dino" policy trained for a few steps on synthetic demonstrations. Loopback only (127.0.0.1).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from sedino_jax.cli import main as sedino_main
from sedino_jax.errors import SedinoError
from sedino_jax.policies import wire
from sedino_jax.policies.data import EpisodeWriter
from sedino_jax.policies.remote import (
    ChunkExecutor,
    RemoteClient,
    RemoteError,
    make_requests,
    resize_with_pad,
    to_env_actions,
    to_remote_state,
)

openpi_client = pytest.importorskip("openpi_client")

SIZE = 28
HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[1]
INSTRUCTIONS = ("close the drawer of the cabinet", "put the black bowl on the plate")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A trained "dino" policy checkpoint (tower paths recorded in it)."""
    from tiny_towers import hf_towers

    from train.policy import PolicyTrainConfig, train_policy

    root = tmp_path_factory.mktemp("serving")
    hf_towers(root, image_size=SIZE)
    assert sedino_main(["convert", "dinov2", str(root / "hf_dino"), str(root / "dino")]) == 0
    assert sedino_main(["convert", "clip", str(root / "hf_clip"), str(root / "clip")]) == 0
    rng = np.random.default_rng(0)
    writer = EpisodeWriter(root / "demos", ["agentview"], SIZE, 0.05, shard_steps=50)
    for i, n in enumerate((9, 7, 8, 6)):
        writer.add({"proprio": rng.normal(size=(n, 12)).astype(np.float32),
                    "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
                    "image_agentview": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)},
                   suite="goal", task_id=i % 2, instruction=INSTRUCTIONS[i % 2], seed=i, success=True)
    writer.close(collected=4, kept=4, failed=0)
    config = PolicyTrainConfig(demos=str(root / "demos"), out=str(root / "run"), encoder="dino",
                               dinov2=str(root / "dino"), clip=str(root / "clip"), steps=6, batch_size=8,
                               lr=1e-2, horizon=3, width=32, mlp_dim=64, grid=2, tower_size=SIZE,
                               save_every=6, warmup=1, ema=0.0)
    train_policy(config, progress=False)
    return root / "run"


@pytest.fixture(scope="module")
def model(run):
    from sedino_jax.policies.model import PolicyModel

    return PolicyModel.load(run)


@pytest.fixture(scope="module")
def server(run):
    from sedino_jax.policies.server import PolicyServer, load_served_policy

    srv = PolicyServer(load_served_policy(str(run)), HOST, 0).start()
    yield srv
    srv.stop()


def _obs(b: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"proprio": rng.normal(size=(b, 12)).astype(np.float32),
            "image_agentview": rng.integers(0, 256, (b, SIZE, SIZE, 3), dtype=np.uint8)}


# ------------------------------------------------------------------------------------------ wire format
def test_msgpack_numpy_bytes_are_openpi_clients():
    from openpi_client import msgpack_numpy

    message = {"observation/state": np.arange(12, dtype=np.float32), "prompt": "open the drawer",
               "observation/image": np.zeros((2, 4, 4, 3), np.uint8), "n": np.int64(3), "f": np.float32(0.5),
               "nested": [{"a": np.eye(2)}, None, True, 1.5]}
    ours = wire.packb(message)
    assert ours == msgpack_numpy.packb(message)
    back = msgpack_numpy.unpackb(ours)
    np.testing.assert_array_equal(back["observation/image"], message["observation/image"])
    again = wire.unpackb(msgpack_numpy.packb(message))
    assert again["prompt"] == "open the drawer" and again["n"] == 3 and again["n"].dtype == np.int64
    assert again["f"].dtype == np.float32 and again["nested"][1:] == [None, True, 1.5]
    np.testing.assert_array_equal(again["nested"][0]["a"], np.eye(2))
    with pytest.raises(SedinoError, match="object"):
        wire.packb({"x": np.array([object()])})


# ------------------------------------------------------------------------------------------ the server
def test_openpi_client_gets_the_policys_own_actions(server, model):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host=HOST, port=server.port)
    meta = client.get_server_metadata()
    assert meta["action_horizon"] == 3 and meta["action_dim"] == 5 and meta["cameras"] == ["agentview"]
    assert meta["image_size"] == SIZE and meta["image_keys"] == ["observation/image"]
    obs = _obs(3)
    for i in range(3):  # one world per request, as openpi's LIBERO example sends them
        frame, state = obs["image_agentview"][i], obs["proprio"][i]
        reply = client.infer({"observation/image": frame, "observation/state": state,
                              "observation/wrist_image": frame, "prompt": INSTRUCTIONS[i % 2]})
        ref = model.sample_actions({"rgb": frame[None], "proprio": state[None]}, [INSTRUCTIONS[i % 2]])
        assert reply["actions"].shape == (3, 5) and reply["actions"].dtype == np.float32
        np.testing.assert_array_equal(reply["actions"], np.asarray(ref)[0])
    batched = client.infer({"observation/image": obs["image_agentview"], "observation/state": obs["proprio"],
                            "prompt": [INSTRUCTIONS[i % 2] for i in range(3)]})
    ref = model.sample_actions({"rgb": obs["image_agentview"], "proprio": obs["proprio"]},
                               [INSTRUCTIONS[i % 2] for i in range(3)])
    np.testing.assert_array_equal(batched["actions"], np.asarray(ref))  # (B, H, A) from one call
    before = server.requests
    with pytest.raises(RuntimeError, match="observation/image"):  # a text frame: openpi's error convention
        client.infer({"observation/state": obs["proprio"][0], "prompt": "x"})
    assert server.requests == before
    fresh = WebsocketClientPolicy(host=HOST, port=server.port)  # the server itself goes on
    again = fresh.infer({"observation/image": obs["image_agentview"][0],
                         "observation/state": obs["proprio"][0], "prompt": INSTRUCTIONS[0]})
    assert again["actions"].shape == (3, 5)


def test_remote_client_times_out_and_retries_then_says_so():
    """A server that sends its metadata and never answers, and an address where nothing listens."""
    import asyncio

    from websockets.asyncio.server import serve

    ready, stop, port = threading.Event(), [], []

    async def silent(ws):
        await ws.send(wire.packb({"policy": "silent"}))
        await asyncio.sleep(60)

    async def main():
        async with serve(silent, HOST, 0) as srv:
            port.append(srv.sockets[0].getsockname()[1])
            ready.set()
            while not stop:
                await asyncio.sleep(0.05)

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    assert ready.wait(10)
    t0 = time.monotonic()
    client = RemoteClient(f"ws://{HOST}:{port[0]}", timeout=0.5, retries=1, backoff=0.1)
    assert client.connect()["policy"] == "silent"
    with pytest.raises(RemoteError, match=r"did not answer after 2 attempts.*no reply within 0.5 s"):
        client.infer({"x": np.zeros(1)})
    assert time.monotonic() - t0 < 10
    client.close()
    stop.append(True)
    with socket.socket() as s:  # a port nothing listens on
        s.bind((HOST, 0))
        dead = s.getsockname()[1]
    with pytest.raises(RemoteError, match=f"ws://{HOST}:{dead} did not answer after 3 attempts"):
        RemoteClient(f"ws://{HOST}:{dead}", timeout=0.5, retries=2, backoff=0.05).connect()
    with pytest.raises(SedinoError, match="ws://HOST:PORT"):
        RemoteClient("http://example")


def test_remote_client_batched_and_concurrent_requests_agree(server, model):
    obs = _obs(4, seed=3)
    prompts = [INSTRUCTIONS[i % 2] for i in range(4)]
    with RemoteClient(server.uri) as client:
        assert client.connect()["encoder"] == "dino"
        batched = client.infer(make_requests(obs, prompts))["actions"]
        replies = client.infer_many(make_requests(obs, prompts, batch=False))  # 4 concurrent connections
        single = np.stack([r["actions"] for r in replies])
    ref = model.sample_actions({"rgb": obs["image_agentview"], "proprio": obs["proprio"]}, prompts)
    ref = np.asarray(ref)
    np.testing.assert_array_equal(batched, ref)
    np.testing.assert_allclose(single, ref, rtol=1e-5, atol=1e-6)  # batch of 1 vs 4: same maths


# ------------------------------------------------------------------------------------------ conventions
def test_the_parsers_choices_are_the_librarys():
    from sedino_jax.cli import eval as eval_cli
    from sedino_jax.policies import remote

    assert eval_cli.REMOTE_EXECUTIONS == remote.EXECUTIONS
    assert eval_cli.REMOTE_CONVENTIONS == remote.ACTION_CONVENTIONS == remote.STATE_CONVENTIONS


def test_libero_actions_drop_roll_and_pitch_with_a_warning():
    a = np.arange(2 * 3 * 7, dtype=np.float32).reshape(2, 3, 7) / 50
    warned: list = []
    with pytest.warns(UserWarning, match="roll/pitch"):
        out = to_env_actions(a, "libero", warn=warned)
    np.testing.assert_array_equal(out, a[..., [0, 1, 2, 5, 6]])
    to_env_actions(a, "libero", warn=warned)  # warned once only (pytest would fail on an unexpected one)
    quiet = a.copy()
    quiet[..., 3:5] = 0
    np.testing.assert_array_equal(to_env_actions(quiet, "libero"), quiet[..., [0, 1, 2, 5, 6]])
    with pytest.raises(RemoteError, match="7-D actions; --actions sedino"):
        to_env_actions(a, "sedino")


def test_libero_state_is_position_axis_angle_and_fingers():
    from scipy.spatial.transform import Rotation

    from sedino_jax.sim.env import R_DOWN
    from sedino_jax.sim.scene import FINGER_OPEN_HALF_GAP

    yaw = np.array([0.0, 0.4, -1.2, np.pi / 2, 3.0])
    proprio = np.zeros((5, 12), np.float32)
    proprio[:, :3] = np.arange(15).reshape(5, 3) / 10
    proprio[:, 3], proprio[:, 4], proprio[:, 5] = np.sin(yaw), np.cos(yaw), [0, 0.25, 0.5, 1, 0.9]
    state = to_remote_state(proprio, "libero")
    assert state.shape == (5, 8)
    np.testing.assert_allclose(state[:, :3], proprio[:, :3])
    for i, a in enumerate(yaw):
        r = Rotation.from_rotvec([0, 0, a]).as_matrix() @ R_DOWN
        ref = Rotation.from_matrix(r).as_rotvec()
        # a rotation by pi has two axis-angle forms (v and -v); compare the rotations they make
        np.testing.assert_allclose(Rotation.from_rotvec(state[i, 3:6]).as_matrix(), r, atol=1e-5)
        assert np.linalg.norm(state[i, 3:6]) == pytest.approx(np.linalg.norm(ref), abs=1e-5)
    np.testing.assert_allclose(state[:, 6], (1 - proprio[:, 5]) * FINGER_OPEN_HALF_GAP, rtol=1e-6)
    np.testing.assert_allclose(state[:, 7], -state[:, 6])
    np.testing.assert_array_equal(to_remote_state(proprio, "sedino"), proprio)


def test_images_resize_with_pad_as_openpi_and_rotate():
    from openpi_client import image_tools

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (2, 30, 48, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_with_pad(frames, 64), image_tools.resize_with_pad(frames, 64, 64))
    req = make_requests({"proprio": np.zeros((2, 12)), "image_agentview": frames}, ["a", "b"], rotate=180)
    np.testing.assert_array_equal(req["observation/image"], frames[:, ::-1, ::-1])
    assert "observation/wrist_image" not in req and req["prompt"] == ["a", "b"]


def test_chunk_executor_is_the_rollouts_ensemble_and_openpis_replanning():
    import jax.numpy as jnp

    from sedino_jax.policies.ensemble import EnsembleState, ensemble

    rng = np.random.default_rng(2)
    n, h, steps = 3, 4, 9
    chunks = rng.uniform(-1, 1, (steps, n, h, 5)).astype(np.float32)
    ex = ChunkExecutor(n, "ensemble", ensemble_decay=0.3)
    states = [EnsembleState(jnp.zeros((h, h, 5)), jnp.zeros((), jnp.int32)) for _ in range(n)]
    for t in range(steps):
        assert ex.needs().all()
        ex.update(np.arange(n), chunks[t])
        ours = ex.actions()
        for i in range(n):
            ref, states[i] = ensemble(states[i], jnp.asarray(chunks[t, i]), 0.3)
            np.testing.assert_allclose(ours[i], np.asarray(ref), rtol=1e-6, atol=1e-6)
    partly = ChunkExecutor(n, "ensemble")  # world 2 is never asked (its episode ended): zeros, no 0 / 0
    partly.update(np.arange(2), chunks[0][:2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        acts = partly.actions()
    np.testing.assert_array_equal(acts[2], 0.0)
    np.testing.assert_allclose(acts[:2], chunks[0][:2, 0], rtol=1e-6)
    first = ChunkExecutor(n, "first")
    first.update(np.arange(n), chunks[0])
    np.testing.assert_array_equal(first.actions(), chunks[0][:, 0])
    replan = ChunkExecutor(n, "first", replan_steps=3)  # openpi: ask every 3 steps, run the chunk in order
    asked = []
    for t in range(7):
        need = np.flatnonzero(replan.needs())
        asked.append(len(need))
        if len(need):
            replan.update(need, chunks[t][need])
        np.testing.assert_array_equal(replan.actions(), chunks[3 * (t // 3)][:, t % 3])
    assert asked == [n, 0, 0, n, 0, 0, n]
    with pytest.raises(SedinoError, match="open-loop"):
        ChunkExecutor(n, "ensemble", replan_steps=2)


# ------------------------------------------------------------------------------------------ closed loop
def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _serve(run) -> tuple[subprocess.Popen, str]:
    """`sedino serve policy` in a child process; returns once it accepts connections (bounded wait)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    argv = [sys.executable, "-m", "sedino_jax.cli", "serve", "policy", "--checkpoint", str(run),
            "--host", HOST, "--port", str(port)]
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited: {proc.stdout.read()}")
        try:
            with socket.create_connection((HOST, port), timeout=1):
                return proc, f"ws://{HOST}:{port}"
        except OSError:
            time.sleep(0.5)
    proc.kill()
    raise AssertionError("the server did not start within 240 s")


class KillingClient(RemoteClient):
    """A remote client that kills the server process just before its request number `at`."""

    def __init__(self, uri, proc, at, **kw):
        super().__init__(uri, **kw)
        self.proc, self.at = proc, at

    def infer(self, obs, slot=0):
        if self.requests == self.at:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        return super().infer(obs, slot)


@pytest.mark.slow
def test_remote_evaluation_equals_the_local_one_and_a_killed_server_leaves_a_partial_result(
    run, model, tmp_path
):
    from eval.policy import evaluate_policy, write_outputs
    from eval.remote import RemoteEvalError, evaluate_remote

    progress = bool(os.environ.get("SEDINO_TEST_PROGRESS"))  # progress bars when debugging the slow run
    kw = dict(episodes=1, num_envs=5, seed=123, max_steps=6, progress=progress)
    local = evaluate_policy(model, "goal", **kw)
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    env = TabletopEnv(EnvConfig(suite="goal", camera="agentview", image_size=(SIZE, SIZE)))  # compiled once
    proc, uri = _serve(run)
    try:
        remote = evaluate_remote(uri, "goal", env=env, **kw)
        assert remote["requests"] == 12  # 2 rounds x 6 steps, one batched request each
        killing = KillingClient(uri, proc, at=8, timeout=5, retries=1, backoff=0.1)
        with pytest.raises(RemoteEvalError, match="did not answer") as caught:
            evaluate_remote(killing, "goal", env=env, **kw)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    for key in ("success", "length", "seed", "task_id"):
        assert [r[key] for r in remote["episode_results"]] == [r[key] for r in local["episode_results"]]
    # the server's batched head and the scan's vmapped one round floats differently: measured 1.3e-4 relative
    # on the jerk (third differences of 6-step paths), far less on the path length
    for key, rtol in (("jerk", 1e-3), ("path_length", 1e-4)):
        np.testing.assert_allclose([r[key] for r in remote["episode_results"]],
                                   [r[key] for r in local["episode_results"]], rtol=rtol)
    for key in ("success_rate", "ci95", "mean_length", "episodes"):
        assert remote["suites"]["goal"][key] == local["suites"]["goal"][key]
    partial = caught.value.partial
    assert partial["partial"] and partial["episodes_planned"] == 10
    rows = partial["episode_results"]
    assert 5 <= len(rows) < 10  # the first round (5 episodes), and the second round's finished worlds
    assert [r["seed"] for r in rows[:5]] == [r["seed"] for r in local["episode_results"][:5]]
    by_seed = {r["seed"]: r for r in local["episode_results"]}
    for r in rows:  # every kept episode is the local one
        assert (r["success"], r["length"]) == (by_seed[r["seed"]]["success"], by_seed[r["seed"]]["length"])
    write_outputs(partial, tmp_path / "partial.json")
    assert "partial" in (tmp_path / "partial.json").read_text()
