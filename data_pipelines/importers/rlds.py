"""RLDS episodes (Open X-Embodiment style), without TensorFlow.

An RLDS episode is ``{"steps": <steps>, "episode_metadata": {...}}`` where each step has
``observation`` (a dict holding an image, e.g. ``"image"``, and optionally ``"state"``), ``action`` (an array, or
a dict of arrays that is concatenated in ``action_keys`` order), ``language_instruction`` (str/bytes) and the flags
``is_first`` / ``is_last`` / ``is_terminal``.

Two sources are supported:

(a) **A TFDS dataset directory in ArrayRecord format** (``path`` = the version directory holding
    ``dataset_info.json`` / ``features.json``, or a parent of version directories; the newest is used). It is read
    with ``tfds.builder_from_directory(dir).as_data_source(split)``; in tensorflow-datasets 4.9.10 this works
    without TensorFlow: ArrayRecord records are parsed by TFDS's numpy example parser and ``Image`` features are
    decoded with PIL (or OpenCV). Datasets stored as **TFRecord** (most published OXE/RLDS datasets) need
    TensorFlow to read; convert them to ArrayRecord first (e.g. ``tfds convert_format``) or load them with TF and
    use (b). Nested ``steps`` come back as a per-step lazy sequence, so each step is decoded separately (fine for
    import, not fast).
(b) **An in-memory iterable of episode dicts** (e.g. ``tfds.as_numpy(ds)`` for users who have TF), where
    ``steps`` is either an iterable of step dicts or a dict of stacked arrays (``{"observation": {"image":
    (T, H, W, 3)}, "action": (T, A), ...}``).

Mapping: ``observation[image_key]`` -> ``frames``, ``observation[state_key]`` -> ``state`` (and ``agent_pos``),
``action`` -> ``actions``, first non-empty ``language_instruction`` -> ``language``. ``is_first`` must be set exactly
at step 0 and ``is_last`` exactly at the final step when the flags are present. All steps are kept, including the
final step whose action is a padding value in many RLDS datasets (drop it with ``drop_last_step=True``).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from data_pipelines.importers import DataError, Episode, emit_episodes, guard

IMAGE_KEY_CANDIDATES = ("image", "rgb", "agentview_image", "image_0", "front_image")


def _stack_steps(steps: Any) -> dict[str, Any]:
    """Turn an iterable of (nested) step dicts into one nested dict of stacked numpy arrays."""
    if isinstance(steps, Mapping):
        return dict(steps)
    rows = list(steps)
    if not rows:
        return {}

    def stack(items: list[Any]) -> Any:
        if isinstance(items[0], Mapping):
            return {k: stack([it[k] for it in items]) for k in items[0]}
        return np.stack([np.asarray(it) for it in items]) if not isinstance(items[0], (str, bytes)) else list(items)

    return stack(rows)


def _text(x: Any) -> str:
    if isinstance(x, np.ndarray):
        x = x.item() if x.shape == () else (x.tolist()[0] if x.size else "")
    if isinstance(x, bytes):
        return x.decode("utf-8", "replace")
    return "" if x is None else str(x)


def _tfds_source(path: str, split: str) -> tuple[Any, Any]:
    try:
        import tensorflow_datasets as tfds
    except ImportError as e:  # pragma: no cover - environment dependent
        raise DataError("tensorflow-datasets is needed to read a TFDS directory", source=path, field="<file>") from e
    if not os.path.isdir(path):
        raise DataError("TFDS dataset directory not found", source=path, field="<file>")
    d = path
    if not os.path.exists(os.path.join(d, "dataset_info.json")):
        cands = sorted(
            (c for c in os.listdir(d) if os.path.exists(os.path.join(d, c, "dataset_info.json"))),
            key=lambda v: tuple(int(p) if p.isdigit() else -1 for p in v.split(".")),
        )
        if not cands:
            raise DataError("no dataset_info.json here or in a version subdirectory", source=path, field="<file>")
        d = os.path.join(d, cands[-1])
    builder = guard(lambda: tfds.builder_from_directory(d), source=path, field="<file>")
    fmt = str(getattr(builder.info, "file_format", "") or "")
    if "array_record" not in fmt.lower():
        raise DataError(
            f"file format {fmt or '?'} needs TensorFlow; convert to array_record or use in-memory episodes",
            source=path,
            field="<file>",
        )
    if "steps" not in builder.info.features:
        raise DataError("not an RLDS dataset (no 'steps' feature)", source=path, field="steps")
    src = guard(lambda: builder.as_data_source(split=split), source=path, field="<file>")
    return builder, src


def iter_episodes(
    path: str | os.PathLike[str] | Iterable[Mapping[str, Any]],
    *,
    split: str = "train",
    image_key: str | None = None,
    state_key: str | None = "state",
    action_key: str = "action",
    action_keys: Sequence[str] | None = None,
    language_key: str = "language_instruction",
    drop_last_step: bool = False,
    source_name: str = "<memory>",
    drop_actions: bool = False,
    skip_bad: bool = False,
    allow_nan: bool = False,
    min_length: int = 1,
) -> Iterator[Episode]:
    """Yield RLDS episodes as Episode dicts.

    Args:
        path: a TFDS ArrayRecord dataset directory, or an iterable of RLDS episode dicts (see module doc).
        split: TFDS split to read (directory source only).
        image_key: key in ``observation`` of the camera (default: first of ``image``, ``rgb``, ... present, else the
            first 3-D uint8 entry).
        state_key: key in ``observation`` of proprioception, mapped to ``state`` and ``agent_pos`` (None: skip).
        action_key: step key of the action; if absent from the first episode the data is action-free.
        action_keys: if the action is a dict, concatenate these entries (default: sorted keys).
        language_key: step key of the instruction.
        drop_last_step: drop the final (``is_last``) step, whose action is padding in many datasets.
        source_name: name used in errors for in-memory input.
        drop_actions, skip_bad, allow_nan, min_length: see :mod:`data_pipelines.importers`.
    """
    if isinstance(path, (str, os.PathLike)):
        source = os.fspath(path)
        _, src = _tfds_source(source, split)
        episodes: Iterable[Any] = (functools.partial(src.__getitem__, i) for i in range(len(src)))
    else:
        source = source_name
        episodes = path
    state: dict[str, Any] = {"has_actions": None}

    def convert(eid: str, raw: Any) -> Episode:
        if callable(raw):  # a lazily read TFDS record
            raw = guard(raw, source=source, episode=eid, field="<record>")
        if not isinstance(raw, Mapping) or "steps" not in raw:
            raise DataError("episode has no 'steps'", source=source, episode=eid, field="steps")
        steps = guard(lambda: _stack_steps(raw["steps"]), source=source, episode=eid, field="steps")
        if state["has_actions"] is None:
            state["has_actions"] = action_key in steps
        obs = steps.get("observation")
        if not isinstance(obs, Mapping):
            raise DataError("steps have no 'observation' dict", source=source, episode=eid, field="observation")
        cam = image_key
        if cam is None:
            cam = next((k for k in IMAGE_KEY_CANDIDATES if k in obs), None)
            if cam is None:
                cam = next((k for k, v in obs.items() if getattr(v, "ndim", 0) == 4 and v.dtype == np.uint8), None)
        if cam is None or cam not in obs:
            raise DataError(
                f"no image key {cam!r} in observation (keys {sorted(obs)})", source=source, episode=eid, field="frames"
            )
        meta = raw.get("episode_metadata")
        if isinstance(meta, Mapping) and meta.get("episode_id") is not None:
            eid = _text(meta["episode_id"])
        ep: Episode = {"episode_id": eid, "frames": np.asarray(obs[cam])}
        if state_key is not None and state_key in obs:
            ep["state"] = np.asarray(obs[state_key])
            ep["agent_pos"] = ep["state"]
        if state["has_actions"] and not drop_actions:
            if action_key not in steps:
                raise DataError(f"steps have no {action_key!r}", source=source, episode=eid, field="actions")
            act = steps[action_key]
            if isinstance(act, Mapping):
                keys = list(action_keys) if action_keys is not None else sorted(act)
                missing = [k for k in keys if k not in act]
                if missing:
                    raise DataError(f"action entries {missing} missing", source=source, episode=eid, field="actions")
                parts = [np.asarray(act[k], dtype=np.float32) for k in keys]
                act = np.concatenate([p.reshape(len(p), -1) for p in parts], axis=1)
            ep["actions"] = np.asarray(act)
        if language_key in steps:
            texts = [_text(t) for t in steps[language_key]]
            lang = next((t for t in texts if t), "")
            if lang:
                ep["language"] = lang
        n = len(ep["frames"])
        for flag, pos in (("is_first", 0), ("is_last", n - 1)):
            if flag in steps:
                f = np.asarray(steps[flag]).astype(bool).reshape(-1)
                if len(f) != n or np.flatnonzero(f).tolist() != [pos]:
                    raise DataError(
                        f"{flag} must be True exactly at step {pos}, got {np.flatnonzero(f).tolist()}",
                        source=source,
                        episode=eid,
                        field=flag,
                    )
        if drop_last_step:
            for k in ("frames", "state", "agent_pos", "actions"):
                if k in ep:
                    ep[k] = ep[k][:-1]
        return ep

    def loaders() -> Iterator[tuple[str, Any]]:
        for i, raw in enumerate(episodes):
            eid = str(i)
            yield eid, (lambda eid=eid, raw=raw: convert(eid, raw))

    # Whether actions are required is decided by the first episode; ``convert`` enforces it for the others.
    yield from emit_episodes(
        source,
        loaders(),
        require_actions=False,
        drop_actions=drop_actions,
        skip_bad=skip_bad,
        allow_nan=allow_nan,
        min_length=min_length,
    )
