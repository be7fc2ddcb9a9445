"""Training inputs from a config: dataset(s) on disk -> grain iterator of host-local numpy batches,
the normalizers (the dataset's norm_stats.json, saved with checkpoints), and a fixed validation set."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from uva_jax.config import UVAConfig
from uva_jax.data.episodes import DataError
from uva_jax.data.latent_cache import CachedEpisodes, LatentCache
from uva_jax.data.loader import DEFAULT_CACHE_MB, LoaderConfig, WindowSource, make_loader
from uva_jax.data.storage import EpisodeSubset, downsample_indices, open_dataset
from uva_jax.data.text_features import load_text_features
from uva_jax.data.transforms import AugmentConfig, MinMaxNormalizer
from uva_jax.data.windows import WindowSpec

HOST_ONLY_KEYS = ("episode_index", "window_start")  # kept on the host for error messages


def normalizers_from_stats(
    stats: Mapping[str, Any], action_dims: Sequence[int] | None = None
) -> dict[str, MinMaxNormalizer]:
    """Min-max normalisers (to [-1, 1]) from a dataset's ``norm_stats.json``.

    ``action_dims``: the action dimensions that are normalised; the others pass through unchanged
    (scale 1, offset 0). ``None`` = all (PushT); ``(0, 1, 2)`` = position only, as the official
    robomimic / LIBERO absolute-action normaliser (rot6d and gripper identity); ``()`` = none (UMI).
    """
    out = {}
    if "actions" in stats:
        norm = MinMaxNormalizer.from_min_max(stats["actions"]["min"], stats["actions"]["max"])
        if action_dims is not None:
            n = norm.scale.shape[-1]
            bad = [d for d in action_dims if not 0 <= int(d) < n]
            if bad:
                raise ValueError(
                    f"data.action_norm_dims {list(action_dims)}: dims {bad} out of range for {n}-d actions"
                )
            keep = np.zeros(n, bool)
            keep[[int(d) for d in action_dims]] = True
            norm = dataclasses.replace(
                norm,
                scale=np.where(keep, norm.scale, 1.0).astype(np.float32),
                offset=np.where(keep, norm.offset, 0.0).astype(np.float32),
            )
        out["action"] = norm
    if "agent_pos" in stats:
        out["agent_pos"] = MinMaxNormalizer.from_min_max(stats["agent_pos"]["min"], stats["agent_pos"]["max"])
    return out


def normalizers_to_json(norms: Mapping[str, MinMaxNormalizer]) -> dict[str, Any]:
    return {k: v.to_dict() for k, v in norms.items()}


def normalizers_from_json(d: Mapping[str, Any]) -> dict[str, MinMaxNormalizer]:
    return {k: MinMaxNormalizer.from_dict(v) for k, v in d.items()}


def _sources(data_cfg: Any) -> list[tuple[str, float, str]]:
    """[(path, weight, latent_cache_dir)] from ``data.sources`` or the single ``data.path``."""
    srcs = [tuple(s) for s in data_cfg.get("sources", ())]
    if not srcs:
        if not data_cfg.get("path"):
            raise ValueError("config: set data.path (a dataset directory from data_pipelines.generate) or data.sources")
        srcs = [(data_cfg.path, 1.0, data_cfg.get("latent_cache", ""))]
    out = []
    for s in srcs:
        path, weight = str(s[0]), float(s[1]) if len(s) > 1 else 1.0
        cache = str(s[2]) if len(s) > 2 else ""
        out.append((path, weight, cache))
    return out


def dataset_frame_size(data_cfg: Any) -> int | None:
    """Square frame size of the first training source's ``frames`` (from its metadata), or None
    when the config names no dataset or the frames are not square images."""
    try:
        path = _sources(data_cfg)[0][0]
    except ValueError:
        return None
    shape = open_dataset(path, "train").schema.get("frames", {}).get("shape")
    if not shape or len(shape) != 4 or shape[1] != shape[2]:
        return None
    return int(shape[1])


def augment_config(data_cfg: Any) -> AugmentConfig | None:
    a = data_cfg.get("augment", None)
    if a is None or not a.get("enabled", True):
        return None
    names = {f.name for f in dataclasses.fields(AugmentConfig)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in a.items() if k in names}
    for k, n in (("color_jitter", 4), ("blur_sigma", 2)):
        if k in kw and (not isinstance(kw[k], tuple) or len(kw[k]) != n):
            raise ValueError(f"data.augment.{k} must be a tuple of {n} numbers, got {kw[k]!r}")
    return AugmentConfig(**kw)


@dataclasses.dataclass
class Inputs:
    loader: Any  # grain IterDataset (iter() -> checkpointable iterator)
    normalizers: dict[str, MinMaxNormalizer]
    val_sources: list[WindowSource]
    spec: WindowSpec
    local_batch: int


def select_train_episodes(episodes: Any, data_cfg: Any) -> Any:
    """The training episodes: all of them, or DP's seeded subset when ``data.max_train_episodes``
    is set (``downsample_indices`` with ``data.train_subset_seed``, in episode order)."""
    cap = int(data_cfg.get("max_train_episodes", 0) or 0)
    if not cap or len(episodes) <= cap:
        return episodes
    return EpisodeSubset(episodes, downsample_indices(len(episodes), cap, int(data_cfg.get("train_subset_seed", 42))))


def build_inputs(cfg: Any, model_cfg: UVAConfig, *, global_batch: int, seed: int) -> Inputs:
    if getattr(model_cfg, "proprio_dim", 0) > 0 or getattr(model_cfg, "proprio_pred_dim", 0) > 0:
        raise NotImplementedError(
            f"the model reads UMI-style proprioception (model.proprio_dim={model_cfg.proprio_dim}, "
            f"proprio_pred_dim={model_cfg.proprio_pred_dim}), but the window loader does not build 'proprio' / "
            "'proprio_target' (UMI's relative eef-pose processing is not implemented; docs/FIDELITY.md). "
            "Feed such batches through UVA.compute_loss directly, or train with ,stage=1 (video only)"
        )
    spec = WindowSpec.from_configs(cfg.data, model_cfg)
    srcs = _sources(cfg.data)
    first = open_dataset(srcs[0][0], "train")
    dims = cfg.data.get("action_norm_dims", None)
    if dims is not None and not isinstance(dims, (tuple, list)):
        raise ValueError(f"data.action_norm_dims must be None (all dims) or a tuple of dims, got {dims!r}")
    norms = normalizers_from_stats(first.norm_stats, None if dims is None else tuple(dims))
    if "action" not in norms and model_cfg.predict_action:
        raise DataError(
            "dataset has no action statistics but the model predicts actions", source=srcs[0][0], field="actions"
        )
    if getattr(model_cfg, "agent_pos_dim", 0) > 0 and "agent_pos" not in norms:
        raise DataError(
            "dataset has no agent_pos statistics but the model reads agent_pos (it would train on raw "
            "pixel coordinates)",
            source=srcs[0][0],
            field="agent_pos",
        )
    text = None
    if getattr(model_cfg, "text_dim", 0) > 0:
        fn = cfg.data.get("text_features", "")
        if not fn:
            raise DataError(
                f"the model conditions on text (model.text_dim={model_cfg.text_dim}) but data.text_features is "
                "not set: give a .npz / .json of one feature per instruction (the official code uses CLIP "
                "ViT-B/32 text features; see uva_jax/data/text_features.py)",
                source=srcs[0][0],
                field="text_features",
            )
        text = load_text_features(fn, model_cfg.text_dim)
    train_sources, val_sources, weights = [], [], []
    cache_mb = float(cfg.data.get("episode_cache_mb", DEFAULT_CACHE_MB))
    if cache_mb < 0:
        raise ValueError(f"data.episode_cache_mb must be >= 0, got {cache_mb}")
    for path, weight, cache in srcs:
        eps = first if path == srcs[0][0] else open_dataset(path, "train")
        if cache:
            eps = CachedEpisodes(eps, LatentCache(cache), seed=seed)
        eps = select_train_episodes(eps, cfg.data)
        train_sources.append(
            WindowSource(eps, spec, norms, act_dim=model_cfg.act_dim, text_features=text, cache_mb=cache_mb)
        )
        weights.append(weight)
        try:
            val = open_dataset(path, cfg.data.get("val_split", "val"))
            if len(val):
                if cache and cfg.data.get("val_latent_cache", ""):
                    val = CachedEpisodes(val, LatentCache(cfg.data.val_latent_cache), seed=seed)
                val_sources.append(
                    WindowSource(val, spec, norms, act_dim=model_cfg.act_dim, text_features=text, cache_mb=cache_mb)
                )
        except DataError:
            pass
    n_proc = jax.process_count()
    if global_batch % n_proc:
        raise ValueError(f"train.batch_size={global_batch} is not divisible by the {n_proc} processes")
    local = global_batch // n_proc
    lcfg = LoaderConfig(
        batch_size=local,
        seed=seed,
        shuffle=True,
        augment=augment_config(cfg.data),
        shard_index=jax.process_index(),
        shard_count=n_proc,
        act_dim=model_cfg.act_dim,
    )
    loader = make_loader(train_sources, lcfg, weights if len(train_sources) > 1 else None)
    return Inputs(loader, norms, val_sources, spec, local)


def val_batches(sources: list[WindowSource], batch: int, n_batches: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """A fixed set of validation batches (same windows every evaluation)."""
    if not sources:
        return []
    src = sources[0]
    rng = np.random.default_rng(seed)
    n = min(len(src), batch * n_batches)
    idx = rng.choice(len(src), n, replace=False) if n < len(src) else np.arange(len(src))
    out = []
    for i in range(0, n - batch + 1, batch):
        ws = [src[int(j)] for j in idx[i : i + batch]]
        # cached latents come as (variants, T, ...): validation reads the un-augmented variant 0
        ws = [{**w, **{k: w[k][0] for k in ("history_moments", "future_moments") if k in w}} for w in ws]
        out.append({k: np.stack([w[k] for w in ws]) for k in ws[0]})
    return out


def device_batch(batch: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Split a host batch into model inputs and host-only bookkeeping (episode/window indices)."""
    model_in, host = {}, {}
    for k, v in batch.items():
        v = np.asarray(v)
        if k in HOST_ONLY_KEYS or v.dtype.kind in "OUS":
            host[k] = v
        elif v.dtype == np.int64:
            model_in[k] = v.astype(np.int32)
        elif v.dtype == np.float64:
            model_in[k] = v.astype(np.float32)
        else:
            model_in[k] = v
    return model_in, host
