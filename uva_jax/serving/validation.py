"""Request checks of the policy server: frame -> validated observation dict, or :class:`InvalidRequest`.

Decoding runs under :class:`~uva_jax.serving.limits.FrameLimits` (bounded work per frame). With an input spec
(name -> (shape without batch, dtype)) each named array must match its shape, and its dtype must be one of the
accepted ones for the spec's dtype (extra keys are dropped):

* integer spec (e.g. ``uint8`` pixels): that integer dtype, or a narrower integer type that converts exactly
  (``int8`` -> ``int16``); wider or other-signed integers (``uint16``/``uint32``/``uint64`` pixels would wrap
  modulo 256), floats and ``bool`` are refused with ``InvalidDtype``;
* float spec (e.g. ``float32`` state): any float or integer dtype (cast to the spec's dtype); ``bool`` refused;
* bool spec: ``bool`` only; other kinds: numpy's ``same_kind`` casting.

Error messages quote at most :data:`~uva_jax.serving.limits.MAX_QUOTE` characters of anything the client sent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np

from uva_jax.serving import msgpack_numpy
from uva_jax.serving.limits import FrameLimits, FrameTooComplex, clip, unpack_limited

__all__ = [
    "Dim",
    "InvalidRequest",
    "Spec",
    "dtype_accepted",
    "decode_request",
    "normalize_spec",
    "validate_observation",
]

Dim = int | tuple[int, ...] | None  # a size, a set of allowed sizes, or any size
Spec = dict[str, tuple[tuple[Dim, ...], np.dtype]]


class InvalidRequest(ValueError):
    """A request the server refuses; ``error_type`` is sent to the client with the message."""

    def __init__(self, message: str, error_type: str = "InvalidObservation") -> None:
        super().__init__(message)
        self.error_type = error_type


def _norm_dim(d: Any) -> Dim:
    if d is None:
        return None
    if isinstance(d, list | tuple | set | frozenset):
        return tuple(int(x) for x in d)
    return int(d)


def normalize_spec(spec: Mapping[str, Any] | None) -> Spec | None:
    """name -> (shape, dtype) pairs or objects with ``.shape``/``.dtype`` -> :data:`Spec`."""
    if spec is None:
        return None
    out = {}
    for name, entry in spec.items():
        if hasattr(entry, "shape") and hasattr(entry, "dtype"):
            shape, dtype = entry.shape, entry.dtype
        else:
            shape, dtype = entry
        out[str(name)] = (tuple(_norm_dim(d) for d in shape), np.dtype(dtype))
    return out


def _dim_ok(want: Dim, got: int) -> bool:
    return want is None or (got in want if isinstance(want, tuple) else got == want)


def _shape_str(shape: Sequence[Dim]) -> str:
    def one(d: Dim) -> str:
        return "*" if d is None else "|".join(map(str, d)) if isinstance(d, tuple) else str(d)

    return "(" + ", ".join(one(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _keys_str(keys: Sequence[Any], limit: int = 8) -> str:
    shown = [clip(k, 40) for k in list(keys)[:limit]]
    more = f" +{len(keys) - limit} more" if len(keys) > limit else ""
    return "[" + ", ".join(repr(k) for k in shown) + more + "]"


def dtype_accepted(got: np.dtype, want: np.dtype) -> bool:
    """Whether an array of dtype ``got`` is accepted for a spec entry of dtype ``want`` (see the module doc)."""
    got, want = np.dtype(got), np.dtype(want)
    if got == want:
        return True
    if got.kind == "b" or want.kind == "b":
        return False
    if want.kind in "iu":
        return got.kind in "iu" and np.can_cast(got, want, casting="safe")
    if want.kind == "f":
        return got.kind in "fiu"
    return bool(np.can_cast(got, want, casting="same_kind"))


def _as_array(name: str, value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, np.generic | bool | int | float | str | list):
        try:
            arr = np.asarray(value)
        except Exception as e:
            raise InvalidRequest(f"observation {clip(name)!r}: cannot convert to an array: {clip(e)}") from None
    else:
        raise InvalidRequest(
            f"observation {clip(name)!r} has unsupported type {type(value).__name__} (expected a numpy array)"
        )
    if arr.dtype.kind in msgpack_numpy.UNSUPPORTED_DTYPE_KINDS:
        raise InvalidRequest(f"observation {clip(name)!r} has unsupported dtype {arr.dtype}", "InvalidDtype")
    return arr


def _check_finite(name: str, arr: np.ndarray) -> None:
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        n_nan, n_inf = int(np.isnan(arr).sum()), int(np.isinf(arr).sum())
        raise InvalidRequest(
            f"observation {clip(name)!r} contains non-finite values ({n_nan} NaN, {n_inf} inf)", "NonFiniteValue"
        )


def validate_observation(obs: Any, spec: Spec | None) -> dict:
    """Check a decoded request; return the dict of arrays to batch (raises :class:`InvalidRequest`)."""
    if not isinstance(obs, dict):
        raise InvalidRequest(f"observation must be a msgpack map (dict), got {type(obs).__name__}", "InvalidMessage")
    bad_keys = [k for k in obs if not isinstance(k, str)]
    if bad_keys:
        raise InvalidRequest(f"observation keys must be strings, got {_keys_str(bad_keys, 3)}", "InvalidMessage")
    if spec is None:
        if not obs:
            raise InvalidRequest("observation is empty", "InvalidMessage")
        out = {k: _as_array(k, v) for k, v in obs.items()}
        for k, a in out.items():
            _check_finite(k, a)
        return out
    missing = [k for k in spec if k not in obs]
    if missing:
        raise InvalidRequest(
            f"observation is missing key(s) {missing} (expected {sorted(spec)}, got {len(obs)} key(s): "
            f"{_keys_str(sorted(obs))})",
            "MissingKey",
        )
    out = {}
    for name, (shape, dtype) in spec.items():
        arr = _as_array(name, obs[name])
        if arr.ndim != len(shape) or not all(_dim_ok(w, g) for w, g in zip(shape, arr.shape, strict=True)):
            raise InvalidRequest(
                f"observation {name!r} has shape {clip(_shape_str(arr.shape))}, expected {_shape_str(shape)} "
                "(one example, without batch dimension)",
                "InvalidShape",
            )
        if arr.dtype != dtype:
            if not dtype_accepted(arr.dtype, dtype):
                raise InvalidRequest(
                    f"observation {name!r} has dtype {arr.dtype}, expected {dtype} (accepted: {_accepted_str(dtype)})",
                    "InvalidDtype",
                )
            arr = arr.astype(dtype)
        _check_finite(name, arr)
        out[name] = arr
    return out


def _accepted_str(want: np.dtype) -> str:
    if want.kind in "iu":
        return f"{want} or a narrower integer type that converts exactly"
    if want.kind == "f":
        return "any float or integer dtype"
    return str(want)


def decode_request(message: bytes | str, spec: Spec | None = None, limits: FrameLimits | None = None) -> dict:
    """Frame -> validated observation dict (raises :class:`InvalidRequest`)."""
    if isinstance(message, str):
        raise InvalidRequest("got a text frame; send the observation as a binary msgpack frame", "InvalidMessage")
    try:
        obs = unpack_limited(message, limits or FrameLimits())
    except FrameTooComplex as e:
        raise InvalidRequest(str(e), "RequestTooComplex") from None
    except msgpack.StackError:
        raise InvalidRequest("request nests maps / lists too deeply", "RequestTooComplex") from None
    except msgpack_numpy.DecodeError as e:
        raise InvalidRequest(f"invalid array in request: {clip(e, 300)}", "InvalidArray") from None
    except Exception as e:  # msgpack raises ValueError/ExtraData/FormatError/TypeError/...
        raise InvalidRequest(f"malformed msgpack ({type(e).__name__}: {clip(e)})", "MalformedMessage") from None
    return validate_observation(obs, spec)
