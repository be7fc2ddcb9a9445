"""Diffusion Policy / UVA zarr replay buffers (e.g. ``pusht_cchi_v7_replay.zarr``).

Layout (zarr v2 format, as written by Diffusion Policy's ``ReplayBuffer``)::

    <root>.zarr/
      data/img          (N, H, W, 3)  uint8, or float32 in 0..255 (DP's PushT file stores float32 0..255)
      data/state        (N, 5)        float32  agent x, y, block x, y, angle  -> ``state``; ``agent_pos`` = [:, :2]
      data/action       (N, 2)        float32                                 -> ``actions``
      data/keypoint ... (other arrays are ignored)
      meta/episode_ends (n_episodes,) int64   cumulative end index (exclusive) of each episode

A ``.zarr.zip`` (zarr ``ZipStore``) is read too. Works with zarr-python 2.x (the API DP uses) and 3.x.
Float images are treated as 0..255 unless an episode's maximum is <= 1 (then 0..1), or as set by
``image_range``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from data_pipelines.importers import DataError, Episode, emit_episodes, guard


def _open_root(path: str) -> Any:
    import zarr

    if not os.path.exists(path):
        raise DataError("file not found", source=path, field="<file>")
    if path.endswith(".zip") and os.path.isfile(path):
        store_cls = getattr(zarr, "ZipStore", None) or zarr.storage.ZipStore
        store = guard(lambda: store_cls(path, mode="r"), source=path, field="<file>")
        return guard(lambda: zarr.open_group(store=store, mode="r"), source=path, field="<file>")
    return guard(lambda: zarr.open_group(path, mode="r"), source=path, field="<file>")


def _get(root: Any, key: str, source: str, field: str) -> Any:
    try:
        return root[key]
    except Exception as e:  # noqa: BLE001 - KeyError / zarr's own errors, depending on the version
        raise DataError(
            f"key {key!r} not found in the zarr store ({type(e).__name__})", source=source, field=field
        ) from e


def _to_uint8(img: np.ndarray, image_range: str) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    img = img.astype(np.float32)
    if image_range == "auto":
        image_range = "0-1" if img.size and float(np.nanmax(img)) <= 1.0 else "0-255"
    if image_range == "0-1":
        img = img * 255.0
    elif image_range != "0-255":
        raise ValueError(f"image_range must be 'auto', '0-1' or '0-255', got {image_range!r}")
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def iter_episodes(
    path: str | os.PathLike[str],
    *,
    image_key: str = "img",
    action_key: str | None = "action",
    state_key: str | None = "state",
    agent_pos_dims: int | None = 2,
    episode_ends_key: str = "meta/episode_ends",
    image_range: str = "auto",
    language: str | None = None,
    episodes: Sequence[int] | None = None,
    drop_actions: bool = False,
    skip_bad: bool = False,
    allow_nan: bool = False,
    min_length: int = 1,
) -> Iterator[Episode]:
    """Yield the episodes of a zarr replay buffer.

    Args:
        path: ``*.zarr`` directory or ``*.zarr.zip`` file.
        image_key, action_key, state_key: array names under ``data/`` (``action_key``/``state_key`` may be None;
            a missing ``data/<action_key>`` means an action-free dataset).
        agent_pos_dims: ``agent_pos = state[:, :agent_pos_dims]`` (PushT: 2); None for no ``agent_pos``.
        episode_ends_key: where the cumulative episode end indices live.
        image_range: ``"auto"``, ``"0-255"`` or ``"0-1"`` for float image arrays.
        language: optional instruction attached to every episode.
        episodes: indices of the episodes to read (default all).
        drop_actions, skip_bad, allow_nan, min_length: see :mod:`data_pipelines.importers`.
    """
    source = os.fspath(path)
    root = _open_root(source)
    img = _get(root, f"data/{image_key}", source, "frames")
    ends = np.asarray(
        guard(lambda: _get(root, episode_ends_key, source, "episode_ends")[:], source=source, field="episode_ends")
    )
    n = img.shape[0]
    if ends.ndim != 1 or (ends.size and (np.any(np.diff(ends) < 0) or ends[0] < 0 or int(ends[-1]) != n)):
        raise DataError(
            f"episode_ends {ends.tolist()[:8]}... inconsistent with {n} steps (must be non-decreasing, last == N)",
            source=source,
            field="episode_ends",
        )
    data = _get(root, "data", source, "data")
    has_action = action_key is not None and action_key in data
    act = data[action_key] if has_action else None
    state = _get(root, f"data/{state_key}", source, "state") if state_key is not None and state_key in data else None
    for name, arr in (("actions", act), ("state", state)):
        if arr is not None and arr.shape[0] != n:
            raise DataError(f"has {arr.shape[0]} steps, data/{image_key} has {n}", source=source, field=name)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    index = range(len(ends)) if episodes is None else episodes

    def make(i: int):
        def load() -> Episode:
            s, e = int(starts[i]), int(ends[i])
            eid = str(i)
            ep: Episode = {"episode_id": eid}
            ep["frames"] = _to_uint8(
                guard(lambda: np.asarray(img[s:e]), source=source, episode=eid, field="frames"), image_range
            )
            if act is not None and not drop_actions:
                ep["actions"] = guard(lambda: np.asarray(act[s:e]), source=source, episode=eid, field="actions")
            if state is not None:
                st = guard(lambda: np.asarray(state[s:e]), source=source, episode=eid, field="state")
                ep["state"] = st
                if agent_pos_dims is not None and st.ndim == 2:
                    ep["agent_pos"] = st[:, :agent_pos_dims]
            if language is not None:
                ep["language"] = language
            return ep

        return str(i), load

    yield from emit_episodes(
        source,
        (make(i) for i in index),
        require_actions=has_action,
        drop_actions=drop_actions,
        skip_bad=skip_bad,
        allow_nan=allow_nan,
        min_length=min_length,
    )
