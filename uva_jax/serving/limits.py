"""Bounds on the work one request frame can cause, checked while it is decoded (no JAX; the client package may use it).

A frame under the size limit can still be expensive to decode: a map with millions of keys, an image sent as nested
lists, a long flat list of ints or a huge string each make msgpack build millions of Python objects. The documented
request is a map of a few named arrays, each packed as a small ``__ndarray__`` map whose pixels are one ``bin``
blob, so its msgpack *structure* is tiny whatever its byte size. :class:`FrameLimits` bounds that structure:

* ``max_map_len`` / ``max_array_len`` / ``max_str_len`` / ``max_bin_len`` -- msgpack's own per-container limits,
  checked on each header before anything is built;
* ``max_items`` -- the total number of list elements and map entries in the frame (counted as containers complete,
  so decoding stops after about ``max_items + max_array_len`` objects);
* ``max_depth`` -- the nesting depth of maps and lists (numpy arrays count as leaves).

:func:`limits_for_spec` derives them from an input spec; :func:`unpack_limited` decodes under them and raises
:class:`FrameTooComplex`. :func:`clip` shortens any text that quotes what a client sent.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import msgpack

from uva_jax.serving import msgpack_numpy

__all__ = ["FrameLimits", "FrameTooComplex", "clip", "limits_for_spec", "unpack_limited"]

MAX_QUOTE = 120  # characters of client-sent text an error message quotes


class FrameTooComplex(ValueError):
    """A frame whose msgpack structure exceeds :class:`FrameLimits` (decoding stopped early)."""


@dataclasses.dataclass(frozen=True)
class FrameLimits:
    """Structure limits of one request frame (defaults: a server without an input spec)."""

    max_map_len: int = 1024
    max_array_len: int = 4096
    max_str_len: int = 65536
    max_bin_len: int = 2**31 - 1
    max_items: int = 2**18
    max_depth: int = 8

    def unpack_kwargs(self) -> dict[str, int]:
        return {
            "max_map_len": self.max_map_len,
            "max_array_len": self.max_array_len,
            "max_str_len": self.max_str_len,
            "max_bin_len": self.max_bin_len,
            "max_ext_len": 0,  # the protocol has no ext types
        }


def clip(text: Any, limit: int = MAX_QUOTE) -> str:
    """``str(text)`` cut to ``limit`` characters, saying how long it was."""
    s = text if isinstance(text, str) else str(text)
    return s if len(s) <= limit else f"{s[:limit]}... ({len(s)} chars)"


def _dim_max(d: Any, wildcard: int) -> int:
    if d is None:
        return wildcard
    return max(d) if isinstance(d, tuple) else int(d)


def limits_for_spec(
    spec: Mapping[str, tuple[tuple[Any, ...], Any]] | None,
    max_frame_bytes: int | None = None,
    *,
    wildcard_dim: int = 64,
) -> FrameLimits:
    """Limits that admit every request matching ``spec`` (name -> (shape, dtype); ``None`` dims count as
    ``wildcard_dim``), sent as arrays or as nested lists, plus slack for extra keys the server drops.
    Without a spec: :class:`FrameLimits` defaults."""
    max_bin = max_frame_bytes if max_frame_bytes else FrameLimits.max_bin_len
    if not spec:
        return FrameLimits(max_bin_len=max_bin)
    shapes = [tuple(_dim_max(d, wildcard_dim) for d in shape) for shape, _ in spec.values()]
    # a nested list of shape (a, b, c) has a*b*c numbers and a*b + a lists: below 2 * prod + 1
    elements = sum(2 * math.prod(s) + 1 for s in shapes)
    largest_dim = max((d for s in shapes for d in s), default=1)
    deepest = max((len(s) for s in shapes), default=0)
    return FrameLimits(
        max_map_len=max(64, 4 * len(spec)),
        max_array_len=max(64, largest_dim),
        max_str_len=4096,
        max_bin_len=max_bin,
        max_items=min(max(4096, elements + 1024), 2**22),
        max_depth=deepest + 2,  # the observation map, one list per dim, and one spare
    )


def _depth(obj: Any, limit: int) -> int:
    """Nesting depth of dicts / lists (stops counting past ``limit``)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, dict | list):
            if d > deepest:
                deepest = d
                if deepest > limit:
                    return deepest
            stack.extend((child, d + 1) for child in (node.values() if isinstance(node, dict) else node))
    return deepest


def unpack_limited(data: bytes, limits: FrameLimits) -> Any:
    """:func:`msgpack_numpy.unpackb` under ``limits`` (raises :class:`FrameTooComplex`, or msgpack's / the codec's
    errors for malformed data)."""
    count = [0]

    def budget(n: int) -> None:
        count[0] += n
        if count[0] > limits.max_items:
            raise FrameTooComplex(
                f"request has more than {limits.max_items} list elements / map entries in all "
                "(send arrays as numpy arrays, not nested lists)"
            )

    def list_hook(lst: list) -> list:
        budget(len(lst))
        return lst

    def object_hook(obj: dict) -> Any:
        budget(len(obj))
        return msgpack_numpy.decode_hook(obj)

    try:
        obj = msgpack.unpackb(
            data, object_hook=object_hook, list_hook=list_hook, raw=False, use_list=True, **limits.unpack_kwargs()
        )
    except ValueError as e:  # msgpack's "N exceeds max_map_len(M)" & co.
        if "exceeds max_" in str(e):
            raise FrameTooComplex(f"request structure too large: {clip(e)}") from None
        raise
    if _depth(obj, limits.max_depth) > limits.max_depth:
        raise FrameTooComplex(f"request nests maps / lists deeper than {limits.max_depth} levels")
    return obj
