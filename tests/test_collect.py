"""`sedino collect` end to end on the CPU, checked against an independent host loop: every kept episode is
replayed in one world through `eval.policy.evaluate_host` (its own reset from PRNGKey(seed + e), plain
`env.step` calls), where the recorded observations must be the ones the world shows and the recorded actions
must reach the task's success at the recorded length."""

from __future__ import annotations

import json

import numpy as np

from sedino_jax.cli import main
from sedino_jax.policies.data import DemoDataset
from sedino_jax.sim.env import EnvConfig, TabletopEnv

SIZE = 16
SEED = 5
TASK = 1  # "close the drawer of the cabinet": the expert's shortest task
MAX_STEPS = 40


class ReplayChecking:
    """A host policy replaying recorded episodes, one world per round, recording how far the world's
    observations are from the recorded ones at every recorded step; zeros after the episode's end."""

    def __init__(self, episodes: list[dict]):
        self.episodes, self.k = episodes, -1
        self.proprio_error, self.image_mismatch = 0.0, []

    def reset(self, n: int) -> None:
        assert n == 1
        self.k, self.t = self.k + 1, 0

    def __call__(self, obs: dict, instructions: list) -> np.ndarray:
        ep, t = self.episodes[self.k], self.t
        self.t += 1
        if t >= len(ep["action"]):
            return np.zeros((1, 5), np.float32)
        assert instructions == [ep["instruction"]]
        error = float(np.abs(obs["proprio"][0] - ep["proprio"][t]).max())
        self.proprio_error = max(self.proprio_error, error)
        self.image_mismatch.append(float(np.mean(obs["rgb"][0] != ep["image"][t])))
        return ep["action"][t][None]


def test_collect_keeps_the_experts_successful_episodes_as_a_host_replay_sees_them(tmp_path, capsys):
    from eval.policy import evaluate_host

    out = tmp_path / "demos"
    argv = ["collect", "--suite", "goal", "--tasks", str(TASK), "--episodes-per-task", "3", "--cameras",
            "agentview", "--image-size", str(SIZE), "--num-envs", "3", "--max-steps", str(MAX_STEPS),
            "--seed", str(SEED), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    counts = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert counts["collected"] == 3 and counts["kept"] + counts["failed"] == 3
    assert counts["kept"] >= 2, counts  # the expert closes the drawer well within 40 steps

    ds = DemoDataset(out)
    assert len(ds.episodes) == counts["kept"] and ds.cameras == ["agentview"] and ds.image_size == SIZE
    # episode e of the suite runs task e % 10 from PRNGKey(seed + e): task 1's three are e = 1, 11, 21
    ids = [e["seed"] - SEED for e in ds.episodes]
    assert set(ids) <= {1, 11, 21} and all(e["task_id"] == TASK and e["success"] for e in ds.episodes)
    arrays = ds.arrays("proprio", "action", "image_agentview", "episode")
    episodes = [
        {
            "instruction": e["instruction"],
            **{k: arrays[a][arrays["episode"] == e["episode"]] for k, a in
               (("proprio", "proprio"), ("action", "action"), ("image", "image_agentview"))},
        }
        for e in ds.episodes
    ]  # fmt: skip
    assert [len(e["action"]) for e in episodes] == [e["length"] for e in ds.episodes]

    env = TabletopEnv(EnvConfig(suite="goal", camera="agentview", image_size=(SIZE, SIZE)))
    replay = ReplayChecking(episodes)
    host = evaluate_host(replay, env=env, episode_ids=ids, num_envs=1, seed=SEED, max_steps=MAX_STEPS,
                         progress=False)  # fmt: skip
    rows = host["episode_results"]
    assert [r["success"] for r in rows] == [True] * len(ids)
    assert [r["length"] for r in rows] == [e["length"] for e in ds.episodes]
    assert replay.proprio_error < 1e-4, replay.proprio_error
    assert max(replay.image_mismatch) < 0.02, max(replay.image_mismatch)  # a few edge pixels at most
