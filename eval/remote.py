"""Closed-loop evaluation of a policy served elsewhere (`sedino eval policy --remote ws://HOST:PORT`).

N worlds run in lockstep: a jitted, vmapped env step (physics and the cameras' renders on the device) and
a host loop that, every step, sends the observations of the worlds still running to the policy server
(one batched request, or one request per world over concurrent connections with `batch=False`) and
turns the returned chunks into actions (`policies.remote.ChunkExecutor`: the chunking and ensembling
options of local policies). Episodes, seeds, step budgets, metrics and output files are those of
`eval.policy.evaluate_policy` (episode e: task e % num_tasks, PRNGKey(seed + e)), so a checkpoint served
by `sedino serve policy` scores what the same checkpoint scores in process.

A server that dies or stops answering ends the run with `RemoteEvalError`, which carries the partial
result: every episode that had finished (earlier rounds, and the worlds of the current round that had
already succeeded or run out of steps), marked `"partial": true` with the error.
"""

from __future__ import annotations

import dataclasses
import time
import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.policies import metrics
from sedino_jax.policies.remote import ChunkExecutor, RemoteClient, RemoteError, make_requests, to_env_actions

DEFAULT_CAMERAS = ("agentview", "wrist")  # what openpi's LIBERO example sends
RECORD_EVERY, RECORD_SIZE = 2, (96, 96)  # as the jitted rollout records its video
_RENDERERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # env -> {(camera, size): jitted fn}


class RemoteEvalError(RemoteError):
    """The server failed mid-run; `partial` holds the result of the episodes that had finished."""

    def __init__(self, message: str, partial: dict):
        super().__init__(message)
        self.partial = partial


def _renderer(env, camera: str, size: tuple[int, int]):
    """jit(vmap(render)) of one extra camera over the worlds' states, compiled once per env and setting."""
    import jax

    from sedino_jax.sim import render, xla

    table = _RENDERERS.setdefault(env, {})
    key = (camera, tuple(size))
    if key not in table:
        cid = env.mj_model.camera(camera).id

        def draw(data, geom_rgb):
            return render.render(env, data, cid, size, geom_rgb, env.config.ray_caster)["rgb"]

        table[key] = xla.jit(lambda states: jax.vmap(draw)(states.data, states.info["geom_rgb"]))
    return table[key]


def _observe(env, states, worlds: np.ndarray, cameras: Sequence[str], size: int) -> dict[str, np.ndarray]:
    """The host copy of the observations the server needs, for the given worlds only."""
    obs = {"proprio": np.asarray(states.obs["proprio"])[worlds]}
    for cam in cameras:
        if cam == env.config.camera:
            frames = np.asarray(states.obs["rgb"])
        else:
            frames = np.asarray(_renderer(env, cam, (size, size))(states))
        obs[f"image_{cam}"] = frames[worlds]
    return obs


def _ask(client: RemoteClient, obs: dict, prompts: list[str], remote_batch: int, **conventions) -> np.ndarray:
    """The chunks (n, H, A) of n worlds: one batched request (remote_batch 0), else groups of remote_batch
    worlds over concurrent connections (remote_batch 1: one unbatched request per world, as openpi's LIBERO
    client sends them)."""
    n = len(prompts)
    if remote_batch <= 0 or remote_batch >= n:
        return np.asarray(client.infer(make_requests(obs, prompts, batch=True, **conventions))["actions"])
    if remote_batch == 1:
        replies = client.infer_many(make_requests(obs, prompts, batch=False, **conventions))
        return np.stack([np.asarray(r["actions"]) for r in replies])
    groups = [slice(i, i + remote_batch) for i in range(0, n, remote_batch)]
    reqs = [make_requests({k: v[g] for k, v in obs.items()}, prompts[g], batch=True, **conventions)
            for g in groups]
    return np.concatenate([np.asarray(r["actions"]) for r in client.infer_many(reqs)])


@dataclasses.dataclass
class _Session:
    """One remote evaluation: the client, the conventions of its requests, and the running totals."""

    client: RemoteClient
    cameras: list[str]
    size: int  # the frames' side (the env renders at it)
    execution: str
    decay: float
    replan_steps: int
    remote_batch: int
    request: dict  # make_requests' conventions: state, rotate, image_size
    actions: str
    record: int
    warned: list = dataclasses.field(default_factory=list)
    steps: int = 0  # world steps run
    seconds: float = 0.0  # in the rounds' loops
    asked_steps: int = 0  # steps that asked the server
    error: RemoteError | None = None  # the server's failure, which ends the run


def _round(sess: _Session, env_s, fns, ep: np.ndarray, worlds: int, limits: np.ndarray, num_steps: int,
           seed: int, first: bool) -> tuple[dict[str, np.ndarray], list]:
    """Episodes `ep` (at most `worlds`) in lockstep until each succeeds or runs out of steps: their
    task_id, seed, success, length and tcp path (N, T + 1, 3) for the worlds kept (after a server failure,
    those whose episode had ended), and the agentview frames recorded (the first round only)."""
    import jax
    import jax.numpy as jnp

    vreset, vstep = fns
    n = len(ep)
    ep = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])  # the last round: pad with copies
    task_ids = (ep % env_s.num_tasks).astype(np.int32)
    states = vreset(
        jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + ep, jnp.int32)), jnp.asarray(task_ids)
    )
    prompts = [env_s.instructions[t] for t in task_ids]
    executor = ChunkExecutor(worlds, sess.execution, ensemble_decay=sess.decay,
                             replan_steps=sess.replan_steps)
    limit = limits[task_ids]
    finished = np.arange(worlds) >= n  # padded copies never ask the server
    success, length = np.zeros(worlds, bool), np.zeros(worlds, np.int32)
    tcp = [np.asarray(states.obs["proprio"][:, :3])]
    recorded = []
    t0 = time.perf_counter()
    try:
        for t in range(num_steps):
            active = ~finished
            if not active.any():
                break
            ask = np.flatnonzero(executor.needs() & active)
            if len(ask):
                obs = _observe(env_s, states, ask, sess.cameras, sess.size)
                chunks = _ask(sess.client, obs, [prompts[i] for i in ask], sess.remote_batch, **sess.request)
                chunks = to_env_actions(np.asarray(chunks), sess.actions, warn=sess.warned)
                if chunks.ndim != 3 or chunks.shape[0] != len(ask):
                    raise RemoteError(
                        f"the server returned actions of shape {chunks.shape}; expected "
                        f"({len(ask)}, H, 5) for {len(ask)} worlds"
                    )
                executor.update(ask, chunks)
                sess.asked_steps += 1
            act = executor.actions()
            act[finished] = 0.0
            states = vstep(states, jnp.asarray(act))
            ok = np.asarray(states.info["success"])
            success |= active & ok
            length = np.where(finished, length, t + 1)
            finished = finished | ok | (t + 1 >= limit)
            tcp.append(np.asarray(states.obs["proprio"][:, :3]))
            sess.steps += worlds
            if sess.record and first and t % RECORD_EVERY == 0:
                k = min(sess.record, worlds)
                sub = jax.tree.map(lambda x, k=k: x[:k], states)
                recorded.append(np.asarray(_renderer(env_s, "agentview", RECORD_SIZE)(sub)))
    except RemoteError as err:
        sess.error = err
    sess.seconds += time.perf_counter() - t0
    tcp = np.stack(tcp, 1)  # (N, T' + 1, 3)
    if tcp.shape[1] < num_steps + 1:  # stopped early: hold the last position
        tcp = np.concatenate([tcp, np.repeat(tcp[:, -1:], num_steps + 1 - tcp.shape[1], 1)], 1)
    keep = np.arange(worlds) < n
    if sess.error is not None:
        keep &= finished  # the worlds whose episode had ended before the server failed
    columns = {"task_id": task_ids, "seed": seed + ep, "success": success, "length": length, "tcp": tcp}
    return {key: value[keep] for key, value in columns.items()}, recorded


def _suite(sess: _Session, env_s, ids: np.ndarray, num_envs: int, seed: int, max_steps: int | None,
           progress: bool) -> tuple[list[dict], Any, np.ndarray | None]:
    """Episodes `ids` of one suite's env, in rounds of worlds: (episode records, mean paths or None, the
    recorded frames (F, k, H, W, 3) or None); stops after the round in which the server failed."""
    import jax
    from tqdm import tqdm

    from eval.policy_host import host_fns
    from eval.policy_results import mean_paths
    from sedino_jax.sim import rollout

    s = env_s.config.suite
    worlds, _ = rollout.check_counts(num_envs, len(ids), seed + int(ids.max()) - len(ids) + 1)
    worlds, rounds, note = rollout.plan_rounds(worlds, len(ids), jax.default_backend())
    if note and progress:
        print(note)
    limits = np.asarray(env_s.tables.max_steps)
    if max_steps is not None:
        limits = np.minimum(limits, max_steps)
    num_steps = int(limits.max())
    fns = host_fns(env_s)
    parts: dict[str, list] = {k: [] for k in ("task_id", "seed", "success", "length", "tcp")}
    recorded = []
    for r in tqdm(range(rounds), desc=f"{s}/remote", unit="round", disable=not progress):
        kept, frames = _round(sess, env_s, fns, ids[r * worlds : (r + 1) * worlds], worlds, limits, num_steps,
                              seed, r == 0)
        for key, value in kept.items():
            parts[key].append(value)
        recorded += frames
        if sess.error is not None:
            break
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    records = metrics.episode_records(
        s, cat["task_id"], cat["seed"], cat["success"], cat["length"], cat["tcp"],
        env_s.instructions, env_s.config.ctrl_dt,
    )
    paths = mean_paths(cat["task_id"], cat["tcp"], cat["length"]) if len(cat["task_id"]) else None
    return records, paths, np.stack(recorded) if recorded else None


def _envs(env: Any, suite: str, cameras: list[str], size: int) -> list:
    """The env given, else one per suite of `suite` rendering cameras[0] at size x size; an env that does
    not render what the server needs is a SedinoError."""
    from eval.policy_results import suites_of
    from sedino_jax.sim.env import CAMERAS, EnvConfig, TabletopEnv

    envs = [env] if env is not None else [
        TabletopEnv(EnvConfig(suite=s, camera=cameras[0] if cameras else None, image_size=(size, size)))
        for s in suites_of(suite)
    ]
    for e in envs:
        if cameras and (e.config.camera not in CAMERAS or tuple(e.config.image_size) != (size, size)):
            raise SedinoError(
                f"the env renders {e.config.camera} at {e.config.image_size}; the server needs {size}x{size}"
            )
    return envs


def evaluate_remote(
    uri: str | RemoteClient,
    suite: str = "spatial",
    *,
    episodes: int = 10,
    episode_ids: Sequence[int] | None = None,
    num_envs: int = 64,
    seed: int | None = None,
    max_steps: int | None = None,
    remote_batch: int = 0,
    execution: str | None = None,
    ensemble_decay: float | None = None,
    replan_steps: int = 0,
    actions: str = "sedino",
    state: str = "sedino",
    cameras: Sequence[str] | None = None,
    image_size: int | None = None,
    image_rotate: int = 0,
    send_size: int | None = None,
    timeout: float = 30.0,
    retries: int = 2,
    record: int = 0,
    env: Any = None,
    progress: bool = True,
) -> dict:
    """Evaluate the policy served at `uri` (or through a ready `RemoteClient`) on `suite`; returns the
    results dict of `evaluate_policy` plus "remote" fields (address, server metadata, batching, mean
    round-trip ms per step). `remote_batch`: worlds per request (0: all in one). `cameras` / `image_size`
    default to what the server's metadata asks for (else agentview + wrist at 224); `execution` /
    `ensemble_decay` to the server's (else "first" / 0.01).
    `send_size` resizes the frames with padding before sending; `image_rotate` turns them (0 or 180)."""
    from eval.policy_results import DEFAULT_SEED, finish_results

    seed = DEFAULT_SEED if seed is None else seed
    if episodes < 1:
        raise SedinoError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    client = uri if isinstance(uri, RemoteClient) else RemoteClient(uri, timeout=timeout, retries=retries)
    meta = client.connect()
    if cameras is None:
        cameras = meta.get("cameras", list(DEFAULT_CAMERAS)) if "protocol" in meta else list(DEFAULT_CAMERAS)
    cameras = list(cameras)
    unknown = [c for c in cameras if c not in ("agentview", "wrist")]
    if unknown:
        raise SedinoError(f"--cameras: openpi requests carry agentview and wrist images, not {unknown[0]!r}")
    size = int(image_size or meta.get("image_size", 224))
    execution = execution or meta.get("execution", "first")
    decay = float(meta.get("ensemble_decay", 0.01) if ensemble_decay is None else ensemble_decay)
    sess = _Session(client, cameras, size, execution, decay, replan_steps, remote_batch,
                    dict(state=state, rotate=image_rotate, image_size=send_size), actions, record)
    records: list[dict] = []
    paths: dict = {}
    frames_out: dict = {}
    planned = 0
    for env_s in _envs(env, suite, cameras, size):
        s = env_s.config.suite
        ids = np.arange(episodes * env_s.num_tasks) if episode_ids is None else np.asarray(episode_ids)
        planned += len(ids)
        suite_records, suite_paths, frames = _suite(sess, env_s, ids, num_envs, seed, max_steps, progress)
        records += suite_records
        if suite_paths is not None:
            paths[s] = suite_paths
        if frames is not None:
            frames_out[s] = frames  # (F, k, H, W, 3)
        if sess.error is not None:
            break
    client.close()
    extra = {
        "episodes_per_task": episodes,
        "seed": seed,
        "num_envs": num_envs,
        "max_steps": max_steps,
        "remote": client.uri,
        "remote_batch": int(remote_batch),
        "server": {k: v for k, v in meta.items() if isinstance(v, str | int | float | bool | list)},
        "execution": execution,
        "replan_steps": int(replan_steps),
        "conventions": {"actions": actions, "state": state, "cameras": cameras, "image_size": size,
                        "image_rotate": image_rotate, "send_size": send_size},
        "round_trip_ms_per_step": 1000 * client.seconds / sess.asked_steps if sess.asked_steps else None,
        "requests": client.requests,
    }
    out = finish_results(records, paths, sess.steps, sess.seconds, str(meta.get("policy", "remote")), extra)
    if frames_out:
        out["_frames"] = frames_out
    if sess.error is not None:
        error = sess.error
        out["partial"] = True
        out["episodes_planned"] = planned
        out["error"] = str(error)
        raise RemoteEvalError(f"{error} ({len(records)} of {planned} episodes finished)", out)
    return out
