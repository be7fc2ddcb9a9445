"""Shared pieces of the offline evaluations (``uva-eval inverse`` / ``uva-eval video``).

* :func:`load_checkpoint`: a training checkpoint -> model, EMA params, action normaliser and the
  window layout of its data config (as :meth:`uva_jax.serving.policy.Policy.from_checkpoint`);
* :func:`heldout_windows`: windows of a dataset split cut exactly as training cuts them
  (:mod:`uva_jax.data.windows`: horizon, edge padding, frame stride/offset, action shift), in raw
  env units (actions are *not* normalised here);
* :func:`mean_interval`: mean and bootstrap interval of per-item values (per window / per clip).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from uva_jax.data.windows import WindowSpec, extract_window, window_starts


@dataclasses.dataclass
class Loaded:
    model: Any  # UVA
    params: Any
    action_normalizer: Any  # MinMaxNormalizer or None
    spec: WindowSpec
    data_cfg: dict[str, Any]
    meta: dict[str, Any]


def read_model(path: str | os.PathLike) -> tuple[dict[str, Any], Any, Any]:
    """``(meta, UVA model, EMA params)`` of a checkpoint (a ``checkpoints/`` dir -> newest
    readable step, or a step dir)."""
    from uva_jax.config import uva_config_from_dict
    from uva_jax.models.uva import UVA
    from uva_jax.utils import checkpoints

    path = os.path.abspath(os.fspath(path))  # orbax wants absolute paths
    meta = checkpoints.read_meta(path)
    if "model" not in meta:
        raise ValueError(f"checkpoint {path}: meta has no 'model' (keys: {sorted(meta)})")
    model = UVA(uva_config_from_dict(meta["model"]))
    return meta, model, checkpoints.restore_params(path, target=model.abstract_params())


def load_checkpoint(path: str | os.PathLike) -> Loaded:
    """Model, EMA params, action normaliser and :class:`WindowSpec` of a checkpoint (a
    ``checkpoints/`` dir -> newest readable step, or a step dir)."""
    from uva_jax.data.transforms import as_normalizer

    meta, model, params = read_model(path)
    data_cfg = dict((meta.get("config") or {}).get("data") or {})
    needed = ("horizon", "pad_before", "pad_after", "frame_stride", "frame_offset", "shift_action")
    missing = [k for k in needed if k not in data_cfg]
    if missing:
        raise ValueError(f"checkpoint {path}: meta config has no data.{missing[0]} (needed to cut windows)")
    spec = WindowSpec.from_configs(data_cfg, model.config)
    norm = (meta.get("normalizers") or {}).get("action")
    return Loaded(model, params, as_normalizer(norm) if norm is not None else None, spec, data_cfg, meta)


def with_video_x0_clip(ld: Loaded, x0_clip: float) -> Loaded:
    """The same checkpoint with ``video_head.x0_clip`` replaced (a sampling setting, no params)."""
    cfg = ld.model.config  # replace() re-runs the config's validation
    cfg = dataclasses.replace(cfg, video_head=dataclasses.replace(cfg.video_head, x0_clip=x0_clip))
    return dataclasses.replace(ld, model=type(ld.model)(cfg))


def history_obs(ld: Loaded, w: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The model's observation of stacked windows: ``history_frames``, plus ``agent_pos`` normalised
    with the checkpoint's normalizer when the model reads it (``model.agent_pos_dim``)."""
    from uva_jax.data.transforms import as_normalizer

    obs = {"history_frames": w["history_frames"]}
    cfg = ld.model.config
    if getattr(cfg, "agent_pos_dim", 0):
        norm = (ld.meta.get("normalizers") or {}).get("agent_pos")
        if norm is None or "agent_pos" not in w:
            raise ValueError(
                "the model reads agent_pos: the checkpoint needs an 'agent_pos' normalizer and the dataset an "
                f"agent_pos field (normalizer: {norm is not None}, windows: {'agent_pos' in w})"
            )
        obs["agent_pos"] = as_normalizer(norm).normalize(np.asarray(w["agent_pos"], np.float32)).astype(np.float32)
    return obs


def resolve_split(ld: Loaded, data: str | None, split: str | None) -> tuple[str, str]:
    """The dataset and split to evaluate on: as given, else the checkpoint config's."""
    data = data or ld.data_cfg.get("path")
    if not data:
        raise ValueError("no dataset: pass --data (the checkpoint's config has no data.path)")
    return data, split or ld.data_cfg.get("val_split", "val")


def check_plain_inputs(cfg: Any) -> None:
    """These evaluations feed frames only (no text / proprio / history actions)."""
    extra = [n for n in ("text_dim", "proprio_dim") if getattr(cfg, n, 0)]
    if getattr(cfg, "use_history_action", False):
        extra.append("use_history_action")
    if extra:
        raise NotImplementedError(f"offline evaluation feeds frames only; the model config uses {extra}")


def split_windows(path: str | os.PathLike, split: str, spec: WindowSpec) -> tuple[list[dict], np.ndarray, dict]:
    """All episodes of a split (decoded, in memory), their window index (M, 2) = (episode, start)
    and the dataset metadata."""
    from uva_jax.data.storage import open_dataset

    src = open_dataset(path, split)
    episodes = [src[i] for i in range(len(src))]
    lengths = [int(e["length"]) if "length" in e else len(e["frames"]) for e in episodes]
    return episodes, window_starts(lengths, spec), {"metadata": src.metadata, "norm_stats": src.norm_stats}


def stack_windows(episodes: list[Mapping[str, Any]], index: np.ndarray, spec: WindowSpec) -> dict[str, np.ndarray]:
    """Windows ``index`` (K, 2) stacked: history/future frames (uint8), actions (env units),
    agent_pos of the history frames (if the dataset has it), episode index and start."""
    ws = [extract_window(episodes[int(e)], int(s), spec) for e, s in index]
    out = {k: np.stack([w[k] for w in ws]) for k in ("history_frames", "future_frames")}
    if all("actions" in w for w in ws):
        out["actions"] = np.stack([w["actions"] for w in ws]).astype(np.float32)
    if all("agent_pos" in w for w in ws):
        out["agent_pos"] = np.stack([w["agent_pos"] for w in ws]).astype(np.float32)
    out["episode_index"] = np.asarray(index[:, 0], np.int64)
    out["window_start"] = np.asarray(index[:, 1], np.int64)
    return out


def choose(n_total: int, n: int | None, seed: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """``n`` distinct indices of ``range(n_total)`` (all if ``n`` is None or too large), drawn
    with ``seed``, sorted; ``exclude`` removes indices first."""
    pool = np.arange(n_total)
    if exclude is not None and len(exclude):
        pool = np.setdiff1d(pool, exclude)
    if n is None or n >= len(pool):
        return pool
    return np.sort(np.random.default_rng(seed).choice(pool, int(n), replace=False))


def heldout_windows(
    path: str | os.PathLike, split: str, spec: WindowSpec, n: int | None, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``n`` random windows of ``split`` (all if None) as :func:`stack_windows`, plus info
    (window count of the split, episodes, dataset metadata, the episodes and index for reuse)."""
    episodes, index, ds = split_windows(path, split, spec)
    if not len(index):
        raise ValueError(f"{path} split {split!r}: no windows (episodes too short for horizon {spec.horizon}?)")
    pick = choose(len(index), n, seed)
    info = {
        "split_windows": int(len(index)),
        "split_episodes": len(episodes),
        "picked": pick,
        "episodes": episodes,
        "index": index,
        **ds,
    }
    return stack_windows(episodes, index[pick], spec), info


def mean_interval(
    values: Any, *, n_boot: int = 1000, seed: int = 0, confidence: float = 0.95
) -> tuple[float, tuple[float, float]]:
    """Mean of per-item values and its percentile bootstrap interval (items resampled with
    replacement). One item gives a degenerate interval (the value itself)."""
    v = np.asarray(values, np.float64).reshape(-1)
    if not len(v):
        raise ValueError("no values")
    m = float(v.mean())
    if len(v) < 2:
        return m, (m, m)
    rng = np.random.default_rng(seed)
    reps = v[rng.integers(0, len(v), (n_boot, len(v)))].mean(1)
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(reps, [a, 1.0 - a])
    return m, (float(lo), float(hi))


def batched(fn: Any, arrays: tuple[np.ndarray, ...], batch: int, key: Any, *, desc: str, progress: bool) -> np.ndarray:
    """``fn(*chunks, key_i)`` over the leading axis in chunks of ``batch`` (the last one padded by
    repeating its last row, so one compile), ``key_i = fold_in(key, i)``; outputs concatenated."""
    import jax
    from tqdm.auto import tqdm

    n = len(arrays[0])
    outs = []
    for i, lo in enumerate(tqdm(range(0, n, batch), desc=desc, unit="batch", disable=not progress)):
        chunk = [a[lo : lo + batch] for a in arrays]
        k = len(chunk[0])
        if k < batch:
            chunk = [np.concatenate([c, np.repeat(c[-1:], batch - k, 0)]) for c in chunk]
        out = fn(*chunk, jax.random.fold_in(key, i))
        outs.append(np.asarray(out)[:k])
    return np.concatenate(outs)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    import json

    def default(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, np.generic):
            return x.item()
        return str(x)

    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2, default=default)
