"""grain input pipeline: episodes -> windows -> normalised, augmented batches.

Deterministic given the seed (shuffle and per-window augmentation draw from grain's seeded
streams), sharded per host (in blocks of the local batch over the shuffled window order, so the
hosts' batches together are the global batch one process would draw), and checkpointable: ``iterator.get_state()`` /
``set_state()`` resume mid-epoch with the identical rest of the sequence. Several sources can be
mixed with weights (e.g. PushT demos + action-free video); every window carries ``has_actions``
so the trainer never applies an action loss where there are no actions.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import grain
import numpy as np

from uva_jax.data.text_features import episode_text
from uva_jax.data.transforms import AugmentConfig, MinMaxNormalizer, augment_clip
from uva_jax.data.windows import WindowSpec, extract_window, window_starts

DEFAULT_CACHE_MB = 512.0  # data.episode_cache_mb
MIN_CACHED_EPISODES = 8


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    batch_size: int = 32
    seed: int = 0
    shuffle: bool = True
    num_epochs: int | None = None  # None = repeat forever
    augment: AugmentConfig | None = AugmentConfig()
    drop_remainder: bool = True
    shard_index: int = 0
    shard_count: int = 1
    act_dim: int = 2


class WindowSource:
    """Random access over all windows of an episode source (``__len__``/``__getitem__``)."""

    def __init__(
        self,
        episodes: Any,
        spec: WindowSpec,
        normalizers: Mapping[str, MinMaxNormalizer],
        act_dim: int,
        text_features: Mapping[str, np.ndarray] | None = None,
        cache_mb: float = DEFAULT_CACHE_MB,
    ):
        self.episodes = episodes
        self.spec = spec
        self.normalizers = dict(normalizers)
        self.act_dim = act_dim
        self.text_features = text_features  # {instruction: feature}: windows get ``text``
        # decoded episodes kept (least recently used out first) up to this many bytes; at least
        # MIN_CACHED_EPISODES stay whatever their size (a window's neighbours share the decode)
        self.cache_bytes = int(float(cache_mb) * (1 << 20))
        if hasattr(episodes, "lengths"):
            lengths = list(episodes.lengths)
        else:
            lengths = [_length(episodes[i]) for i in range(len(episodes))]
        self.index = window_starts(lengths, spec)
        self._cache: dict[int, Any] = {}  # insertion order = recency (re-inserted on a hit)
        self._sizes: dict[int, int] = {}
        self._bytes = 0  # sum of _sizes
        self._lock = threading.Lock()  # grain's prefetch threads read windows concurrently

    def __getstate__(self) -> dict[str, Any]:  # worker processes: no lock, no cached episodes
        state = dict(self.__dict__)
        state.pop("_lock", None)
        state["_cache"], state["_sizes"], state["_bytes"] = {}, {}, 0
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.index)

    def _episode(self, e: int) -> Any:
        """Episode ``e`` through an LRU cache of ``cache_mb``: shuffled windows of a dataset that fits
        are decoded once per episode, not once per window."""
        with self._lock:
            ep = self._cache.pop(e, None)
            if ep is not None:
                self._cache[e] = ep  # most recent last
                return ep
        ep = self.episodes[e]  # decoded outside the lock: threads decode different episodes at once
        size = _nbytes(ep)
        with self._lock:
            if e not in self._cache:
                self._cache[e], self._sizes[e] = ep, size
                self._bytes += size
            while len(self._cache) > MIN_CACHED_EPISODES and self._bytes > self.cache_bytes:
                old = next(iter(self._cache))
                self._cache.pop(old)
                self._bytes -= self._sizes.pop(old)
        return ep

    def __getitem__(self, i: int) -> dict[str, Any]:
        e, start = self.index[int(i)]
        w = extract_window(self._episode(int(e)), int(start), self.spec)
        if "actions" in w:
            if "action" in self.normalizers:
                w["actions"] = self.normalizers["action"].normalize(w["actions"])
        else:
            w["actions"] = np.zeros((self.spec.n_actions, self.act_dim), np.float32)
        if "agent_pos" in w and "agent_pos" in self.normalizers:
            w["agent_pos"] = self.normalizers["agent_pos"].normalize(w["agent_pos"])
        if self.text_features is not None:
            ep = self._episode(int(e))
            w["text"] = episode_text(self.text_features, ep, source=str(getattr(self.episodes, "path", "?")))
        w["episode_index"] = np.int64(e)
        w["window_start"] = np.int64(start)
        return w


def _nbytes(ep: Any) -> int:
    """Bytes of an episode's arrays (memory-mapped ones count their mapped size)."""
    if isinstance(ep, Mapping):
        return sum(_nbytes(v) for v in ep.values())
    return int(getattr(ep, "nbytes", 0))


def _length(ep: Mapping[str, Any]) -> int:
    return int(ep["length"]) if "length" in ep else len(ep["frames"])


def _select_variant(w: dict[str, Any], v: int) -> dict[str, Any]:
    return {**w, "history_moments": w["history_moments"][v], "future_moments": w["future_moments"][v]}


def _augment(cfg: AugmentConfig):
    def fn(w: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        if "history_moments" in w:  # cached latents: augmentation = one of the cached variants
            return _select_variant(w, int(rng.integers(len(w["history_moments"]))))
        if "future_frames" not in w:  # history-only windows
            return {**w, "history_frames": augment_clip(w["history_frames"], rng, cfg)}
        clip = np.concatenate([w["history_frames"], w["future_frames"]], 0)
        clip = augment_clip(clip, rng, cfg)
        n = len(w["history_frames"])
        return {**w, "history_frames": clip[:n], "future_frames": clip[n:]}

    return fn


class HostBlocks(grain.MapDataset):
    """Host ``index`` of ``count``'s part of the global window order, in blocks of its local batch:
    local element ``k`` is global element ``(k // local) * local * count + index * local + k % local``.
    Batched by ``local``, the hosts' batches side by side (process order) are exactly the global
    batch a single process would draw with ``local * count``, so results (and checkpointed
    iterator positions, counted in batches) do not depend on the number of processes."""

    def __init__(self, parent: grain.MapDataset, index: int, count: int, local: int):
        super().__init__(parent)
        if not 0 <= index < count:
            raise ValueError(f"shard_index {index} is not in [0, {count})")
        self._index, self._count, self._local = int(index), int(count), int(local)
        self._blocks = len(parent) // (self._local * self._count)

    def __len__(self) -> int:
        return self._blocks * self._local

    def _global(self, k: int) -> int:
        b, j = divmod(int(k), self._local)
        return (b * self._count + self._index) * self._local + j

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        return self._parent[self._global(index)]

    def __str__(self) -> str:
        return f"HostBlocks(index={self._index}, count={self._count}, local={self._local})"


def window_dataset(source: WindowSource, cfg: LoaderConfig) -> grain.MapDataset:
    ds = grain.MapDataset.source(source)
    if cfg.shuffle:
        ds = ds.seed(cfg.seed).shuffle()
    return ds


def make_loader(
    sources: Sequence[WindowSource] | WindowSource, cfg: LoaderConfig, weights: Sequence[float] | None = None
) -> grain.IterDataset:
    """Batched iterable dataset; ``iter(...)`` gives a checkpointable iterator of numpy batches."""
    if isinstance(sources, WindowSource):
        sources = [sources]
    parts = [window_dataset(s, dataclasses.replace(cfg, seed=cfg.seed + 7919 * k)) for k, s in enumerate(sources)]
    ds = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights)
    ds = ds.repeat(cfg.num_epochs)
    if cfg.augment is not None:  # before the host split: a window's augmentation depends on its global index
        ds = ds.seed(cfg.seed + 1).random_map(_augment(cfg.augment))
    else:
        ds = ds.map(lambda w: _select_variant(w, 0) if "history_moments" in w else w)
    if cfg.shard_count > 1:
        ds = HostBlocks(ds, cfg.shard_index, cfg.shard_count, cfg.batch_size)
    ds = ds.batch(cfg.batch_size, drop_remainder=cfg.drop_remainder)
    return ds.to_iter_dataset()
