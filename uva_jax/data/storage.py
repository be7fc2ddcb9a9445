"""On-disk episode datasets: TFDS-compatible ArrayRecord files, read without TensorFlow.

Layout of a dataset directory (written by :func:`data_pipelines.writer.write_dataset`)::

    DIR/
      metadata.json                  # shapes, fps, units, counts, shards, field list, ...
      norm_stats.json                # per-dim min/max/mean/std of actions / agent_pos (all splits)
      dataset_info.json, features.json   # TFDS metadata
      uva_episodes-train.array_record-00000-of-0000N
      uva_episodes-val.array_record-00000-of-0000M

One record per episode, serialised as a TFDS ``tf.train.Example`` (TFDS's own numpy serialiser, no
TensorFlow): per-step arrays are ``tfds.features.Tensor`` with a ragged first (time) dimension,
frames are raw uint8 compressed with zlib (lossless). Files are written with ``group_size:1`` so
every episode is one random-access read. Three readers work on the same files:

* :func:`open_dataset` (this module): an :class:`EpisodeSource` (``len`` / ``[i]`` -> Episode dict),
  pickleable, usable directly as a grain ``RandomAccessDataSource``;
* ``tfds.builder_from_directory(DIR).as_data_source(split)`` (decoded dicts, text as bytes);
* ``grain.sources.ArrayRecordDataSource(shard_paths(DIR, split))`` (raw bytes; decode with
  :meth:`EpisodeSource.decode`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from uva_jax.data.episodes import DataError, Episode

DATASET_NAME = "uva_episodes"
FORMAT = "uva_episodes/array_record+tf_example"
FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
NORM_STATS_FILE = "norm_stats.json"
WRITER_OPTIONS = "group_size:1"  # one record per chunk: O(1) random access per episode
PER_STEP_FIELDS = ("frames", "actions", "agent_pos", "state")
SPLITS = ("train", "val")


def shard_name(split: str, index: int, num_shards: int) -> str:
    """TFDS file name of one shard (``{DATASET}-{SPLIT}.array_record-{X:05d}-of-{Y:05d}``)."""
    return f"{DATASET_NAME}-{split}.array_record-{index:05d}-of-{num_shards:05d}"


def field_spec(name: str, value: Any, *, source: str = "?", episode: str | int = "?") -> dict[str, Any]:
    """JSON-able description ``{"kind", "dtype", "shape"}`` of one episode field (shape ``None`` = time)."""
    if name in PER_STEP_FIELDS:
        a = np.asarray(value)
        return {"kind": "tensor", "dtype": str(a.dtype), "shape": [None, *a.shape[1:]]}
    if isinstance(value, (str, bytes)):
        return {"kind": "text", "dtype": "str", "shape": []}
    if isinstance(value, (bool, np.bool_)):
        return {"kind": "scalar", "dtype": "bool", "shape": []}
    if isinstance(value, (int, np.integer)):
        return {"kind": "scalar", "dtype": "int64", "shape": []}
    if isinstance(value, (float, np.floating)):
        return {"kind": "scalar", "dtype": "float32", "shape": []}
    if isinstance(value, (np.ndarray, list, tuple)):
        a = np.asarray(value)
        if a.dtype == np.float64:
            a = a.astype(np.float32)
        if a.dtype.kind not in "biuf":
            raise DataError(f"unsupported array dtype {a.dtype}", source=source, episode=episode, field=name)
        return {"kind": "tensor", "dtype": str(a.dtype), "shape": list(a.shape)}
    raise DataError(f"unsupported value type {type(value).__name__}", source=source, episode=episode, field=name)


def build_features(schema: Mapping[str, Mapping[str, Any]]):
    """The ``tfds.features.FeaturesDict`` for a schema of :func:`field_spec` entries."""
    from tensorflow_datasets.core import features as tfds_features

    feats = {}
    for name, spec in schema.items():
        if spec["kind"] == "text":
            feats[name] = tfds_features.Text()
        elif spec["kind"] == "scalar":
            feats[name] = tfds_features.Scalar(dtype=np.dtype(spec["dtype"]))
        else:
            shape = tuple(None if s is None else int(s) for s in spec["shape"])
            enc = "zlib" if name == "frames" else "none"
            feats[name] = tfds_features.Tensor(shape=shape, dtype=np.dtype(spec["dtype"]), encoding=enc)
    return tfds_features.FeaturesDict(feats)


def shard_paths(path: str | os.PathLike, split: str = "train") -> list[str]:
    """Absolute paths of a split's ArrayRecord shards (for ``grain.sources.ArrayRecordDataSource``)."""
    meta = _read_json(os.path.join(os.fspath(path), METADATA_FILE))
    return [os.path.join(os.fspath(path), s["file"]) for s in meta.get("shards", {}).get(split, [])]


def _read_json(fn: str) -> dict[str, Any]:
    if not os.path.isfile(fn):
        raise DataError("file is missing", source=fn, field=os.path.basename(fn))
    try:
        with open(fn) as f:
            out = json.load(f)
    except (OSError, ValueError) as e:
        raise DataError(f"cannot parse JSON ({e})", source=fn, field=os.path.basename(fn)) from e
    if not isinstance(out, dict):
        raise DataError("expected a JSON object", source=fn, field=os.path.basename(fn))
    return out


def _open_reader(fn: str, expected: int | None):
    from array_record.python.array_record_module import ArrayRecordReader

    if not os.path.isfile(fn):
        raise DataError("ArrayRecord shard is missing", source=fn, field="records")
    try:
        reader = ArrayRecordReader(fn, "readahead_buffer_size:0")
        n = reader.num_records()
    except Exception as e:  # the C++ reader raises RuntimeError on truncated / corrupt files
        raise DataError(f"truncated or corrupt ArrayRecord file ({e})", source=fn, field="records") from e
    if expected is not None and n != expected:
        raise DataError(f"has {n} records, metadata says {expected}", source=fn, field="records")
    return reader


class EpisodeSource:
    """Random access to the episodes of one split (``len``, ``[i]`` -> Episode dict of numpy arrays).

    Attributes:
        path: the dataset directory.
        split: ``"train"`` or ``"val"``.
        metadata: the parsed ``metadata.json``.
        norm_stats: the parsed ``norm_stats.json``.
    """

    def __init__(self, path: str | os.PathLike, split: str = "train"):
        self.path = os.fspath(path)
        self.split = split
        if not os.path.isdir(self.path):
            raise DataError(
                "dataset directory does not exist (write one with `python -m data_pipelines.generate --out DIR` "
                "or data_pipelines.writer.write_dataset)",
                source=os.path.abspath(self.path),
            )
        meta_fn = os.path.join(self.path, METADATA_FILE)
        self.metadata = _read_json(meta_fn)
        self.norm_stats = _read_json(os.path.join(self.path, NORM_STATS_FILE))
        if self.metadata.get("format") != FORMAT:
            raise DataError(f"unknown dataset format {self.metadata.get('format')!r}", source=meta_fn, field="format")
        if split not in self.metadata.get("splits", {}):
            raise DataError(
                f"unknown split {split!r}; have {sorted(self.metadata.get('splits', {}))}",
                source=meta_fn,
                field="split",
            )
        self.schema: dict[str, dict[str, Any]] = self.metadata["schema"]
        self._shards: list[tuple[str, int]] = [
            (os.path.join(self.path, s["file"]), int(s["num_records"])) for s in self.metadata["shards"].get(split, [])
        ]
        self._offsets = np.cumsum([0] + [n for _, n in self._shards])
        self._features = build_features(self.schema)
        self._readers: list[Any] | None = None
        self._open()

    def _open(self) -> None:
        self._readers = [_open_reader(fn, n) for fn, n in self._shards]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_readers"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._open()

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __repr__(self) -> str:
        return f"EpisodeSource({self.path!r}, split={self.split!r}, episodes={len(self)})"

    def read_bytes(self, index: int) -> tuple[bytes, str]:
        """The serialised record of episode ``index`` and the shard file it came from."""
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"episode index {index} out of range for {n} episodes")
        if self._readers is None:
            self._open()
        s = int(np.searchsorted(self._offsets, i, side="right") - 1)
        fn = self._shards[s][0]
        try:
            (rec,) = self._readers[s].read([i - int(self._offsets[s])])
        except Exception as e:
            raise DataError(f"cannot read record ({e})", source=fn, episode=i, field="records") from e
        return rec, fn

    def decode(self, record: bytes, *, source: str = "?", episode: str | int = "?") -> Episode:
        """Decode one serialised record into an Episode dict (numpy arrays, ``str`` text)."""
        try:
            raw = self._features.deserialize_example_np(record)
        except Exception as e:
            raise DataError(f"corrupt record ({e})", source=source, episode=episode, field="records") from e
        ep: Episode = {}
        for name, spec in self.schema.items():
            v = raw[name]
            if spec["kind"] == "text":
                ep[name] = v.decode("utf-8") if isinstance(v, bytes) else str(v)
            elif spec["kind"] == "scalar":
                ep[name] = np.asarray(v).astype(spec["dtype"]).item()
            else:
                ep[name] = np.asarray(v)
        if not ep.get("has_actions", "actions" in ep):
            ep.pop("actions", None)
        return ep

    def __getitem__(self, index: int) -> Episode:
        rec, fn = self.read_bytes(index)
        return self.decode(rec, source=fn, episode=index)

    def __getitems__(self, indices: Sequence[int]) -> list[Episode]:
        return [self[i] for i in indices]

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def downsample_indices(n: int, max_n: int | None, seed: int = 42) -> np.ndarray:
    """Sorted indices of at most ``max_n`` of ``n`` episodes: all when ``max_n`` is 0 / None or
    ``n <= max_n``, else ``default_rng(seed).choice(n, max_n, replace=False)`` in episode order, as
    Diffusion Policy's ``downsample_mask`` draws its ``max_train_episodes`` (e.g. 90 on PushT)."""
    if max_n is not None and max_n < 0:
        raise ValueError(f"max_train_episodes must be >= 0, got {max_n}")
    if not max_n or n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=int(max_n), replace=False))


class EpisodeSubset:
    """A view of some episodes of a source (``len``, ``[i]``), in the given order."""

    def __init__(self, episodes: Any, indices: Sequence[int]):
        self.episodes = episodes
        self.indices = [int(i) for i in indices]
        n = len(episodes)
        bad = [i for i in self.indices if not 0 <= i < n]
        if bad:
            raise IndexError(f"episode indices {bad[:5]} out of range for {n} episodes ({episodes!r})")
        if hasattr(episodes, "lengths"):
            lengths = list(episodes.lengths)
            self.lengths = [lengths[i] for i in self.indices]
        for attr in ("path", "split", "metadata", "norm_stats", "schema"):
            if hasattr(episodes, attr):
                setattr(self, attr, getattr(episodes, attr))

    def __len__(self) -> int:
        return len(self.indices)

    def __repr__(self) -> str:
        return f"EpisodeSubset({self.episodes!r}, {len(self)} episodes)"

    def __getitem__(self, index: int) -> Episode:
        return self.episodes[self.indices[index]]


def open_dataset(path: str | os.PathLike, split: str = "train") -> EpisodeSource:
    """Open one split of a dataset directory written by ``data_pipelines.writer.write_dataset``.

    Raises:
        DataError: missing / unparsable metadata, unknown split, missing, truncated or corrupt shard
            (the message names the file).
    """
    return EpisodeSource(path, split)
