"""Batched evaluation and demonstration collection: one jitted `lax.scan` per episode for N worlds.

Episode e runs task e % num_tasks from the PRNG key `PRNGKey(seed + e)` (split into the reset, policy-init
and per-step policy keys); rounds of `num_envs` worlds run until `episodes` episodes are done. A world's
episode ends at its task's first success or after the task's step budget (capped by `max_steps`); the scan
runs the longest budget for every world and masks what comes after an episode's end.

`evaluate` takes any `policy.Policy` (or the names "expert" / "random") and returns a `RolloutResult`; the
episode program each round runs is `sim.episode.episode_fn`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sedino_jax.errors import SedinoError
from sedino_jax.log import get_logger
from sedino_jax.sim import xla
from sedino_jax.sim.env import CAMERAS, TabletopEnv
from sedino_jax.sim.episode import episode_fn, resolve_policy
from sedino_jax.sim.policy import Policy, policy_name

log = get_logger(__name__)

# On XLA:CPU (jaxlib 0.10.2, 2 cores) a vmapped step over 40 worlds never returned (all threads parked on a
# futex) while 10 worlds ran; until that is understood, CPU rollouts run rounds of at most this many worlds.
CPU_MAX_WORLDS = 8
DEMO_CAMERAS = ("agentview", "wrist")
MAX_IMAGE_SIZE = 224


@struct.dataclass
class Demos:
    """Demonstrations, episode-major: E episodes of T = episode_steps steps. Step t holds the observation the
    action was taken from and that action; `valid[e, t]` is t < length[e] (the steps after an episode's end
    are padding). Images are uint8: E * T * S * S * 3 bytes per camera (one 220-step episode of two 224x224
    cameras is 66 MB)."""

    images: dict  # camera -> (E, T, S, S, 3) uint8
    proprio: np.ndarray  # (E, T, 12) float32
    action: np.ndarray  # (E, T, 5) float32
    valid: np.ndarray  # (E, T) bool
    task_id: np.ndarray  # (E,) int32
    success: np.ndarray  # (E,) bool
    length: np.ndarray  # (E,) int32
    instruction: tuple = struct.field(pytree_node=False, default=())  # (E,) str

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat name -> array dict (what `save_demos` writes): images under `image_<camera>`."""
        out = {f"image_{cam}": im for cam, im in self.images.items()}
        out.update(
            proprio=self.proprio,
            action=self.action,
            valid=self.valid,
            task_id=self.task_id,
            success=self.success,
            length=self.length,
            instruction=np.asarray(self.instruction, dtype=str),
        )
        return out


@struct.dataclass
class RolloutResult:
    """Per-episode arrays (E episodes, T = episode_steps), optional frames and demonstrations, and the run's
    summary fields. `summary()` gives the JSON of `sedino env rollout --json`."""

    episode: np.ndarray  # (E,) int32 episode index e
    task_id: np.ndarray  # (E,) int32 = e % num_tasks
    seed: np.ndarray  # (E,) int64 = seed + e, the episode's PRNGKey seed
    success: np.ndarray  # (E,) bool
    length: np.ndarray  # (E,) int32 steps until the first success or the step budget
    tcp_path: np.ndarray  # (E, T + 1, 3) float32 end-effector (TCP) position at reset and after each step
    tcp_valid: np.ndarray  # (E, T + 1) bool: position t belongs to the episode (t <= length)
    frames: np.ndarray | None = None  # (F, record, H, W, 3) uint8 agentview frames of the first worlds
    initial_state: np.ndarray | None = None  # (E, 10, 6) privileged state at reset (sim.privileged)
    final_state: np.ndarray | None = None  # (E, 10, 6) ... after the scan's last step
    demos: Demos | None = None
    suite: str = struct.field(pytree_node=False, default="")
    policy: str = struct.field(pytree_node=False, default="")
    num_envs: int = struct.field(pytree_node=False, default=0)  # worlds per round
    episode_steps: int = struct.field(pytree_node=False, default=0)  # scan length T
    steps_per_second: float = struct.field(pytree_node=False, default=0.0)  # compile excluded
    device: str = struct.field(pytree_node=False, default="")
    instructions: tuple = struct.field(pytree_node=False, default=())  # (num_tasks,) str

    def summary(self) -> dict:
        """{"success_rate", "per_task": {task: {"instruction", "episodes", "success_rate", "mean_length"}},
        "steps_per_second", "episodes", "num_envs", "episode_steps", "suite", "policy", "device"}."""
        task_id, success = np.asarray(self.task_id), np.asarray(self.success, bool)
        length = np.asarray(self.length)
        per_task = {}
        for t in np.unique(task_id):
            mask = task_id == t
            per_task[str(int(t))] = {
                "instruction": self.instructions[int(t)] if int(t) < len(self.instructions) else "",
                "episodes": int(mask.sum()),
                "success_rate": float(success[mask].mean()),
                "mean_length": float(length[mask].mean()),
            }
        return {
            "success_rate": float(success.mean()) if success.size else 0.0,
            "per_task": per_task,
            "steps_per_second": float(self.steps_per_second),
            "episodes": int(success.size),
            "num_envs": int(self.num_envs),
            "episode_steps": int(self.episode_steps),
            "suite": self.suite,
            "policy": self.policy,
            "device": self.device,
        }


def check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    """`value` as an int in lo..hi (hi None: no upper bound), else a SedinoError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SedinoError(f"{name} must be an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        expected = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise SedinoError(f"{name} must be {expected}, got {value}")
    return int(value)


def check_counts(num_envs: int, episodes: int | None, seed: int = 0) -> tuple[int, int]:
    """(num_envs, episodes) validated: both >= 1 (episodes None = num_envs), seed + episodes within int32."""
    num_envs = check_int("--num-envs", num_envs, 1)
    episodes = num_envs if episodes is None else check_int("--episodes", episodes, 1)
    check_int("--seed", seed, -(2**31), 2**31 - 1 - episodes)  # PRNGKey(seed + e) takes an int32
    return num_envs, episodes


def plan_rounds(num_envs: int, episodes: int, backend: str) -> tuple[int, int, str | None]:
    """(worlds per round, rounds, note or None). On the CPU a round has at most CPU_MAX_WORLDS worlds."""
    worlds = num_envs
    note = None
    if backend == "cpu" and num_envs > CPU_MAX_WORLDS:
        worlds = CPU_MAX_WORLDS
    rounds = math.ceil(episodes / worlds)
    if worlds != num_envs:
        note = (
            f"note: on CPU the worlds run in rounds of at most {CPU_MAX_WORLDS} (an XLA:CPU hang, see "
            f"rollout.py): {episodes} episodes as {rounds} rounds of {worlds} worlds, not {num_envs} at once"
        )
    return worlds, rounds, note


def check_cameras(cameras: Sequence[str], image_size: int) -> tuple[tuple[str, ...], int]:
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown:
        raise SedinoError(f"unknown camera {unknown[0]!r}; expected some of {', '.join(CAMERAS)}")
    if len(set(cameras)) != len(cameras):
        raise SedinoError(f"camera listed twice in {','.join(cameras)}")
    return cameras, check_int("--image-size", image_size, 1, MAX_IMAGE_SIZE)



def evaluate(
    env: TabletopEnv,
    policy: Policy | str = "expert",
    params: Any = None,
    *,
    instruction_features: Any = None,
    num_envs: int = 16,
    episodes: int | None = None,
    seed: int = 0,
    record: int = 0,
    progress: bool = True,
    demos: bool = False,
    cameras: Sequence[str] = DEMO_CAMERAS,
    image_size: int = 224,
    max_steps: int | None = None,
) -> RolloutResult:
    """Run `episodes` episodes (default: one round of `num_envs`) of `policy` in rounds of `num_envs` parallel
    worlds. `instruction_features` (num_tasks, P): the row of each world's task is passed to `policy.act`
    (default zeros (num_tasks, 1)). `record` > 0 keeps agentview frames of that many first worlds of the
    first round; `demos` keeps every episode's steps with `cameras` images of `image_size`^2 pixels;
    `max_steps` caps every task's step budget. Counts and shapes are checked before anything compiles."""
    policy = resolve_policy(env, policy)
    num_envs, episodes = check_counts(num_envs, episodes, seed)
    record = check_int("record", record, 0)
    if max_steps is not None:
        max_steps = check_int("--max-steps", max_steps, 1)
    cameras, image_size = check_cameras(cameras if demos else (), image_size)
    feats = _feature_rows(env, instruction_features)
    num_envs, rounds, note = plan_rounds(num_envs, episodes, jax.default_backend())
    if note:
        log.info(note)
    limits = np.asarray(env.tables.max_steps)
    num_steps = int(limits.max() if max_steps is None else min(limits.max(), max_steps))
    if demos and cameras:
        gb = episodes * num_steps * len(cameras) * image_size * image_size * 3 / 1e9
        log.info(
            f"note: the demonstrations hold {gb:.2f} GB of uint8 images ({episodes} episodes x {num_steps} "
            f"steps x {len(cameras)} cameras x {image_size}x{image_size}x3)"
        )
    run = xla.jit(
        episode_fn(
            env,
            policy,
            num_steps,
            record=min(record, num_envs),
            demos=demos,
            cameras=cameras,
            image_size=(image_size, image_size),
            max_steps=max_steps,
        )
    )
    name, plan = policy_name(policy), _Plan(num_envs, rounds, episodes, num_steps, seed)
    cat, frames, elapsed = _run_rounds(env, run, name, params, feats, plan, record, demos, progress)
    return _result(env, cat, frames, elapsed, plan, name, cameras if demos else None)


def _feature_rows(env: TabletopEnv, instruction_features: Any) -> jax.Array:
    """The per-task instruction features (num_tasks, P) as a device array (zeros (num_tasks, 1) if None)."""
    if instruction_features is None:
        instruction_features = np.zeros((env.num_tasks, 1), np.float32)
    feats = jnp.asarray(instruction_features)
    if feats.ndim != 2 or feats.shape[0] != env.num_tasks:
        raise SedinoError(
            f"instruction_features of shape {tuple(feats.shape)}; expected ({env.num_tasks}, P): one row per "
            f"task of suite {env.config.suite!r}"
        )
    return feats


class _Plan(NamedTuple):
    """How a run's episodes are cut into rounds: round r runs episodes r * num_envs .. (r + 1) * num_envs - 1
    (those >= episodes are run but dropped), each a scan of num_steps steps."""

    num_envs: int  # worlds per round
    rounds: int
    episodes: int
    num_steps: int
    seed: int


def _run_rounds(env: TabletopEnv, run: Callable, name: str, params: Any, feats: jax.Array, plan: _Plan,
                record: int, demos: bool, progress: bool) -> tuple[dict, np.ndarray | None, float]:
    """(per-episode arrays of all rounds, concatenated; the first round's frames or None; seconds spent in
    the compiled rounds). The episode program is compiled once, before the first round."""
    from tqdm import tqdm

    parts: dict[str, list] = {}
    frames, compiled, elapsed = None, None, 0.0
    bar = tqdm(range(plan.rounds), desc=f"{env.config.suite}/{name}", unit="round", disable=not progress)
    for r in bar:
        ep = np.arange(r * plan.num_envs, (r + 1) * plan.num_envs)
        rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray(plan.seed + ep, jnp.int32))  # (N, 2)
        task_ids = jnp.asarray(ep % env.num_tasks, jnp.int32)
        args = (rngs, task_ids, params, feats[task_ids])
        if compiled is None:
            t0 = time.perf_counter()
            compiled = run.lower(*args).compile()
            bar.write(
                f"compiled the {plan.num_envs}-world episode ({plan.num_steps} steps) "
                f"in {time.perf_counter() - t0:.1f} s"
            )
        t0 = time.perf_counter()
        out = jax.device_get(jax.block_until_ready(compiled(*args)))
        elapsed += time.perf_counter() - t0
        for k, v in _episode_arrays(out, ep, task_ids, plan, demos).items():
            parts.setdefault(k, []).append(v)
        if record and frames is None:
            frames = np.asarray(out["frames"])
        bar.set_postfix(success=f"{np.concatenate(parts['success']).mean():.3f}")
    return {k: np.concatenate(v) for k, v in parts.items()}, frames, elapsed


def _episode_arrays(out: dict, ep: np.ndarray, task_ids: jax.Array, plan: _Plan, demos: bool) -> dict:
    """One round's program output -> per-episode arrays (n, ...) of its episodes below `plan.episodes`."""
    keep = ep < plan.episodes
    per_episode = {
        "episode": ep[keep].astype(np.int32),
        "task_id": np.asarray(task_ids)[keep],
        "seed": (plan.seed + ep[keep]).astype(np.int64),
        "success": np.asarray(out["success"])[keep],
        "length": np.asarray(out["length"])[keep],
        "tcp_path": np.swapaxes(out["tcp"], 0, 1)[keep],  # (n, T + 1, 3)
    }
    for k in ("initial_state", "final_state"):  # (n, 10, 6), when the scene has the privileged state
        if k in out:
            per_episode[k] = np.asarray(out[k])[keep]
    if demos:  # (T, N, ...) per step -> (n, T, ...)
        for k, v in out.items():
            if k in ("proprio", "action", "state") or k.startswith("image_"):
                per_episode[k] = np.swapaxes(v, 0, 1)[keep]
    return per_episode


def _result(env: TabletopEnv, cat: dict, frames: np.ndarray | None, elapsed: float, plan: _Plan, name: str,
            cameras: tuple[str, ...] | None) -> RolloutResult:
    """The RolloutResult of the run's per-episode arrays; with `cameras` (demonstrations kept), its Demos."""
    num_steps = plan.num_steps
    length = cat["length"].astype(np.int32)
    steps = np.arange(num_steps + 1)
    demo_struct = None
    if cameras is not None:
        demo_struct = Demos(
            images={cam: cat[f"image_{cam}"] for cam in cameras},
            proprio=cat["proprio"].astype(np.float32),
            action=cat["action"],
            valid=steps[None, :num_steps] < length[:, None],
            task_id=cat["task_id"],
            success=cat["success"].astype(bool),
            length=length,
            instruction=tuple(env.instructions[int(t)] for t in cat["task_id"]),
        )
    return RolloutResult(
        episode=cat["episode"],
        task_id=cat["task_id"],
        seed=cat["seed"],
        success=cat["success"].astype(bool),
        length=length,
        tcp_path=cat["tcp_path"].astype(np.float32),
        tcp_valid=steps[None] <= length[:, None],
        frames=frames,
        initial_state=cat.get("initial_state"),
        final_state=cat.get("final_state"),
        demos=demo_struct,
        suite=env.config.suite,
        policy=name,
        num_envs=plan.num_envs,
        episode_steps=num_steps,
        steps_per_second=plan.rounds * plan.num_envs * num_steps / elapsed,
        device=str(jax.devices()[0].platform),
        instructions=tuple(env.instructions),
    )


def save_demos(demos: Demos, path: str) -> None:
    """Write `demos.arrays()` as a compressed .npz (no pickles: instructions are a unicode array)."""
    np.savez_compressed(path, **demos.arrays())


def save_gif(frames: np.ndarray, path: str, fps: int = 10) -> None:
    """frames (T, n, H, W, 3) uint8 -> an animated GIF with the n worlds side by side (up to 4 per row)."""
    from PIL import Image

    t, n, h, w, _ = frames.shape
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    grid = np.zeros((t, rows * h, cols * w, 3), np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        grid[:, r * h : (r + 1) * h, c * w : (c + 1) * w] = frames[:, i]
    images = [Image.fromarray(f) for f in grid]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
