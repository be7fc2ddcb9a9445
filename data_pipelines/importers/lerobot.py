"""LeRobot datasets, codebase versions v2.1 and v3.0 (read with pyarrow + PyAV; the ``lerobot`` package is not needed).

Layout assumed (written from knowledge of LeRobot's format; not checked against a live dataset here):

``meta/info.json``: ``codebase_version`` (``"v2.1"`` / ``"v3.0"``), ``fps``, ``chunks_size``, ``data_path`` and
``video_path`` templates, ``features`` ``{name: {"dtype": "video" | "image" | "float32" | ..., "shape": [...]}}``.

v2.1::

    data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet      one file per episode
    videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
    meta/episodes.jsonl   {"episode_index", "tasks": [...], "length"}      (episode_chunk = index // chunks_size)
    meta/tasks.jsonl      {"task_index", "task"}

v3.0::

    data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet              many episodes per file
    videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4    many episodes per file
    meta/episodes/chunk-XXX/file-XXX.parquet   columns episode_index, tasks, length, data/chunk_index,
        data/file_index, dataset_from_index, dataset_to_index, videos/{key}/chunk_index, videos/{key}/file_index,
        videos/{key}/from_timestamp, videos/{key}/to_timestamp (+ stats/...)
    meta/tasks.parquet    task strings (a ``task`` column or the pandas index) with ``task_index``

Data parquet columns: one per non-video feature (``observation.state``, ``action`` as fixed-size lists),
``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``. ``image`` features are stored in the
parquet as ``{"bytes", "path"}`` structs (PNG/JPEG) and decoded with PIL. A video frame is the decoded frame whose
presentation time is nearest ``timestamp`` (+ the episode's ``from_timestamp`` in v3), within
``video_tolerance_s`` (default 0.4 / fps).

Mapping: camera (``camera_key`` or the first of ``observation.image`` / ``observation.images.*``) -> ``frames``;
``observation.state`` -> ``agent_pos`` and/or ``state`` (``state_as``); ``action`` -> ``actions`` (a dataset without
an ``action`` feature is action-free); the episode's task -> ``language``.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from data_pipelines.importers import DataError, Episode, emit_episodes, guard


def _read_json(path: str, source: str) -> Any:
    if not os.path.isfile(path):
        raise DataError(f"{os.path.relpath(path, source)} not found", source=source, field="<meta>")
    with open(path) as f:
        return guard(lambda: json.load(f), source=source, field="<meta>")


def _read_jsonl(path: str, source: str) -> list[dict[str, Any]]:
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [guard(lambda line=line: json.loads(line), source=source, field="<meta>") for line in f if line.strip()]


def _read_parquet(path: str, source: str, episode: str | int, field: str) -> Any:
    import pyarrow.parquet as pq

    if not os.path.isfile(path):
        raise DataError(f"{os.path.relpath(path, source)} not found", source=source, episode=episode, field=field)
    return guard(lambda: pq.read_table(path), source=source, episode=episode, field=field)


def _column(table: Any, name: str, feature: dict[str, Any] | None, source: str, eid: str, field: str) -> np.ndarray:
    if name not in table.column_names:
        raise DataError(f"column {name!r} missing from the data parquet", source=source, episode=eid, field=field)
    values = table.column(name).to_pylist()

    def conv() -> np.ndarray:
        return np.asarray([np.asarray(v, dtype=np.float64) if v is not None else np.nan for v in values])

    a = guard(conv, source=source, episode=eid, field=field)
    if a.dtype == object:
        raise DataError(f"column {name!r} has ragged rows", source=source, episode=eid, field=field)
    if feature is not None and "shape" in feature:
        want = tuple(int(s) for s in feature["shape"])
        got = a.shape[1:] if a.ndim > 1 else (1,)
        if int(np.prod(got)) != int(np.prod(want)):
            raise DataError(f"rows have shape {got}, info.json says {want}", source=source, episode=eid, field=field)
    return a.reshape(len(a), -1)


class _VideoCache:
    """Decodes one mp4 at a time and keeps its frames (with their presentation times) for reuse."""

    def __init__(self) -> None:
        self.path: str | None = None
        self.times = np.zeros(0)
        self.frames = np.zeros((0, 1, 1, 3), np.uint8)

    def load(self, path: str, source: str, eid: str, field: str) -> tuple[np.ndarray, np.ndarray]:
        if path != self.path:
            if not os.path.isfile(path):
                raise DataError(
                    f"video {os.path.relpath(path, source)} not found", source=source, episode=eid, field=field
                )

            def decode() -> tuple[np.ndarray, np.ndarray]:
                import av

                times, frames = [], []
                with av.open(path) as c:
                    stream = c.streams.video[0]
                    for fr in c.decode(stream):
                        t = fr.time if fr.time is not None else float(fr.pts * stream.time_base)
                        times.append(float(t))
                        frames.append(fr.to_ndarray(format="rgb24"))
                if not frames:
                    raise ValueError("no frames decoded")
                order = np.argsort(times, kind="stable")
                return np.asarray(times)[order], np.stack(frames)[order]

            self.times, self.frames = guard(decode, source=source, episode=eid, field=field)
            self.path = path
        return self.times, self.frames


def _pick_frames(
    times: np.ndarray, frames: np.ndarray, want: np.ndarray, tol: float, source: str, eid: str, field: str
) -> np.ndarray:
    idx = np.clip(np.searchsorted(times, want), 0, len(times) - 1)
    prev = np.clip(idx - 1, 0, len(times) - 1)
    idx = np.where(np.abs(times[prev] - want) <= np.abs(times[idx] - want), prev, idx)
    err = np.abs(times[idx] - want)
    if np.any(err > tol):
        k = int(np.argmax(err > tol))
        raise DataError(
            f"no video frame within {tol:.4f}s of timestamp {want[k]:.4f}s (step {k}; video has "
            f"{len(times)} frames up to {times[-1]:.4f}s)",
            source=source,
            episode=eid,
            field=field,
        )
    return frames[idx]


def _decode_images(table: Any, key: str, source: str, eid: str) -> np.ndarray:
    from PIL import Image

    if key not in table.column_names:
        raise DataError(f"image column {key!r} missing", source=source, episode=eid, field="frames")

    def dec() -> np.ndarray:
        out = []
        for v in table.column(key).to_pylist():
            raw = v.get("bytes") if isinstance(v, dict) else v
            if raw is None and isinstance(v, dict) and v.get("path"):
                with open(os.path.join(source, v["path"]), "rb") as f:
                    raw = f.read()
            out.append(np.asarray(Image.open(io.BytesIO(raw)).convert("RGB")))
        return np.stack(out)

    return guard(dec, source=source, episode=eid, field="frames")


def iter_episodes(
    path: str | os.PathLike[str],
    *,
    camera_key: str | None = None,
    state_key: str | None = "observation.state",
    action_key: str = "action",
    state_as: str = "both",
    episodes: Sequence[int] | None = None,
    video_tolerance_s: float | None = None,
    drop_actions: bool = False,
    skip_bad: bool = False,
    allow_nan: bool = False,
    min_length: int = 1,
) -> Iterator[Episode]:
    """Yield the episodes of a local LeRobot dataset (v2.1 or v3.0) root directory.

    Args:
        path: dataset root (holding ``meta/info.json``).
        camera_key: video/image feature to use as ``frames`` (default ``observation.image`` or the first camera).
        state_key: feature mapped to state (None: none).
        action_key: action feature; if info.json has no such feature the dataset is action-free.
        state_as: ``"agent_pos"``, ``"state"`` or ``"both"``.
        episodes: episode indices to read (default all, in index order).
        video_tolerance_s: max |frame time - timestamp| (default 0.4 / fps).
        drop_actions, skip_bad, allow_nan, min_length: see :mod:`data_pipelines.importers`.
    """
    source = os.fspath(path)
    if not os.path.isdir(source):
        raise DataError("dataset directory not found", source=source, field="<file>")
    info = _read_json(os.path.join(source, "meta", "info.json"), source)
    version = str(info.get("codebase_version", ""))
    if not (version.startswith("v2") or version.startswith("v3")):
        raise DataError(
            f"unsupported codebase_version {version!r} (need v2.1 or v3.0)", source=source, field="codebase_version"
        )
    v3 = version.startswith("v3")
    features: dict[str, Any] = info.get("features", {})
    fps = float(info.get("fps", 0) or 0)
    tol = video_tolerance_s if video_tolerance_s is not None else (0.4 / fps if fps > 0 else 1e-3)
    cams = [k for k, f in features.items() if f.get("dtype") in ("video", "image")]
    cam = camera_key or ("observation.image" if "observation.image" in cams else (sorted(cams)[0] if cams else None))
    if cam is None or cam not in features:
        raise DataError(f"camera {cam!r} not among the video/image features {cams}", source=source, field="frames")
    is_video = features[cam].get("dtype") == "video"
    has_actions = action_key in features
    if state_as not in ("agent_pos", "state", "both"):
        raise ValueError(f"state_as must be 'agent_pos', 'state' or 'both', got {state_as!r}")
    chunks_size = int(info.get("chunks_size", 1000) or 1000)
    meta = os.path.join(source, "meta")

    # task strings by task_index, and per-episode records
    tasks: dict[int, str] = {}
    ep_rows: dict[int, dict[str, Any]] = {}
    if v3:
        tp = os.path.join(meta, "tasks.parquet")
        if os.path.isfile(tp):
            t = _read_parquet(tp, source, "?", "<meta>").to_pydict()
            names = (
                t.get("task")
                or t.get("__index_level_0__")
                or next((v for k, v in t.items() if k != "task_index" and v and isinstance(v[0], str)), [])
            )
            tasks = {int(i): str(s) for i, s in zip(t.get("task_index", range(len(names))), names, strict=False)}
        ep_dir = os.path.join(meta, "episodes")
        files = sorted(os.path.join(r, f) for r, _, fs in os.walk(ep_dir) for f in fs if f.endswith(".parquet"))
        if not files:
            raise DataError("no meta/episodes/**/*.parquet", source=source, field="<meta>")
        for fp in files:
            tb = _read_parquet(fp, source, "?", "<meta>").to_pylist()
            for row in tb:
                ep_rows[int(row["episode_index"])] = row
    else:
        tasks = {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(os.path.join(meta, "tasks.jsonl"), source)}
        for r in _read_jsonl(os.path.join(meta, "episodes.jsonl"), source):
            ep_rows[int(r["episode_index"])] = r
        if not ep_rows:
            ep_rows = {i: {"episode_index": i} for i in range(int(info.get("total_episodes", 0)))}
    index = sorted(ep_rows) if episodes is None else list(episodes)
    videos = _VideoCache()
    tables: dict[str, Any] = {}

    def data_table(ep_idx: int, row: dict[str, Any], eid: str) -> Any:
        if v3:
            if "data/chunk_index" not in row:
                raise DataError("episode metadata lacks data/chunk_index", source=source, episode=eid, field="<meta>")
            rel = info["data_path"].format(
                chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
            )
        else:
            rel = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet").format(
                episode_chunk=ep_idx // chunks_size, episode_index=ep_idx
            )
        p = os.path.join(source, rel)
        if p not in tables:
            tables.clear()  # keep one file in memory
            tables[p] = _read_parquet(p, source, eid, "<data>")
        table = tables[p]
        if "episode_index" in table.column_names:
            import pyarrow.compute as pc

            table = table.filter(pc.equal(table.column("episode_index"), ep_idx))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        if table.num_rows == 0:
            raise DataError("no rows in the data parquet", source=source, episode=eid, field="<data>")
        return table

    def make(ep_idx: int):
        eid = str(ep_idx)

        def load() -> Episode:
            if ep_idx not in ep_rows:
                raise DataError("episode not in the dataset metadata", source=source, episode=eid, field="<meta>")
            row = ep_rows[ep_idx]
            table = data_table(ep_idx, row, eid)
            ep: Episode = {"episode_id": eid}
            if is_video:
                if "timestamp" in table.column_names:
                    ts = np.asarray(table.column("timestamp").to_pylist(), dtype=np.float64)
                else:
                    ts = np.arange(table.num_rows) / fps
                if v3:
                    k = f"videos/{cam}/"
                    if k + "chunk_index" not in row:
                        raise DataError(
                            f"episode metadata lacks {k}chunk_index", source=source, episode=eid, field="frames"
                        )
                    rel = info["video_path"].format(
                        video_key=cam, chunk_index=int(row[k + "chunk_index"]), file_index=int(row[k + "file_index"])
                    )
                    ts = ts + float(row.get(k + "from_timestamp", 0.0) or 0.0)
                else:
                    rel = info["video_path"].format(
                        video_key=cam, episode_chunk=ep_idx // chunks_size, episode_index=ep_idx
                    )
                times, frames = videos.load(os.path.join(source, rel), source, eid, "frames")
                ep["frames"] = _pick_frames(times, frames, ts, tol, source, eid, "frames")
            else:
                ep["frames"] = _decode_images(table, cam, source, eid)
            if has_actions and not drop_actions:
                ep["actions"] = _column(table, action_key, features[action_key], source, eid, "actions")
            if state_key is not None and state_key in features:
                st = _column(table, state_key, features[state_key], source, eid, "state")
                if state_as in ("state", "both"):
                    ep["state"] = st
                if state_as in ("agent_pos", "both"):
                    ep["agent_pos"] = st
            lang = None
            if "task_index" in table.column_names and tasks:
                lang = tasks.get(int(table.column("task_index")[0].as_py()))
            if lang is None:
                t = row.get("tasks")
                if isinstance(t, (list, tuple)) and t:
                    lang = str(t[0])
                elif isinstance(t, str):
                    lang = t
            if lang:
                ep["language"] = lang
            return ep

        return eid, load

    yield from emit_episodes(
        source,
        (make(i) for i in index),
        require_actions=has_actions,
        drop_actions=drop_actions,
        skip_bad=skip_bad,
        allow_nan=allow_nan,
        min_length=min_length,
    )
