"""A language-conditioned visuomotor policy: frozen towers (or a trainable encoder) -> tokens -> the policy
head (`policies.head`: the next H actions, action chunking), configured by a `PolicyConfig`
(`policies.policy_config`).

`PolicyModel` holds the module, its params, the config and the frozen towers (Octo style), with a jitted
`sample_actions(obs, instruction_rows)`; `model.policy()` is the `sim.policy.Policy` the rollout vmaps,
executing the chunk's first action (re-planning every step) or a temporal ensemble of the chunks predicted
over the last H steps (`policies.ensemble`, ACT: weights exp(−m·i), i = 0 for the oldest prediction).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.policies import encoders
from sedino_jax.policies.ensemble import EnsembleState, ensemble
from sedino_jax.policies.features import Towers
from sedino_jax.policies.head import denormalise, make_head
from sedino_jax.policies.policy_config import PolicyConfig

POLICY_DIR = "policy"  # inside a `sedino train policy` output directory


class LearnedPolicy:
    """`sim.policy.Policy` of a PolicyModel: params = `model.rollout_params` (head, normalisation, towers,
    encoder), instruction_features = the packed instruction row of the world's task
    (`model.instruction_table`). With `env`, it reads what the env itself does not observe from the env
    State: the privileged object state ("state") and the images of cameras other than the env's."""

    def __init__(self, model: PolicyModel, env: Any = None):
        self.model, self.env = model, env
        cfg = model.config
        self.name = f"policy-{cfg.encoder}"
        self.cameras = cfg.all_cameras
        self.extra_cameras = tuple(c for c in self.cameras if env is None or c != env.config.camera)
        self.needs_state = cfg.privileged
        # the rollout hands the env State to privileged policies: the state encoder and extra cameras read it
        self.privileged = bool(self.needs_state or self.extra_cameras)
        if self.privileged and env is None:
            raise SedinoError(
                f"the {cfg.encoder!r} policy reads the env State: build it with model.policy(env)"
            )
        if env is not None:
            scene_cameras = [env.mj_model.camera(i).name for i in range(env.mj_model.ncam)]
            missing = [c for c in self.cameras if c not in scene_cameras]
            if missing:
                raise SedinoError(
                    f"the {cfg.encoder!r} policy needs camera {missing[0]!r}, which the env lacks "
                    f"(it has {', '.join(scene_cameras)})"
                )

    def init(self, rng: jax.Array, obs_spec: dict) -> EnsembleState:
        cfg = self.model.config
        if self.cameras and not self.extra_cameras and "rgb" not in obs_spec:
            raise SedinoError(
                f"the {cfg.encoder!r} policy needs camera images: make the env with "
                f"EnvConfig(camera={cfg.camera!r}, image_size=({cfg.image_size}, {cfg.image_size}))"
            )
        h, a = cfg.horizon, cfg.action_size
        return EnsembleState(jnp.zeros((h, h, a), jnp.float32), jnp.zeros((), jnp.int32))

    def observe(self, obs: dict) -> dict:
        """One world's env observation -> the encoder's batch of one (see policies.encoders)."""
        from sedino_jax.sim import render
        from sedino_jax.sim.policy import PRIVILEGED

        cfg = self.model.config
        out = {"proprio": obs["proprio"][None]}
        images = {}
        for cam in self.cameras:
            if cam in self.extra_cameras:
                st, env = obs[PRIVILEGED], self.env
                cid = env.mj_model.camera(cam).id
                size = (cfg.image_size, cfg.image_size)
                images[cam] = render.render(
                    env, st.data, cid, size, st.info["geom_rgb"], env.config.ray_caster
                )["rgb"][None]
            else:
                images[cam] = obs["rgb"][None]
        out["images"] = images
        if self.needs_state:
            out["state"] = encoders.state_tokens(self.env, obs[PRIVILEGED])[None]
        return out

    def act(self, params, state: EnsembleState, obs: dict, instruction_features, rng):
        cfg = self.model.config
        chunk = self.model.apply(params, self.observe(obs), instruction_features[None])[0]  # (H, A)
        if cfg.execution == "first":
            return chunk[0], state
        return ensemble(state, chunk, cfg.ensemble_decay)


def _vec(values: tuple, size: int, fill: float) -> jax.Array:
    return jnp.asarray(values if len(values) else np.full(size, fill), jnp.float32)


class PolicyModel:
    """Module + params {"head", "encoder"} + config + towers. `apply` is pure; `sample_actions` is its
    jitted form. The towers give the instruction rows (and the tokens of the frozen encoders)."""

    def __init__(self, config: PolicyConfig, params: Any, towers: Towers):
        self.encoder = encoders.get(config.encoder, config)
        if self.encoder.frozen or config.encoder == "none":
            if towers.encoder != config.encoder:
                raise SedinoError(f"towers for {towers.encoder!r} given to a {config.encoder!r} policy")
        elif towers.encoder != "none":
            raise SedinoError(f"the {config.encoder!r} policy takes text-only towers (encoder 'none')")
        if self.encoder.frozen and towers.dim != config.dim:
            raise SedinoError(
                f"the towers give {towers.dim}-d tokens but the policy was built for {config.dim}"
            )
        if not (isinstance(params, dict) and "head" in params):
            params = {"head": params, "encoder": {}}  # a head-only checkpoint (frozen towers)
        self.config, self.params, self.towers = config, params, towers
        self.module = make_head(config)
        p, t, a = config.proprio_size, config.text_dim, config.action_size
        self._norm = {
            "mean": _vec(config.proprio_mean, p, 0.0),
            "std": _vec(config.proprio_std, p, 1.0),
            "text_mean": _vec(config.text_mean, t, 0.0),
            "text_std": _vec(config.text_std, t, 1.0),
            "action_mean": _vec(config.action_mean, a, 0.0),
            "action_std": _vec(config.action_std, a, 1.0),
        }
        if self.encoder.privileged:
            tokens = encoders.state_token_count(config)  # 10, or a LIBERO scene's count
            shape, n = (tokens, encoders.STATE_FIELDS), tokens * encoders.STATE_FIELDS
            self._norm["state_mean"] = _vec(config.state_mean, n, 0.0).reshape(shape)
            self._norm["state_std"] = _vec(config.state_std, n, 1.0).reshape(shape)
        self._sample = jax.jit(self.apply)

    @property
    def privileged(self) -> bool:
        return bool(self.encoder.privileged)

    # ------------------------------------------------------------------------------------------ pure
    def head(
        self,
        head_params: Any,
        tokens: jax.Array,
        proprio: jax.Array,
        text: jax.Array,
        norm: dict | None = None,
    ) -> jax.Array:
        """tokens (B, N, D), raw proprio (B, 12), raw text (B, P) -> NORMALISED action chunks (B, H, A)
        (`denormalise` gives actions). `norm`: this model's normalisation (default) or the rollout's."""
        norm = self.norm if norm is None else norm
        proprio = (proprio - norm["mean"]) / norm["std"]
        text = (text - norm["text_mean"]) / norm["text_std"]
        return self.module.apply({"params": head_params}, tokens, proprio, text)

    def tokens(self, params: dict, obs: dict, rows: jax.Array, train: bool = False, rng=None) -> jax.Array:
        """The encoder's tokens (B, N, D) of an observation batch (see policies.encoders)."""
        if self.encoder.frozen or self.config.encoder == "none":
            frames = obs.get("images", {}).get(self.config.camera)
            if frames is None:
                frames = jnp.zeros((rows.shape[0], 1, 1, 3), jnp.uint8)
            return self.towers.features(params["towers"], frames, rows)
        if "state" in obs and "state_mean" in params["norm"]:
            norm = params["norm"]
            obs = dict(
                obs, state_raw=obs["state"], state=(obs["state"] - norm["state_mean"]) / norm["state_std"]
            )
        return self.encoder.apply(params["encoder"], dict(obs, rows=rows), train, rng)  # rows: sedino's tags

    def apply(self, params: dict, obs: dict, rows: jax.Array) -> jax.Array:
        """params (`rollout_params`: head, norm, towers, encoder); obs {"images": {camera: (B, S, S, 3)
        uint8}, "proprio" (B, 12), "state" (B, 10, 6) when privileged}; packed instruction rows (B, F) ->
        action chunks (B, H, A). Everything a trained policy changes is in params, so one compiled rollout
        serves every checkpoint of the same shapes."""
        tokens = self.tokens(params, obs, rows)  # (B, N, D)
        text, _, _ = self.towers.unpack(rows)
        out = self.head(params["head"], tokens, obs["proprio"], text, params["norm"])
        return denormalise(out, params["norm"])

    # ------------------------------------------------------------------------------------------ use
    @property
    def norm(self) -> dict:
        return self._norm

    @property
    def rollout_params(self) -> dict:
        return {
            "head": self.params["head"],
            "encoder": self.params["encoder"],
            "norm": self.norm,
            "towers": self.towers.params if self.encoder.frozen else {},
        }

    def instruction_table(self, instructions: list[str]) -> np.ndarray:
        return self.towers.instruction_table(instructions)

    def sample_actions(self, obs: dict, instructions: list[str] | np.ndarray) -> jax.Array:
        """obs {"rgb" (B, S, S, 3) uint8 or "images" {camera: ...}, "proprio" (B, 12), "state" (B, 10, 6)
        for "state"}; one instruction per row (strings, or packed rows (B, F)) -> (B, H, A) action chunks."""
        rows = (
            instructions
            if isinstance(instructions, np.ndarray | jax.Array)
            else self.instruction_table(list(instructions))
        )
        batch = {"proprio": jnp.asarray(obs["proprio"], jnp.float32)}
        images = dict(obs.get("images", {}))
        if "rgb" in obs:
            images[self.config.camera] = obs["rgb"]
        batch["images"] = {k: jnp.asarray(v) for k, v in images.items()}
        if "state" in obs:
            batch["state"] = jnp.asarray(obs["state"], jnp.float32)
        return self._sample(self.rollout_params, batch, jnp.asarray(rows))

    def policy(self, env: Any = None) -> LearnedPolicy:
        """The rollout's Policy; `env` is needed when the policy reads the env State (privileged state,
        cameras other than the env's)."""
        return LearnedPolicy(self, env)

    def env_config_kwargs(self) -> dict:
        """EnvConfig fields the policy needs: its first camera at the demonstrations' image size."""
        cams = self.config.all_cameras
        if not cams:
            return {"camera": None}
        s = self.config.image_size
        return {"camera": cams[0], "image_size": (s, s)}

    # ------------------------------------------------------------------------------------------ disk
    def save(self, out: str | os.PathLike, overwrite: bool = False) -> None:
        from sedino_jax.checkpoint import save_checkpoint

        params = {k: v for k, v in self.params.items() if k == "head" or v}  # no empty subtrees on disk
        save_checkpoint(out, jax.device_get(params), self.config.to_dict(), overwrite=overwrite)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        towers: Towers | None = None,
        *,
        dtype: Any = jnp.float32,
        dinov2: str | None = None,
        clip: str | None = None,
        aligner: str | None = None,
    ) -> PolicyModel:
        """A policy checkpoint (`sedino train policy`'s OUT or OUT/policy). Its towers are loaded from the
        paths recorded at training unless `towers` (or replacement paths) are given."""
        from sedino_jax.checkpoint import CONFIG_FILE, PARAMS_DIR
        from sedino_jax.policies.features import load_towers

        path = Path(path)
        if (path / POLICY_DIR / CONFIG_FILE).is_file():
            path = path / POLICY_DIR
        if not (path / CONFIG_FILE).is_file() or not (path / PARAMS_DIR).is_dir():
            raise SedinoError(f"{path} is not a policy checkpoint (expected {CONFIG_FILE} and {PARAMS_DIR}/)")
        config = PolicyConfig.from_dict(json.loads((path / CONFIG_FILE).read_text()))
        from sedino_jax.checkpoint import load_checkpoint

        params, _ = load_checkpoint(path)
        if towers is None:
            clip = clip or config.clip
            if clip is None:
                raise SedinoError(f"{path} records no CLIP checkpoint; pass clip=")
            frozen = encoders.get(config.encoder, config).frozen
            towers = load_towers(
                config.encoder if frozen else "none",  # text-only towers for trainable encoders
                clip=clip,
                dinov2=dinov2 or config.dinov2,
                aligner=aligner or config.aligner,
                dtype=dtype,
                tower_size=config.tower_size,
                grid=config.grid,
                max_tags=config.max_tags,
            )
        params = jax.tree.map(jnp.asarray, params)
        if isinstance(params, dict) and "head" in params:
            params.setdefault("encoder", {})
        return cls(config, params, towers)
