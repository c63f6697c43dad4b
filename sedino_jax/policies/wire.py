"""msgpack-numpy: the message encoding of openpi's policy server protocol, written here without openpi.

A numpy array travels as the msgpack map {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": shape}, a numpy scalar as {b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}; everything
else (dicts, lists, str, int, float, None) is plain msgpack. That is byte for byte what `openpi_client`'s
`msgpack_numpy.packb` writes and `unpackb` reads, so either side can be ours or openpi's. Object, void and
complex arrays are refused (openpi refuses them too: they would need pickles).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from sedino_jax.errors import SedinoError


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise SedinoError(f"cannot send a numpy {obj.dtype} value over msgpack (numbers and bools only)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__"):  # a jax array: send its host copy
        return _pack(np.asarray(obj))
    return obj


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """One message: numpy arrays and scalars (and jax arrays) inside dicts and lists, as msgpack bytes."""
    return msgpack.packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    """The inverse of `packb` (and of openpi-client's): arrays come back read-only, backed by `data`."""
    return msgpack.unpackb(data, object_hook=_unpack)
