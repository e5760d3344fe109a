"""msgpack with NumPy arrays, wire-compatible with ``openpi_client.msgpack_numpy``.

An array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": [...]}`` and a NumPy scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": ...}``
(bytes keys, C order). Decoding is safe by construction: no pickle, no object / void / string
dtypes, the byte count must match dtype x shape, and messages are bounded in size, nesting and
array rank. Decoded arrays are read-only views of the message buffer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from duetwm.errors import DuetError, require

msgpack = require("msgpack", "serve", "the serving protocol's message codec")

# dtype kinds allowed on the wire: bool, signed/unsigned integers, floats.
_ALLOWED_KINDS = frozenset("biuf")
MAX_NDIM = 8
MAX_DEPTH = 32
DEFAULT_MAX_BYTES = 16 * 1024 * 1024


class CodecError(DuetError, ValueError):
    """A message is not valid msgpack-numpy, is too large or carries a forbidden type."""


def _check_dtype(dtype_str: Any) -> np.dtype:
    if isinstance(dtype_str, bytes):
        dtype_str = dtype_str.decode("ascii", "replace")
    if not isinstance(dtype_str, str) or len(dtype_str) > 8:
        raise CodecError(f"array dtype {dtype_str!r} is not a dtype string")
    try:
        dtype = np.dtype(dtype_str)
    except TypeError as e:
        raise CodecError(f"array dtype {dtype_str!r} is not understood: {e}") from None
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise CodecError(f"array dtype {dtype_str!r} (kind {dtype.kind!r}) is not allowed; only bool, int, uint, float")
    return dtype


def _encode(obj: Any) -> Any:
    """msgpack ``default`` hook: NumPy arrays and scalars -> tagged maps."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS or obj.dtype.fields is not None:
            raise CodecError(f"cannot send an array of dtype {obj.dtype} (only bool, int, uint, float)")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise CodecError(f"cannot send a scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise CodecError(f"cannot send an object of type {type(obj).__name__}")


def _get(obj: dict, key: str) -> Any:
    """Tagged-map field under a bytes key (openpi) or, from other writers, a str key."""
    if key.encode() in obj:
        return obj[key.encode()]
    return obj.get(key)


def _decode_array(obj: dict) -> np.ndarray:
    dtype = _check_dtype(_get(obj, "dtype"))
    shape = _get(obj, "shape")
    data = _get(obj, "data")
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) > MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise CodecError(f"array shape {shape!r} is not a list of at most {MAX_NDIM} non-negative integers")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"array data is {type(data).__name__}, expected bytes")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if count * dtype.itemsize != len(data):
        raise CodecError(
            f"array of shape {list(shape)} and dtype {dtype.str} needs {count * dtype.itemsize} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype, count=count).reshape(shape)


def _decode_generic(obj: dict) -> np.generic:
    dtype = _check_dtype(_get(obj, "dtype"))
    value = _get(obj, "data")
    if not isinstance(value, (bool, int, float)):
        raise CodecError(f"scalar value {value!r} is not a number")
    try:
        return dtype.type(value)
    except (OverflowError, ValueError) as e:
        raise CodecError(f"scalar {value!r} does not fit dtype {dtype.str}: {e}") from None


def _object_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        return _decode_array(obj)
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        return _decode_generic(obj)
    return obj


def packb(obj: Any) -> bytes:
    """Serialise ``obj`` (dicts, lists, str, numbers, bytes, NumPy arrays / scalars) to msgpack bytes."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise CodecError(f"cannot encode message: {e}") from None


def _depth(obj: Any, level: int = 0) -> int:
    if level > MAX_DEPTH:
        raise CodecError(f"message nests deeper than {MAX_DEPTH} levels")
    if isinstance(obj, dict):
        for v in obj.values():
            _depth(v, level + 1)
    elif isinstance(obj, list):
        for v in obj:
            _depth(v, level + 1)
    return level


def unpackb(data: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Parse one msgpack message (at most ``max_bytes``) into Python objects and NumPy arrays.

    Raises :class:`CodecError` naming the problem for anything that is not a well-formed message.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected a binary msgpack message, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise CodecError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    if len(data) == 0:
        raise CodecError("empty message")
    try:
        obj = msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True, use_list=True)
    except CodecError:
        raise
    except msgpack.ExtraData:
        raise CodecError("message holds more than one msgpack object") from None
    except (msgpack.UnpackException, ValueError, TypeError, UnicodeDecodeError) as e:
        raise CodecError(f"not a valid msgpack message: {type(e).__name__}: {e}") from None
    except RecursionError:
        raise CodecError(f"message nests deeper than {MAX_DEPTH} levels") from None
    _depth(obj)
    return obj
