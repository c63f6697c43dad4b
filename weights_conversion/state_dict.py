"""Reading PyTorch checkpoints into `{name: numpy array}` and checking them against an architecture.

Reads Hugging Face directories (single or sharded `model.safetensors` / `pytorch_model.bin`), bare
`.safetensors` files (parsed here, so fp32/fp16/bf16 need no torch), and `.bin/.pth/.pt` files through
torch (plain state dicts, `{"state_dict": ...}` / `{"model": ...}` wrappers, TorchScript archives).
Floating tensors come back as float32 numpy arrays.
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from sedino_jax.errors import ConversionError
from sedino_jax.log import get_logger

log = get_logger(__name__)

StateDict = dict[str, np.ndarray]

_SAFETENSORS_DTYPES = {
    "F64": np.float64,
    "F32": np.float32,
    "F16": np.float16,
    "BF16": "bfloat16",  # resolved through ml_dtypes on first use (a slow import, kept off CLI start-up)
    "I64": np.int64,
    "I32": np.int32,
    "I16": np.int16,
    "I8": np.int8,
    "U8": np.uint8,
    "BOOL": np.bool_,
}
_HF_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def _numpy_dtype(name: str):
    dtype = _SAFETENSORS_DTYPES[name]
    if dtype == "bfloat16":
        import ml_dtypes

        dtype = ml_dtypes.bfloat16
    return dtype


def _as_float32(array: np.ndarray) -> np.ndarray:
    if np.issubdtype(array.dtype, np.floating) or array.dtype.name == "bfloat16":
        return np.asarray(array, dtype=np.float32)
    return np.asarray(array)


def read_safetensors(path: str | os.PathLike) -> StateDict:
    """Parse a .safetensors file: an 8-byte little-endian header length, a JSON header, raw tensor bytes.
    Anything malformed (truncated, a header that is not an object of tensor entries, offsets outside the
    file, a size that does not match the shape) is a one-line ConversionError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ConversionError(f"cannot read {path}: {error.strerror or error}") from None

    def bad(why: str) -> ConversionError:
        return ConversionError(f"{path} is not a valid .safetensors file: {why}")

    if len(data) < 8:
        raise bad(f"{len(data)} bytes, shorter than the 8-byte header length (truncated?)")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > len(data) - 8:
        raise bad(f"the header claims {header_len} bytes but the file has {len(data) - 8} after it "
                  "(truncated?)")
    try:
        header = json.loads(data[8 : 8 + header_len])
    except ValueError as error:
        raise bad(f"its header is not JSON ({error})") from None
    if not isinstance(header, dict):
        raise bad(f"its header is a JSON {type(header).__name__}, expected an object of tensor entries")
    body = memoryview(data)[8 + header_len :]
    state: StateDict = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if not isinstance(info, dict) or not {"dtype", "shape", "data_offsets"} <= set(info):
            raise bad(f"tensor {name!r} lacks dtype, shape or data_offsets")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if not isinstance(dtype, str) or dtype not in _SAFETENSORS_DTYPES:
            raise ConversionError(f"{path}: tensor {name!r} has unsupported dtype {dtype!r}; expected one of "
                                  f"{', '.join(_SAFETENSORS_DTYPES)}")
        ints = lambda v: isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool)  # noqa: E731
                                                     and x >= 0 for x in v)
        if not ints(shape) or not ints(offsets) or len(offsets) != 2:
            raise bad(f"tensor {name!r} has shape {shape!r} and data_offsets {offsets!r}; expected lists of "
                      "non-negative integers (two offsets)")
        start, end = offsets
        numpy_dtype = np.dtype(_numpy_dtype(dtype))
        if not start <= end <= len(body) or end - start != int(np.prod(shape)) * numpy_dtype.itemsize:
            raise bad(f"tensor {name!r} ({dtype} {tuple(shape)}) has data_offsets [{start}, {end}] that do "
                      f"not fit its size or the {len(body)} bytes of data (truncated?)")
        array = np.frombuffer(body[start:end], dtype=numpy_dtype)
        state[name] = _as_float32(array.reshape(shape))
    return state


def _import_torch():
    try:
        import torch
    except ImportError:
        raise ConversionError(
            "reading .bin/.pth/.pt checkpoints needs PyTorch (pip install torch); "
            ".safetensors files need no torch"
        ) from None
    return torch


def _torch_to_numpy(tensor) -> np.ndarray:
    tensor = tensor.detach().cpu()
    if tensor.is_floating_point():
        tensor = tensor.float()
    return tensor.numpy()


def read_torch_file(path: str | os.PathLike) -> StateDict:
    """Read a pickled PyTorch checkpoint or a TorchScript archive into numpy arrays."""
    torch = _import_torch()
    path = Path(path)
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                is_torchscript = any(n.endswith("/constants.pkl") or n.startswith("code/") or "/code/" in n
                                     for n in archive.namelist())
            if is_torchscript:
                module = torch.jit.load(str(path), map_location="cpu")
                return {k: _torch_to_numpy(v) for k, v in module.state_dict().items()}
    except Exception as error:  # a damaged archive: zipfile and TorchScript raise many types
        first = (str(error).strip().splitlines() or [type(error).__name__])[0][:200]
        raise ConversionError(f"cannot read {path} as a TorchScript archive: {first}") from None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a bad file
        first = (str(error).strip().splitlines() or [type(error).__name__])[0][:200]
        raise ConversionError(f"cannot read {path} as a PyTorch checkpoint: {first}") from None
    for wrapper in ("state_dict", "model", "module"):
        if isinstance(obj, Mapping) and isinstance(obj.get(wrapper), Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping):
        raise ConversionError(f"{path} holds a {type(obj).__name__}, expected a state dict of tensors")
    return {k: _torch_to_numpy(v) for k, v in obj.items() if isinstance(v, torch.Tensor)}


def read_json_file(path: str | os.PathLike, what: str = "config.json") -> dict:
    """A JSON object from `path`; unreadable, not JSON or not an object is a one-line ConversionError."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ConversionError(f"cannot read {path}: {error.strerror or error}") from None
    except ValueError as error:  # JSONDecodeError, UnicodeDecodeError
        raise ConversionError(f"{path} is corrupt: not valid JSON ({error}); expected the {what} of the "
                              "model") from None
    if not isinstance(data, dict):
        raise ConversionError(f"{path} holds a JSON {type(data).__name__}; expected an object ({what})")
    return data


def read_file(path: str | os.PathLike) -> StateDict:
    path = Path(path)
    if path.suffix == ".safetensors":
        return read_safetensors(path)
    return read_torch_file(path)


def read_hf_directory(directory: str | os.PathLike) -> StateDict:
    """The weights of a `save_pretrained` directory, single-file or sharded, safetensors preferred."""
    directory = Path(directory)
    for name in _HF_WEIGHT_FILES:
        if (directory / name).is_file():
            return read_file(directory / name)
        index = directory / f"{name}.index.json"
        if index.is_file():
            try:
                shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            except (ValueError, KeyError, TypeError, AttributeError) as error:
                raise ConversionError(
                    f"{index} is corrupt ({type(error).__name__}: {error}); expected JSON with a 'weight_map'"
                ) from None
            state: StateDict = {}
            for shard in shards:
                state.update(read_file(directory / shard))
            return state
    raise ConversionError(
        f"{directory} holds no weights: expected one of {', '.join(_HF_WEIGHT_FILES)} (or a sharded index)"
    )


def read_state_dict(source: str | os.PathLike) -> StateDict:
    """Weights from a Hugging Face directory or a single checkpoint file."""
    source = Path(source)
    if not (source.is_dir() or source.is_file()):
        raise ConversionError(f"{source} does not exist")
    state = read_hf_directory(source) if source.is_dir() else read_file(source)
    log.debug(f"read {len(state)} tensors ({sum(v.size for v in state.values())} values) from {source}")
    return state


def strip_prefix(state: StateDict, prefixes: Iterable[str]) -> StateDict:
    """Drop the first of `prefixes` that every key starts with (e.g. 'module.', 'dinov2.', 'visual.')."""
    for prefix in prefixes:
        if state and all(k.startswith(prefix) for k in state):
            return {k[len(prefix) :]: v for k, v in state.items()}
    return state


def check_state_dict(
    state: Mapping[str, np.ndarray],
    expected: Mapping[str, tuple[int, ...]],
    *,
    what: str,
    optional: Iterable[str] = (),
    ignored: Iterable[str] = (),
) -> None:
    """Raise one ConversionError naming every missing, unexpected and mis-shaped tensor with both shapes.

    `optional` keys may be absent; `ignored` keys may be present (e.g. buffers such as `position_ids`).
    """
    optional, ignored = set(optional), set(ignored)
    missing = [k for k in expected if k not in state and k not in optional]
    unexpected = [k for k in state if k not in expected and k not in ignored]
    misshaped = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k])]
    if not (missing or unexpected or misshaped):
        return
    lines = [f"the checkpoint does not fit {what}:"]
    lines += [f"  missing     {k}: expected shape {tuple(expected[k])}" for k in missing]
    lines += [f"  unexpected  {k}: shape {tuple(state[k].shape)}" for k in unexpected]
    lines += [
        f"  mis-shaped  {k}: checkpoint has {tuple(state[k].shape)}, expected {tuple(expected[k])}"
        for k in misshaped
    ]
    raise ConversionError("\n".join(lines))
