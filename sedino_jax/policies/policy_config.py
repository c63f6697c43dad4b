"""What rebuilds a trained policy: `PolicyConfig` (head sizes, execution, normalisation, where its towers
come from), stored as the JSON config of a policy checkpoint (`to_dict` / `from_dict`)."""

from __future__ import annotations

import dataclasses

from sedino_jax.errors import SedinoError
from sedino_jax.policies import encoders
from sedino_jax.policies.encoders import NAMES as ENCODERS

EXECUTIONS = ("first", "ensemble")
POOLS = ("attention", "flatten")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """What rebuilds a trained policy: head sizes, normalisation, and where its towers come from."""

    encoder: str = "sedino"
    horizon: int = 8  # H actions per chunk
    action_size: int = 5
    proprio_size: int = 12
    width: int = 256
    num_heads: int = 4
    mlp_dim: int = 512
    execution: str = "first"  # "first" or "ensemble"
    pool: str = "attention"  # how the head reads the tokens: "attention" or "flatten" (see PolicyHead)
    ensemble_decay: float = 0.01  # m in exp(-m i)
    camera: str = "agentview"
    cameras: tuple = ()  # every camera a trainable encoder reads (() = (camera,) for image encoders)
    image_size: int = 224  # rendered frame side (the demonstrations' image size)
    tower_size: int = 224
    grid: int = 4
    max_tags: int = 8
    dim: int = 0  # D of the tokens (0 for "none")
    num_tokens: int = 0  # N of the tokens (0: grid * grid for the frozen towers)
    text_dim: int = 512
    proprio_mean: tuple = ()
    proprio_std: tuple = ()
    # the instruction embedding standardised over the training instructions, so that instructions whose
    # (unit) CLIP embeddings lie close together stay apart for the head; () = unchanged
    text_mean: tuple = ()
    text_std: tuple = ()
    action_mean: tuple = ()  # the head predicts (action - mean) / std; () = raw actions
    action_std: tuple = ()
    state_mean: tuple = ()  # the privileged state's per-field mean and std, flattened (tokens x FIELDS)
    state_std: tuple = ()
    encoder_options: dict = dataclasses.field(default_factory=dict)  # JSON-able options of the encoder
    encoder_lr: float = 0.0  # learning rate of a trainable encoder's params (0: the head's)
    demos_per_task: int = 0  # what the policy was trained on (reported with its results)
    dinov2: str | None = None  # tower checkpoints (absolute paths) the policy was trained on
    clip: str | None = None
    aligner: str | None = None
    family: str = "policy"

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise SedinoError(f"unknown encoder {self.encoder!r}; expected one of {', '.join(ENCODERS)}")
        if self.execution not in EXECUTIONS:
            raise SedinoError(
                f"unknown execution {self.execution!r}; expected one of {', '.join(EXECUTIONS)}"
            )
        if self.horizon < 1:
            raise SedinoError(f"horizon must be >= 1, got {self.horizon}")
        if self.pool not in POOLS:
            raise SedinoError(f"unknown pool {self.pool!r}; expected one of {', '.join(POOLS)}")

    @property
    def all_cameras(self) -> tuple[str, ...]:
        """The cameras the policy reads every step."""
        return tuple(self.cameras) or tuple(encoders.get(self.encoder, self).cameras(self))

    @property
    def privileged(self) -> bool:
        return encoders.get(self.encoder, self).privileged

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in _TUPLES:
            d[k] = list(getattr(self, k))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        d = dict(d)
        if d.get("family", "policy") != "policy":
            raise SedinoError(f"checkpoint holds a {d.get('family')!r} model, expected a 'policy'")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SedinoError(f"unknown policy config fields {unknown}")
        for k in _TUPLES:
            d[k] = tuple(d.get(k, ()))
        return cls(**d)


_TUPLES = (
    "cameras",
    "proprio_mean",
    "proprio_std",
    "text_mean",
    "text_std",
    "action_mean",
    "action_std",
    "state_mean",
    "state_std",
)
