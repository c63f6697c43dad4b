"""Model configs (DINOv2, CLIP, the aligner) derive from `ModelConfig`: a frozen dataclass that writes itself
as a checkpoint's `config.json`, `{"family": ..., fields...}`, and reads that back, checking the family and
the field values here (their types, and the ranges of the integer and float fields); `check_param_shapes`
says which of its fields a checkpoint's params do not fit.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, ClassVar, TypeVar

import numpy as np

from sedino_jax.checkpoint_manifest import CONFIG_FILE, leaf_name
from sedino_jax.errors import CheckpointError, SedinoError

# config.json keys that describe a checkpoint's provenance, not the model: kept on disk, ignored on read
METADATA_KEYS = ("source",)
# integer config fields that must be > 0 (the others must be >= 0)
_POSITIVE_FIELDS = {
    "hidden_size", "num_layers", "num_heads", "mlp_dim", "patch_size", "num_channels", "pos_grid", "width",
    "depth", "vocab_size", "context_length", "image_size", "projection_dim", "text_dim", "vision_dim",
}

C = TypeVar("C", bound="ModelConfig")


def _check_field_values(cls: type, fields: dict, where: str) -> None:
    """Types and ranges of a config dict's values against the dataclass defaults, naming the bad field."""
    if not isinstance(fields, dict):
        raise CheckpointError(f"{where}: a {cls.__name__} must be a JSON object, got {type(fields).__name__}")
    for field in dataclasses.fields(cls):
        if field.name not in fields or field.default is dataclasses.MISSING:
            continue
        value, default = fields[field.name], field.default
        if dataclasses.is_dataclass(default):
            _check_field_values(type(default), value, f"{where} field {field.name!r}")
            continue
        expected = type(default)
        ok = isinstance(value, expected) and not (expected is not bool and isinstance(value, bool))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise CheckpointError(
                f"{where}: field {field.name!r} is {value!r}, expected a {expected.__name__}"
            )
        if expected is int and (value <= 0 if field.name in _POSITIVE_FIELDS else value < 0):
            bound = "a positive integer" if field.name in _POSITIVE_FIELDS else "an integer >= 0"
            raise CheckpointError(f"{where}: field {field.name!r} is {value}, expected {bound}")
        if expected is float and not math.isfinite(value):
            raise CheckpointError(f"{where}: field {field.name!r} is {value}, expected a finite number")


class ModelConfig:
    """Base of the model config dataclasses: the `config.json` round trip with its `family` key.

    Subclasses are frozen dataclasses that set `family` and, where their JSON is not flat fields (nested
    dataclasses, older layouts), override `_from_fields`.
    """

    family: ClassVar[str] = ""  # the config.json "family"
    title: ClassVar[str] = ""  # the family as messages spell it ("DINOv2")

    def to_dict(self) -> dict:
        return {"family": self.family, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls: type[C], data: dict, *, where: str = "this checkpoint") -> C:
        """Read `to_dict`'s output (or an older layout); a different family or a bad field value is a
        SedinoError naming the field."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{where}: the config must be a JSON object, got {type(data).__name__}")
        data = dict(data)
        family = data.pop("family", cls.family)
        if family != cls.family:
            raise SedinoError(f"{where} holds a {family!r} model, expected {cls.family!r}")
        for key in METADATA_KEYS:
            data.pop(key, None)
        _check_field_values(cls, data, where)
        try:
            return cls._from_fields(data)
        except SedinoError as error:
            if where in str(error):
                raise
            raise type(error)(f"{where}: {error}") from None
        except (TypeError, ValueError, KeyError, ZeroDivisionError, AttributeError) as error:
            title = cls.title or cls.__name__
            raise CheckpointError(f"{where}: not a valid {title} config ({error})") from None

    @classmethod
    def _from_fields(cls: type[C], fields: dict) -> C:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise SedinoError(f"unknown {cls.title} config fields {unknown}; known: {sorted(known)}")
        return cls(**fields)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        try:
            data = json.loads(text)
        except ValueError as error:
            raise CheckpointError(f"not a valid {cls.title} config: the JSON does not parse ({error})"
                                  ) from None
        return cls.from_dict(data)


def check_param_shapes(params: Any, expected: Any, config: ModelConfig, *, where: str) -> None:
    """Raise CheckpointError unless `params` has exactly the leaves and shapes of `expected` (a pytree of
    anything with `.shape`, e.g. `jax.eval_shape` of the model's init), naming the config fields whose
    values the differing dimensions point to."""
    import jax

    got = {leaf_name(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}
    want = {leaf_name(p): tuple(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(expected)[0]}
    if got == want:
        return
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    problems = [f"missing {name} {want[name]}" for name in missing[:2]]
    problems += [f"unexpected {name} {got[name]}" for name in extra[:2]]
    suspects: set[str] = set()
    fields = _int_fields(config.to_dict())
    for name in sorted(set(got) & set(want)):
        if got[name] != want[name]:
            if len(problems) < 3:
                problems.append(f"{name} is {got[name]}, the config expects {want[name]}")
            if len(got[name]) == len(want[name]):
                for a, b in zip(got[name], want[name], strict=True):
                    suspects.update(f for f, v in fields.items() if a != b and v in (b, b // 3, b // 4))
    hint = f"; check the config fields {sorted(suspects)}" if suspects else ""
    raise CheckpointError(f"{where}: {CONFIG_FILE} does not fit the params: {'; '.join(problems)}{hint}")


def _int_fields(data: dict, prefix: str = "") -> dict[str, int]:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_int_fields(value, f"{prefix}{key}."))
        elif isinstance(value, int) and not isinstance(value, bool) and value > 1:
            out[f"{prefix}{key}"] = value
    return out
