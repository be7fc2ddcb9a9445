"""Training windows with the official sampler's semantics (Diffusion Policy ``SequenceSampler``).

A window of ``horizon`` steps starts at ``s`` in ``[-pad_before, L - horizon + pad_after]``; steps
outside the episode repeat the edge frame / action. From a window the model takes frames at
``frame_offset + k * frame_stride`` (the first ``n_history`` are history, the next ``n_future``
future) and ``n_actions`` actions starting at the last history frame (``shift_action=True``,
PushT/LIBERO: window steps 15..30) or just after it (``shift_action=False``, UMI).
With the official numbers: horizon 32, pad 1 / 7, frames {3,7,11,15 | 19,23,27,31}.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    horizon: int = 32
    pad_before: int = 1
    pad_after: int = 7
    frame_stride: int = 4
    frame_offset: int = 3
    n_history: int = 4
    n_future: int = 4
    n_actions: int = 16
    shift_action: bool = True
    action_offset: int | None = None  # window step of the first action; None: from the frames (shift_action)

    def __post_init__(self) -> None:
        if self.action_offset is not None and self.action_offset < 0:
            raise ValueError(f"WindowSpec: action_offset must be >= 0, got {self.action_offset}")
        last = self.frame_offset + (self.n_history + self.n_future - 1) * self.frame_stride
        if last >= self.horizon:
            raise ValueError(
                f"WindowSpec: frame index {last} does not fit horizon {self.horizon} "
                f"(offset {self.frame_offset}, stride {self.frame_stride}, {self.n_history}+{self.n_future} frames)"
            )
        if self.action_start + self.n_actions > self.horizon:
            last_action = self.action_start + self.n_actions - 1
            raise ValueError(f"WindowSpec: actions {self.action_start}..{last_action} exceed horizon {self.horizon}")

    @property
    def frame_indices(self) -> np.ndarray:
        return self.frame_offset + self.frame_stride * np.arange(self.n_history + self.n_future)

    @property
    def history_indices(self) -> np.ndarray:
        return self.frame_indices[: self.n_history]

    @property
    def future_indices(self) -> np.ndarray:
        return self.frame_indices[self.n_history :]

    @property
    def action_start(self) -> int:
        if self.action_offset is not None:
            return int(self.action_offset)
        last_hist = self.frame_offset + (self.n_history - 1) * self.frame_stride
        return last_hist if self.shift_action else last_hist + 1

    @property
    def action_indices(self) -> np.ndarray:
        return self.action_start + np.arange(self.n_actions)

    @classmethod
    def from_configs(cls, data: Mapping[str, Any], model: Any) -> WindowSpec:
        """From a config's ``data`` section and a :class:`uva_jax.config.UVAConfig`."""
        return cls(
            horizon=int(data["horizon"]),
            pad_before=int(data["pad_before"]),
            pad_after=int(data["pad_after"]),
            frame_stride=int(data["frame_stride"]),
            frame_offset=int(data["frame_offset"]),
            n_history=model.n_history,
            n_future=model.n_future,
            n_actions=model.n_actions,
            shift_action=bool(data["shift_action"]),
            action_offset=None if data.get("action_offset") is None else int(data["action_offset"]),
        )


def window_starts(lengths: Sequence[int], spec: WindowSpec) -> np.ndarray:
    """All (episode, start) pairs, (M, 2) int64, in episode order (``create_indices``)."""
    out = []
    for e, n in enumerate(lengths):
        lo, hi = -spec.pad_before, int(n) - spec.horizon + spec.pad_after
        if hi < lo:
            continue  # episode shorter than the padded horizon allows
        starts = np.arange(lo, hi + 1)
        out.append(np.stack([np.full_like(starts, e), starts], -1))
    if not out:
        return np.zeros((0, 2), np.int64)
    return np.concatenate(out).astype(np.int64)


def window_time_index(length: int, start: int, offsets: np.ndarray) -> np.ndarray:
    """Episode step for each window offset, with edge repetition outside [0, length)."""
    return np.clip(start + offsets, 0, length - 1)


def extract_window(episode: Mapping[str, Any], start: int, spec: WindowSpec) -> dict[str, Any]:
    """The model inputs of one window: history/future frames, actions (if any), agent_pos."""
    n = int(episode["length"]) if "length" in episode else len(episode["frames"])
    fi = window_time_index(n, start, spec.frame_indices)
    out: dict[str, Any] = {}
    if "moments" in episode:  # latent cache: (variants, T, h, w, 2z); the loader picks a variant
        out["history_moments"] = np.asarray(episode["moments"][:, fi[: spec.n_history]])
        out["future_moments"] = np.asarray(episode["moments"][:, fi[spec.n_history :]])
    else:
        out["history_frames"] = episode["frames"][fi[: spec.n_history]]
        if spec.n_future:  # history-only models (Diffusion Policy) have no future frames
            out["future_frames"] = episode["frames"][fi[spec.n_history :]]
    if episode.get("actions") is not None:
        out["actions"] = episode["actions"][window_time_index(n, start, spec.action_indices)]
        out["has_actions"] = np.bool_(True)
    else:
        out["has_actions"] = np.bool_(False)
    if episode.get("agent_pos") is not None:
        out["agent_pos"] = episode["agent_pos"][fi[: spec.n_history]]
    return out


def history_indices(n_obs_steps: int, n_history: int, frame_stride: int, frame_offset: int) -> np.ndarray:
    idx = frame_offset + frame_stride * np.arange(n_history)
    if idx[-1] >= n_obs_steps:
        raise ValueError(
            f"history frames {idx.tolist()} do not fit in n_obs_steps={n_obs_steps} "
            f"(frame_offset {frame_offset}, frame_stride {frame_stride})"
        )
    return idx


def window_from_config(experiment_cfg: Mapping[str, Any]) -> dict[str, int]:
    """``n_obs_steps`` / ``frame_stride`` / ``frame_offset`` / ``n_action_steps`` from an experiment
    config (JSON dict or ConfigDict) with a ``data`` section; {} when it has none."""
    data = experiment_cfg.get("data", None) if experiment_cfg else None
    if not data:
        return {}
    keys = ("n_obs_steps", "frame_stride", "frame_offset", "n_action_steps")
    return {k: int(data[k]) for k in keys if k in data}
