"""NumPy-aware msgpack codec, wire-compatible with openpi's ``openpi_client.msgpack_numpy``.

Imports only numpy and msgpack, so the client side works without JAX.

Encoding (the same as openpi's, so either side interoperates with openpi clients and servers):

* ``np.ndarray`` -> map ``{b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": dtype.str, b"shape": [...]}``
  (non-contiguous arrays are copied to C order by ``tobytes``);
* ``np.generic`` scalar -> map ``{b"__npgeneric__": True, b"data": <python scalar>, b"dtype": dtype.str}``;
* object (``O``), void/structured (``V``, which includes bfloat16) and complex (``c``) dtypes are refused, on both the
  packing and the unpacking side: there is no pickle fallback, so decoding untrusted bytes never runs code.

Decoding validates the descriptor (dtype string, shape of non-negative ints, byte count equal to the shape's size) and
raises :class:`DecodeError` (a ``ValueError``) naming the problem. Decoded arrays are zero-copy, read-only views of the
received bytes (as in openpi); call ``np.array(x)`` for a writable copy.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "DecodeError",
    "Packer",
    "UNSUPPORTED_DTYPE_KINDS",
    "Unpacker",
    "decode_hook",
    "encode_hook",
    "packb",
    "unpackb",
]

# object, void/structured (incl. bfloat16), complex, numpy 2's variable-width StringDType (its buffer
# holds pointers, not the strings)
UNSUPPORTED_DTYPE_KINDS = frozenset("OVcT")
_ND = b"__ndarray__"
_NG = b"__npgeneric__"


class DecodeError(ValueError):
    """A msgpack map claims to be an array/scalar but its descriptor is invalid."""


_MAX_DTYPE_CHARS = 64  # longer dtype strings are refused unparsed (the longest valid ones are ~30 characters)
_MAX_QUOTE = 120  # characters of received text an error message quotes


def _quote(value: Any) -> str:
    """``repr(value)``, cut to ``_MAX_QUOTE`` characters (errors must not echo unbounded input)."""
    if isinstance(value, list | tuple) and len(value) > 16:
        value = [*value[:16], "..."]
    s = repr(value)
    return s if len(s) <= _MAX_QUOTE else f"{s[:_MAX_QUOTE]}... ({len(s)} chars)"


def _check_dtype(dtype: np.dtype, where: str) -> np.dtype:
    if dtype.kind in UNSUPPORTED_DTYPE_KINDS:
        raise ValueError(f"unsupported dtype {dtype.str!r} ({dtype}) {where}: object, void and complex are refused")
    return dtype


def encode_hook(obj: Any) -> Any:
    """``default=`` hook for :func:`msgpack.packb`: numpy arrays and scalars to tagged maps."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "in array to pack")
        return {_ND: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "in scalar to pack")
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack-encode an object of type {type(obj).__module__}.{type(obj).__qualname__}")


def _get(obj: dict, key: bytes) -> Any:
    # openpi packs the tag keys as bytes; accept str keys too (clients in other languages often send str keys)
    if key in obj:
        return obj[key]
    skey = key.decode()
    if skey in obj:
        return obj[skey]
    raise DecodeError(f"array descriptor is missing the {skey!r} field")


def _parse_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str):
        raise DecodeError(f"array dtype must be a string, got {type(raw).__name__}")
    if len(raw) > _MAX_DTYPE_CHARS:
        raise DecodeError(f"invalid dtype {_quote(raw)}: longer than {_MAX_DTYPE_CHARS} characters")
    try:
        dtype = np.dtype(raw)
    except Exception as e:  # np.dtype raises TypeError/ValueError/SyntaxError on junk
        raise DecodeError(f"invalid dtype {_quote(raw)}: {_quote(str(e))}") from None
    try:
        return _check_dtype(dtype, "in received array")
    except ValueError as e:
        raise DecodeError(str(e)) from None


def _decode_array(obj: dict) -> np.ndarray:
    dtype = _parse_dtype(_get(obj, b"dtype"))
    shape = _get(obj, b"shape")
    if not isinstance(shape, list | tuple) or not all(type(d) is int and d >= 0 for d in shape):
        raise DecodeError(f"array shape must be a list of non-negative ints, got {_quote(shape)}")
    if len(shape) > 64:
        raise DecodeError(f"array has {len(shape)} dimensions (at most 64 are supported)")
    data = _get(obj, b"data")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"array data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise DecodeError(
            f"array data has {len(data)} bytes but shape {tuple(shape)} of dtype {dtype.str} needs {expected}"
        )
    return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))


def _decode_scalar(obj: dict) -> np.generic:
    dtype = _parse_dtype(_get(obj, b"dtype"))
    data = _get(obj, b"data")
    if not isinstance(data, bool | int | float | str | bytes):
        raise DecodeError(f"scalar data must be a bool/int/float/str/bytes, got {type(data).__name__}")
    try:
        return dtype.type(data)
    except Exception as e:
        raise DecodeError(f"cannot make a {dtype} scalar from {_quote(data)}: {_quote(str(e))}") from None


def decode_hook(obj: dict) -> Any:
    """``object_hook=`` for :func:`msgpack.unpackb`: tagged maps back to numpy arrays and scalars."""
    if _ND in obj or "__ndarray__" in obj:
        return _decode_array(obj)
    if _NG in obj or "__npgeneric__" in obj:
        return _decode_scalar(obj)
    return obj


def packb(obj: Any) -> bytes:
    """Serialize ``obj`` (nested dicts/lists of python values and numpy arrays/scalars) to msgpack bytes."""
    return msgpack.packb(obj, default=encode_hook, use_bin_type=True)


def unpackb(data: bytes, **kwargs: Any) -> Any:
    """Inverse of :func:`packb`. Strings come back as ``str``, tuples as lists, arrays as read-only ndarrays."""
    return msgpack.unpackb(data, object_hook=decode_hook, raw=False, **kwargs)


def Packer(**kwargs: Any) -> msgpack.Packer:  # a factory, named like the msgpack / openpi class
    """A reusable :class:`msgpack.Packer` with the numpy hook (``.pack(obj) -> bytes``)."""
    kwargs.setdefault("use_bin_type", True)
    return msgpack.Packer(default=encode_hook, **kwargs)


def Unpacker(**kwargs: Any) -> msgpack.Unpacker:
    """A streaming :class:`msgpack.Unpacker` with the numpy hook."""
    kwargs.setdefault("raw", False)
    return msgpack.Unpacker(object_hook=decode_hook, **kwargs)
