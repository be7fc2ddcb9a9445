"""Write validated episodes as a TFDS-compatible ArrayRecord dataset (see :mod:`uva_jax.data.storage`).

:func:`write_dataset` streams the episodes twice through a local staging file (so memory stays at
one episode): pass 1 validates every episode and fixes the schema, then the train/val split is
drawn **by episode** from ``seed``; pass 2 writes the shards and accumulates the normalisation
statistics over all episodes (as the official normaliser). Everything goes into a temporary
sibling directory that is renamed onto ``out_dir`` at the end, so a crash never leaves a
half-written dataset.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import tempfile
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from uva_jax.data import storage
from uva_jax.data.episodes import DataError, Episode, validate_episode

WRITER_VERSION = "1.1.0"  # 1.1: the split is drawn as get_val_mask (rng.choice)
STAT_FIELDS = ("actions", "agent_pos")


class _RunningStats:
    """Per-dimension min / max / mean / std over the rows of (T, d) arrays (float64 accumulators)."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | None = None
        self.sumsq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def update(self, a: np.ndarray) -> None:
        a = np.asarray(a, np.float64).reshape(len(a), -1)
        if not len(a):
            return
        if self.sum is None:
            d = a.shape[1]
            self.sum, self.sumsq = np.zeros(d), np.zeros(d)
            self.min, self.max = np.full(d, np.inf), np.full(d, -np.inf)
        self.n += len(a)
        self.sum += a.sum(0)
        self.sumsq += np.square(a).sum(0)
        self.min = np.minimum(self.min, a.min(0))
        self.max = np.maximum(self.max, a.max(0))

    def result(self) -> dict[str, Any] | None:
        if self.sum is None:
            return None
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean**2, 0.0))
        return {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
            "count": int(self.n),
        }


def _episode_schema(ep: Episode, *, source: str, index: int) -> dict[str, dict[str, Any]]:
    eid = ep.get("episode_id", index)
    return {k: storage.field_spec(k, v, source=source, episode=eid) for k, v in ep.items() if v is not None}


def _merge_schema(schema: dict, new: dict, *, source: str, episode: Any) -> None:
    """Grow / check the dataset schema; only ``actions`` may be missing from some episodes."""
    for k, spec in new.items():
        if k in schema and schema[k] != spec:
            raise DataError(f"{spec} differs from the other episodes' {schema[k]}", source=source, episode=episode,
                            field=k)  # fmt: skip
        schema.setdefault(k, spec)
    for k in schema:
        if k not in new and k != "actions":
            raise DataError("present in other episodes but missing here", source=source, episode=episode, field=k)


def _prepare(ep: Episode, schema: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Fill the features of one validated episode (empty ``actions`` when it has none)."""
    out: dict[str, Any] = {}
    for k, spec in schema.items():
        v = ep.get(k)
        if v is None and k == "actions":
            v = np.zeros((0, *spec["shape"][1:]), spec["dtype"])
        if spec["kind"] == "tensor":
            v = np.asarray(v, spec["dtype"])
        out[k] = v
    return out


def _split_indices(n: int, val_ratio: float, seed: int) -> np.ndarray:
    """Boolean (n,) mask of the validation episodes: ``round(n * val_ratio)`` of them (>= 1 when
    ``val_ratio > 0`` and ``n >= 2``, at most ``n - 1``), drawn without replacement by
    ``np.random.default_rng(seed).choice`` as Diffusion Policy's / UVA's ``get_val_mask``: with the
    official ``val_ratio=0.02, seed=42`` an import of DP's 206-episode PushT zarr holds out the same
    episodes as the official runs (18, 90, 134, 157)."""
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    n_val = int(round(n * val_ratio))
    if val_ratio > 0 and n >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, max(n - 1, 0))
    mask = np.zeros(n, bool)
    if n_val:
        mask[np.random.default_rng(seed).choice(n, size=n_val, replace=False)] = True
    return mask


def write_dataset(
    episodes: Iterable[Episode],
    out_dir: str | os.PathLike,
    *,
    metadata: Mapping[str, Any],
    val_ratio: float = 0.02,
    seed: int = 42,
    shard_size: int = 256,
    overwrite: bool = False,
    min_length: int = 1,
    source: str = "?",
) -> dict[str, Any]:
    """Validate, split (by episode) and write ``episodes`` to ``out_dir``; returns the metadata dict.

    Args:
        episodes: Episode dicts (see :mod:`uva_jax.data.episodes`); consumed once.
        out_dir: the dataset directory to create (must not exist unless ``overwrite``).
        metadata: descriptive metadata merged into ``metadata.json`` (task, fps, action units,
            generator version, ...); the writer's computed keys (counts, shapes, shards) win.
        val_ratio: fraction of episodes held out as the ``val`` split.
        seed: seed of the train/val draw (42, as the official PushT task config).
        shard_size: episodes per ArrayRecord shard.
        overwrite: replace an existing ``out_dir``.
        min_length: minimal episode length passed to ``validate_episode``.
        source: name of the episodes' origin, used in error messages.

    Raises:
        DataError: an invalid episode (naming the episode and field), duplicate episode ids or
            inconsistent fields across episodes.
    """
    from array_record.python.array_record_module import ArrayRecordWriter
    from tensorflow_datasets.core import splits as tfds_splits
    from tensorflow_datasets.core.folder_dataset import write_metadata

    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    out_dir = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(out_dir) and not overwrite:
        raise FileExistsError(f"{out_dir} exists (pass overwrite=True to replace it)")
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.tmp-", dir=parent)
    try:
        # pass 1: validate, fix the schema, stage
        schema: dict[str, dict[str, Any]] = {}
        ids: set[str] = set()
        staging = os.path.join(tmp, "staging.pkl")
        n = 0
        with open(staging, "wb") as f:
            for i, raw in enumerate(episodes):
                ep = dict(raw)
                ep.setdefault("episode_id", f"{i:06d}")
                ep["episode_id"] = str(ep["episode_id"])
                ep = validate_episode(ep, source=source, min_length=min_length)
                eid = ep["episode_id"]
                if eid in ids:
                    raise DataError("duplicate episode_id", source=source, episode=eid, field="episode_id")
                ids.add(eid)
                _merge_schema(schema, _episode_schema(ep, source=source, index=i), source=source, episode=eid)
                pickle.dump(ep, f, protocol=pickle.HIGHEST_PROTOCOL)
                n += 1
        if n == 0:
            raise DataError("no episodes to write", source=source, field="episodes")
        schema = {k: schema[k] for k in sorted(schema)}
        is_val = _split_indices(n, val_ratio, seed)
        counts = {"train": int((~is_val).sum()), "val": int(is_val.sum())}
        features = storage.build_features(schema)

        # pass 2: write the shards and the statistics (all splits)
        num_shards = {s: -(-counts[s] // shard_size) for s in storage.SPLITS}
        shards: dict[str, list[dict[str, Any]]] = {s: [] for s in storage.SPLITS}
        writers: dict[str, Any] = {}
        in_shard = {s: 0 for s in storage.SPLITS}
        steps = {s: 0 for s in storage.SPLITS}
        with_actions = {s: 0 for s in storage.SPLITS}
        ids_per_split: dict[str, list[str]] = {s: [] for s in storage.SPLITS}
        stats = {k: _RunningStats() for k in STAT_FIELDS}
        with open(staging, "rb") as f:
            for i in range(n):
                ep = pickle.load(f)
                split = "val" if is_val[i] else "train"
                if split not in writers:
                    name = storage.shard_name(split, len(shards[split]), num_shards[split])
                    shards[split].append({"file": name, "num_records": 0})
                    writers[split] = ArrayRecordWriter(os.path.join(tmp, name), storage.WRITER_OPTIONS)
                writers[split].write(features.serialize_example(_prepare(ep, schema)))
                shards[split][-1]["num_records"] += 1
                in_shard[split] += 1
                if in_shard[split] == shard_size:
                    writers.pop(split).close()
                    in_shard[split] = 0
                steps[split] += ep["length"]
                with_actions[split] += int(ep["has_actions"])
                ids_per_split[split].append(ep["episode_id"])
                # over every episode, validation included: the official normaliser is fit on the
                # whole replay buffer (PushTImageDataset.get_normalizer)
                for k in STAT_FIELDS:
                    if ep.get(k) is not None:
                        stats[k].update(ep[k])
        for w in writers.values():
            w.close()
        os.remove(staging)

        # TFDS metadata (dataset_info.json / features.json) for tfds.builder_from_directory
        split_infos = [
            tfds_splits.SplitInfo(
                name=s,
                shard_lengths=[sh["num_records"] for sh in shards[s]],
                num_bytes=sum(os.path.getsize(os.path.join(tmp, sh["file"])) for sh in shards[s]),
                filename_template=None,
            )
            for s in storage.SPLITS
            if shards[s]
        ]
        write_metadata(
            data_dir=tmp,
            features=features,
            split_infos=split_infos,
            version="1.0.0",
            check_data=False,
            description=str(metadata.get("description", "UVA episodes")),
        )

        frames = schema.get("frames", {}).get("shape", [None])
        meta: dict[str, Any] = {
            "fps": 10,
            "action_units": "env units (absolute target position, px)",
            **dict(metadata),
            "format": storage.FORMAT,
            "format_version": storage.FORMAT_VERSION,
            "tfds_name": storage.DATASET_NAME,
            "writer_version": WRITER_VERSION,
            "frame_encoding": "raw uint8 RGB, zlib-compressed tf.train.Example bytes",
            "frame_shape": frames[1:],
            "split_seed": int(seed),
            "split_method": "get_val_mask",  # default_rng(seed).choice(n, n_val, replace=False)
            "val_ratio": float(val_ratio),
            "num_episodes": n,
            "splits": {s: {"episodes": counts[s], "steps": int(steps[s])} for s in storage.SPLITS},
            "counts": counts,
            "has_actions": {s: bool(with_actions[s]) for s in storage.SPLITS},
            "episodes_with_actions": with_actions,
            "fields": sorted(k for k in schema if k not in ("length", "has_actions")),
            "schema": schema,
            "shards": shards,
            "episode_ids": ids_per_split,
            "created_unix": time.time(),
        }
        norm = {k: r for k, s in stats.items() if (r := s.result()) is not None}
        norm["split"] = "all"
        with open(os.path.join(tmp, storage.METADATA_FILE), "w") as fh:
            json.dump(meta, fh, indent=1)
        with open(os.path.join(tmp, storage.NORM_STATS_FILE), "w") as fh:
            json.dump(norm, fh, indent=1)

        # atomic publish
        os.chmod(tmp, 0o755)
        old = None
        if os.path.exists(out_dir):
            old = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.old-", dir=parent)
            os.rmdir(old)
            os.rename(out_dir, old)
        os.rename(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return meta
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
