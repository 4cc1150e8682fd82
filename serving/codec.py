"""msgpack with numpy arrays, byte-compatible with openpi_client.msgpack_numpy (no pickle, ever).

An array travels as the map {"__ndarray__": True, "data": raw bytes, "dtype": numpy dtype string,
"shape": [dims]}, a numpy scalar as {"__npgeneric__": True, "data": value, "dtype": ...}. openpi
writes these keys as msgpack bin (Python bytes); str keys are accepted too. Object, void and
complex dtypes are refused both ways: they are how pickle sneaks in.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"
_REFUSED_KINDS = ("V", "O", "c")


class CodecError(ValueError):
    """Bytes that are not a message of this protocol; the text is one line for the peer."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _REFUSED_KINDS:
        raise CodecError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {_ARRAY: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _field(obj: dict, name: bytes) -> Any:
    return obj[name] if name in obj else obj[name.decode()]


def _decode(obj: dict) -> Any:
    is_array = _ARRAY in obj or _ARRAY.decode() in obj
    is_scalar = _SCALAR in obj or _SCALAR.decode() in obj
    if not (is_array or is_scalar):
        return obj
    try:
        dtype = np.dtype(_field(obj, b"dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise CodecError(f"unsupported dtype {dtype}")
        if is_scalar:
            return dtype.type(_field(obj, b"data"))
        shape = tuple(int(n) for n in _field(obj, b"shape"))
        data = _field(obj, b"data")
        if not isinstance(data, bytes) or any(n < 0 for n in shape) or len(data) != dtype.itemsize * int(np.prod(shape)):
            raise CodecError(
                f"array of dtype {dtype} and shape {shape} does not match its {len(data) if isinstance(data, bytes) else 0} data bytes"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except CodecError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise CodecError(f"malformed array: {type(exc).__name__}: {exc}") from None


def packb(obj: Any) -> bytes:
    """Encode a message (maps, lists, str, numbers, numpy arrays and scalars)."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode a message; CodecError for anything that is not one. Arrays come back read-only views
    of the message bytes (copy before writing into them)."""
    if max_bytes is not None and len(data) > max_bytes:
        raise CodecError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except Exception as exc:  # noqa: BLE001 -- msgpack raises many types for bad bytes
        raise CodecError(f"not a msgpack message ({type(exc).__name__})") from None
