"""The in-memory episode record every importer produces and every writer consumes.

An episode is a plain dict of numpy arrays plus a few scalars:

| key | shape / type | notes |
| --- | --- | --- |
| ``frames`` | (T, H, W, 3) uint8 | RGB, one per step |
| ``actions`` | (T, act_dim) float32 | env action units; absent (or ``None``) for action-free video |
| ``agent_pos`` | (T, d) float32 | optional proprioception (PushT: agent xy) |
| ``state`` | (T, k) float32 | optional full simulator state |
| ``language`` | str | optional instruction |
| ``episode_id`` | str | unique within a dataset |
| ``success`` | bool | optional |
| ``goal_pose`` | (3,) float32 | optional (PushT / PushT-M) |

:func:`validate_episode` checks one and raises a :class:`DataError` naming the source file,
episode and field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

Episode = dict[str, Any]
ARRAY_FIELDS = ("frames", "actions", "agent_pos", "state")


class DataError(ValueError):
    """Bad input data; the message names the file, the episode and the field."""

    def __init__(self, msg: str, *, source: str = "?", episode: str | int = "?", field: str = "?"):
        where = [str(source)]  # the parts that are known ("?": not about one episode / field)
        if str(episode) != "?":
            where.append(f"episode {episode}")
        if field != "?":
            where.append(f"field {field!r}")
        super().__init__(": ".join([*where, msg]))
        self.source, self.episode, self.field = source, episode, field


def validate_episode(
    ep: Mapping[str, Any],
    *,
    source: str = "?",
    required: Sequence[str] = ("frames",),
    min_length: int = 1,
    allow_nan: bool = False,
) -> Episode:
    """Check shapes, dtypes, lengths and finiteness; returns a normalised copy (float32, uint8)."""
    eid = ep.get("episode_id", "?")
    for f in required:
        if ep.get(f) is None:
            raise DataError("missing (required by the config)", source=source, episode=eid, field=f)
    out: Episode = dict(ep)
    length = None
    for f in ARRAY_FIELDS:
        if ep.get(f) is None:
            out.pop(f, None)
            continue
        a = np.asarray(ep[f])
        if f == "frames":
            if a.ndim != 4 or a.shape[-1] != 3:
                raise DataError(f"expected (T, H, W, 3), got {a.shape}", source=source, episode=eid, field=f)
            if a.dtype != np.uint8:
                if np.issubdtype(a.dtype, np.floating) and a.size and float(np.nanmax(a)) <= 1.0:
                    a = np.round(a * 255.0)
                a = np.clip(a, 0, 255).astype(np.uint8)
        else:
            if a.ndim == 1:
                a = a[:, None]
            if a.ndim != 2:
                raise DataError(f"expected (T, dim), got {a.shape}", source=source, episode=eid, field=f)
            a = a.astype(np.float32)
            if not allow_nan and not np.all(np.isfinite(a)):
                bad = int(np.argwhere(~np.isfinite(a))[0][0])
                raise DataError(f"non-finite value at step {bad}", source=source, episode=eid, field=f)
        if length is None:
            length = len(a)
        elif len(a) != length:
            raise DataError(f"length {len(a)} != {length} of the other fields", source=source, episode=eid, field=f)
        out[f] = a
    if length is None:
        raise DataError("episode has no array fields", source=source, episode=eid, field="frames")
    if length < min_length:
        raise DataError(
            f"episode has {length} steps, shorter than {min_length}", source=source, episode=eid, field="frames"
        )
    out["length"] = length
    out["has_actions"] = out.get("actions") is not None
    return out
