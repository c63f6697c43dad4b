"""Closed-loop evaluation of a host-side policy (`evaluate_host`): any Python callable (obs dict of (N, ...)
numpy arrays, instructions) -> (N, 5) actions, e.g. a client of a VLA served elsewhere, runs the episodes of
`eval.policy.evaluate_policy` (same seeds, step budgets, episode ends and metrics) in a host loop over the
batched, jitted env. `ModelClient` makes such a policy of a `PolicyModel`.
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from eval.policy_results import DEFAULT_SEED, finish_results, mean_paths, suites_of
from sedino_jax.errors import SedinoError
from sedino_jax.log import get_logger
from sedino_jax.policies import metrics

log = get_logger(__name__)

HostPolicy = Callable[[dict, list], Any]
_HOST_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # env -> (vreset, vstep), compiled once


def host_fns(env) -> tuple[Callable, Callable]:
    """The env's batched reset (from the rollout's key split) and step, jitted once per env."""
    import jax

    from sedino_jax.sim import xla

    if env not in _HOST_FNS:

        def reset_one(rng, task_id):
            k_reset, _, _ = jax.random.split(rng, 3)  # the rollout's split: reset, policy init, policy steps
            return env.reset(k_reset, task_id)

        _HOST_FNS[env] = (xla.jit(jax.vmap(reset_one)), xla.jit(jax.vmap(env.step)))
    return _HOST_FNS[env]


class ModelClient:
    """A host-side policy made from a `PolicyModel` (a stand-in for a remote VLA client): numpy obs of N
    worlds and their instructions -> (N, 5) actions, keeping each world's ensemble state between calls.
    `reset(n)` starts n fresh worlds (`evaluate_host` calls it before each round)."""

    def __init__(self, model: Any, env: Any = None):
        import jax

        self.model = model
        self.policy = model.policy(env)  # env: for policies that read the env State (PolicyModel.policy)
        self.params = model.rollout_params
        self._act = jax.jit(jax.vmap(self.policy.act, in_axes=(None, 0, 0, 0, 0)))
        self._rows: dict[str, np.ndarray] = {}
        self.state = None

    def reset(self, n: int) -> None:
        import jax

        keys = jax.random.split(jax.random.PRNGKey(0), n)
        spec = {"proprio": None, "rgb": None} if self.model.config.encoder != "none" else {"proprio": None}
        self.state = jax.vmap(lambda k: self.policy.init(k, spec))(keys)

    def __call__(self, obs: dict, instructions: list[str]) -> np.ndarray:
        import jax
        import jax.numpy as jnp

        missing = [t for t in dict.fromkeys(instructions) if t not in self._rows]
        if missing:
            self._rows.update(zip(missing, self.model.instruction_table(missing), strict=True))
        rows = jnp.asarray(np.stack([self._rows[t] for t in instructions]))
        n = rows.shape[0]
        if self.state is None:
            self.reset(n)
        keys = jax.random.split(jax.random.PRNGKey(1), n)
        obs = {k: jnp.asarray(v) for k, v in obs.items() if k in ("proprio", "rgb")}
        actions, self.state = self._act(self.params, self.state, obs, rows, keys)
        return np.asarray(actions)


def evaluate_host(
    policy_fn: HostPolicy,
    suite: str = "spatial",
    *,
    env: Any = None,
    episodes: int = 10,
    episode_ids: Sequence[int] | None = None,
    num_envs: int = 64,
    seed: int = DEFAULT_SEED,
    max_steps: int | None = None,
    env_kwargs: dict | None = None,
    progress: bool = True,
    name: str = "host",
) -> dict:
    """The same evaluation with a host-side policy: `policy_fn(obs, instructions) -> actions (N, 5)`, where
    obs holds numpy arrays (N, ...) ("proprio", and "rgb"/"depth"/"segmentation" with a camera in
    `env_kwargs`) and instructions the N worlds' instruction strings; `policy_fn.reset(n)`, if it exists, is
    called before each round of n worlds. Episodes, seeds, step budgets and metrics are those of
    `evaluate_policy` (episode e: task e % num_tasks, PRNGKey(seed + e)). `env` replaces the suite's env (its
    compiled reset/step are reused across calls); `episode_ids` picks the episodes e to run instead of
    0 .. episodes * num_tasks - 1."""
    from sedino_jax.sim.env import EnvConfig, TabletopEnv

    if episodes < 1:
        raise SedinoError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    records, paths, tcp_paths = [], {}, {}
    steps, seconds = 0, 0.0
    envs = (
        [env]
        if env is not None
        else [TabletopEnv(EnvConfig(suite=s, **(env_kwargs or {}))) for s in suites_of(suite)]
    )
    for env_s in envs:
        s = env_s.config.suite
        ids = np.arange(episodes * env_s.num_tasks) if episode_ids is None else np.asarray(episode_ids)
        cat, suite_steps, suite_seconds = _host_suite(policy_fn, env_s, ids, num_envs, seed, max_steps,
                                                      progress, name)
        steps += suite_steps
        seconds += suite_seconds
        records += metrics.episode_records(
            s,
            cat["task_id"],
            cat["seed"],
            cat["success"],
            cat["length"],
            cat["tcp"],
            env_s.instructions,
            env_s.config.ctrl_dt,
        )
        paths[s] = mean_paths(cat["task_id"], cat["tcp"], cat["length"])
        tcp_paths[s] = cat["tcp"]
    out = finish_results(
        records,
        paths,
        steps,
        seconds,
        name,
        {"episodes_per_task": episodes, "seed": seed, "num_envs": num_envs, "max_steps": max_steps},
    )
    out["_tcp_paths"] = tcp_paths  # suite -> (E, T + 1, 3) TCP paths; not written to the JSON
    return out


def _host_suite(policy_fn: HostPolicy, env: Any, ids: np.ndarray, num_envs: int, seed: int,
                max_steps: int | None, progress: bool, name: str) -> tuple[dict, int, float]:
    """Episodes `ids` of one suite's env in rounds of worlds (the last padded with copies): (their arrays
    task_id, seed, success, length (E,) and tcp (E, T + 1, 3); world-steps stepped; seconds stepping)."""
    import jax
    from tqdm import tqdm

    from sedino_jax.sim import rollout

    worlds, _ = rollout.check_counts(num_envs, len(ids), seed + int(ids.max()) - len(ids) + 1)
    worlds, rounds, note = rollout.plan_rounds(worlds, len(ids), jax.default_backend())
    if note:
        log.info(note)
    limits = np.asarray(env.tables.max_steps)
    if max_steps is not None:
        limits = np.minimum(limits, max_steps)
    num_steps = int(limits.max())
    parts: dict[str, list] = {k: [] for k in ("task_id", "seed", "success", "length", "tcp")}
    steps, seconds = 0, 0.0
    bar = tqdm(range(rounds), desc=f"{env.config.suite}/{name} (host)", unit="round", disable=not progress)
    for r in bar:
        ep = ids[r * worlds : (r + 1) * worlds]
        n = len(ep)
        ep = np.concatenate([ep, np.repeat(ep[-1:], worlds - n)])  # the last round: pad with copies
        out, round_seconds = _host_round(policy_fn, env, ep, seed, limits, num_steps)
        seconds += round_seconds
        steps += worlds * num_steps
        parts["task_id"].append(out["task_id"][:n])
        parts["seed"].append((seed + ep)[:n])
        parts["success"].append(out["success"][:n])
        parts["length"].append(out["length"][:n])
        parts["tcp"].append(out["tcp"][:n])  # (n, T + 1, 3)
    return {k: np.concatenate(v) for k, v in parts.items()}, steps, seconds


def _host_round(policy_fn: HostPolicy, env: Any, ep: np.ndarray, seed: int, limits: np.ndarray,
                num_steps: int) -> tuple[dict, float]:
    """Episodes `ep` in one round of len(ep) worlds, `num_steps` steps of the policy on the host: (task_id,
    success, length (N,) and tcp (N, T + 1, 3) of the round's worlds; seconds spent in the step loop)."""
    import jax
    import jax.numpy as jnp

    vreset, vstep = host_fns(env)
    worlds = len(ep)
    task_ids = (ep % env.num_tasks).astype(np.int32)
    states = vreset(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seed + ep, jnp.int32)), jnp.asarray(task_ids))
    instructions = [env.instructions[t] for t in task_ids]
    if hasattr(policy_fn, "reset"):
        policy_fn.reset(worlds)
    limit = limits[task_ids]
    finished, success = np.zeros(worlds, bool), np.zeros(worlds, bool)
    length = np.zeros(worlds, np.int32)
    tcp = [np.asarray(states.obs["proprio"][:, :3])]
    t0 = time.perf_counter()
    for t in range(num_steps):
        obs = {k: np.asarray(v) for k, v in states.obs.items()}
        actions = np.asarray(policy_fn(obs, instructions), np.float32)
        if actions.shape != (worlds, env.action_size):
            raise SedinoError(
                f"the host policy returned actions of shape {actions.shape}; expected "
                f"({worlds}, {env.action_size})"
            )
        states = vstep(states, jnp.asarray(actions))
        ok = np.asarray(states.info["success"])
        success |= ~finished & ok
        length = np.where(finished, length, t + 1)
        finished |= ok | (t + 1 >= limit)
        tcp.append(np.asarray(states.obs["proprio"][:, :3]))
    seconds = time.perf_counter() - t0
    return {"task_id": task_ids, "success": success, "length": length, "tcp": np.stack(tcp, 1)}, seconds
