"""The aligner trainer's configuration: one dataclass, Python config files, `--set key=value` overrides.

    config = get_config()                                   # the defaults (Talk2DINO's schedule, GELU φ)
    config = load_config_file("my_config.py")               # that file's get_config()
    config = apply_overrides(config, ["lr=3e-4", "schedule=cosine", "learn_temperature=True"])

A config file is any Python file with a `get_config()` that returns an `AlignerTrainConfig`, another
dataclass, a dict, or an `ml_collections.ConfigDict`-like object (anything with `to_dict()` or `items()`);
its keys must be fields of `AlignerTrainConfig`. Values given with `--set` are coerced to the field's type
(`True/False/1/0/yes/no` for booleans, `none` for optional fields). Command-line flags override both.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from sedino_jax.errors import SedinoError

PRESETS = ("default", "throughput")
OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("constant", "cosine")


@dataclasses.dataclass
class AlignerTrainConfig:
    # data and towers (usually given as flags)
    data: str = ""  # coco:ROOT[:split] | jsonl:FILE | sim[:suite]
    val_data: str | None = None  # same syntax; None: hold out val_fraction of the training images
    dinov2: str = ""
    clip: str = ""
    out: str = ""
    # φ
    act: str = "gelu"  # the paper; "tanh" is Talk2DINO's
    hidden_layers: int = 1
    # schedule (defaults: Talk2DINO's)
    steps: int | None = None  # None: epochs × (pairs // batch_size)
    epochs: int = 100
    batch_size: int = 128
    lr: float = 1e-4
    optimizer: str = "adam"
    weight_decay: float = 1e-4  # AdamW only
    schedule: str = "constant"  # constant | cosine (decays to lr × final_lr_fraction)
    warmup_steps: int = 0  # linear warm-up from 0, with either schedule
    final_lr_fraction: float = 0.0
    grad_clip: float = 0.0  # global-norm clipping; 0 = off
    temperature: float = 0.07
    learn_temperature: bool = False  # learn log(1/T) with φ (initialised at `temperature`)
    seed: int = 123
    steps_per_call: int = 100  # train steps scanned inside one jitted call (never across a log/eval/save)
    # feature extraction
    image_size: int = 448
    preset: str = "default"  # "throughput": bf16, split q/k/v, bf16 residual stream
    bf16: bool = False  # bf16 towers with the default preset
    extract_batch: int = 64
    text_batch: int = 256
    shard_size: int = 4096  # images per cache shard
    cache_dir: str | None = None  # None: $SEDINO_CACHE_DIR or ~/.cache/sedino-jax/features
    cache_dtype: str = "float16"  # float16 | float32
    workers: int = 8  # decode/preprocess threads
    # validation
    val_fraction: float = 0.05
    val_max_images: int = 1000
    eval_every: int = 1000
    # logging and checkpoints
    log_every: int = 50
    save_every: int = 1000
    keep: int = 3
    max_skipped_names: int = 20
    # the sim source
    sim_worlds: int = 32
    sim_image_size: int = 128
    sim_min_pixels: int = 30


def get_config() -> AlignerTrainConfig:
    """The defaults: Talk2DINO's schedule (Adam 1e-4 constant, batch 128, 100 epochs, T = 0.07, seed 123)."""
    return AlignerTrainConfig()


def _field_types() -> dict[str, Any]:
    hints = typing.get_type_hints(AlignerTrainConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(AlignerTrainConfig)}


def _as_mapping(obj: Any, origin: str) -> dict:
    if isinstance(obj, AlignerTrainConfig):
        return dataclasses.asdict(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if hasattr(obj, "to_dict"):
        return dict(obj.to_dict())
    if isinstance(obj, Mapping) or hasattr(obj, "items"):
        return dict(obj.items())
    raise SedinoError(f"{origin}: get_config() returned {type(obj).__name__}; expected a dataclass, a dict "
                      "or an ml_collections ConfigDict")


def from_mapping(values: Mapping[str, Any], origin: str = "config") -> AlignerTrainConfig:
    """An AlignerTrainConfig from a mapping; unknown keys are an error naming the known ones."""
    known = _field_types()
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise SedinoError(f"{origin}: unknown config keys {unknown}; known keys: {', '.join(sorted(known))}")
    config = AlignerTrainConfig(**{k: coerce(k, v, origin) for k, v in values.items()})
    validate(config)
    return config


def load_config_file(path: str | os.PathLike) -> AlignerTrainConfig:
    """Run a Python file and turn its `get_config()` into an AlignerTrainConfig."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SedinoError(f"config file {path} not found; expected a Python file defining get_config()")
    spec = importlib.util.spec_from_file_location("_sedino_train_config", path)
    module = types.ModuleType(spec.name)
    module.__file__ = path
    try:
        spec.loader.exec_module(module)
    except Exception as error:  # a user's file: report it as one line
        raise SedinoError(f"config file {path} failed to run: {type(error).__name__}: {error}") from error
    if not callable(getattr(module, "get_config", None)):
        raise SedinoError(f"config file {path} defines no get_config()")
    return from_mapping(_as_mapping(module.get_config(), path), path)


def _parse_bool(text: str, key: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise SedinoError(f"--set {key}={text}: expected a boolean (true/false)")


def coerce(key: str, value: Any, origin: str = "--set") -> Any:
    """`value` (a string from --set, or any Python value from a file) as field `key`'s type."""
    kind = _field_types()[key]
    args = typing.get_args(kind)
    optional = type(None) in args
    base = next((a for a in args if a is not type(None)), kind) if args else kind
    if value is None or (isinstance(value, str) and optional and value.strip().lower() in ("none", "null")):
        if not optional:
            raise SedinoError(f"{origin}: {key} cannot be None")
        return None
    try:
        if base is bool:
            return _parse_bool(value, key) if isinstance(value, str) else bool(value)
        if base is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(float(value)) if isinstance(value, str) and "e" in value.lower() else int(value)
        if base is float:
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise SedinoError(f"{origin}: {key}={value!r} is not a valid {base.__name__}") from None


def apply_overrides(config: AlignerTrainConfig, items: Iterable[str]) -> AlignerTrainConfig:
    """`key=value` strings applied on top of `config` (each coerced to its field's type)."""
    changes = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise SedinoError(f"--set {item!r}: expected key=value")
        if key not in _field_types():
            raise SedinoError(f"--set {key}: unknown key; known keys: {', '.join(sorted(_field_types()))}")
        changes[key] = coerce(key, value)
    config = dataclasses.replace(config, **changes)
    validate(config)
    return config


def validate(config: AlignerTrainConfig) -> None:
    """Raise SedinoError for values no run can use."""
    from sedino_jax.encoder.aligner import ACTIVATIONS

    checks = [
        (config.act in ACTIVATIONS, f"act {config.act!r}: expected one of {sorted(ACTIVATIONS)}"),
        (config.preset in PRESETS, f"preset {config.preset!r}: expected one of {PRESETS}"),
        (config.optimizer in OPTIMIZERS, f"optimizer {config.optimizer!r}: expected one of {OPTIMIZERS}"),
        (config.schedule in SCHEDULES, f"schedule {config.schedule!r}: expected one of {SCHEDULES}"),
        (config.cache_dtype in ("float16", "float32"), f"cache_dtype {config.cache_dtype!r}: expected "
         "float16 or float32"),
        (config.batch_size >= 2, f"batch_size {config.batch_size}: expected at least 2 (InfoNCE needs "
         "negatives)"),
        (config.steps is None or config.steps >= 1, f"steps {config.steps}: expected at least 1"),
        (config.epochs >= 1, f"epochs {config.epochs}: expected at least 1"),
        (math.isfinite(config.lr) and config.lr > 0, f"lr {config.lr}: expected a finite number > 0"),
        (config.warmup_steps >= 0, f"warmup_steps {config.warmup_steps}: expected >= 0"),
        (math.isfinite(config.temperature) and config.temperature > 0,
         f"temperature {config.temperature}: expected a finite number > 0"),
        (config.hidden_layers >= 0, f"hidden_layers {config.hidden_layers}: expected >= 0"),
        (config.image_size >= 1, f"image_size {config.image_size}: expected >= 1"),
        (0 <= config.val_fraction < 1, f"val_fraction {config.val_fraction}: expected in [0, 1)"),
        (min(config.log_every, config.eval_every, config.save_every, config.keep, config.steps_per_call,
             config.extract_batch, config.text_batch, config.shard_size, config.workers) >= 1,
         "log_every, eval_every, save_every, keep, steps_per_call, extract_batch, text_batch, shard_size "
         "and workers must be at least 1"),
    ]
    for ok, message in checks:
        if not ok:
            raise SedinoError(message)
