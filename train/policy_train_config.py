"""The options of `sedino train policy`: `PolicyTrainConfig`, what `train.policy.train_policy` runs."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class PolicyTrainConfig:
    demos: str
    out: str
    encoder: str = "sedino"
    dinov2: str | None = None
    clip: str | None = None
    aligner: str | None = None
    steps: int = 2000
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    horizon: int = 8
    execution: str = "ensemble"  # ACT's temporal ensemble (see PolicyConfig); "first" re-plans every step
    pool: str = ""  # "attention" (the default, "") or "flatten" (see PolicyHead)
    width: int = 256
    mlp_dim: int = 512
    grid: int = 4
    tower_size: int = 224
    camera: str = "agentview"
    seed: int = 0
    save_every: int = 500
    feature_batch: int = 64
    bf16: bool = False
    ema: float = 0.999  # 0: no EMA (the raw weights are saved)
    val_fraction: float = 0.0  # of each task's episodes, held out for the validation loss
    val_every: int = 0  # steps between validation losses (0: 20 times per run)
    log_every: int = 10  # steps per metrics.jsonl line
    noise: float = 0.0  # Gaussian input noise (in standard deviations of proprio and state) while training
    cameras: tuple = ()  # cameras of a trainable image encoder (() = its default)
    image_size: int = 0  # frame side of a trainable image encoder (0: the demonstrations')
    encoder_options: dict = dataclasses.field(default_factory=dict)  # options of a trainable encoder
    encoder_lr: float = 0.0  # learning rate of a trainable encoder's params (0: lr)
