"""The serving policy of the Diffusion Policy baseline (:mod:`uva_jax.models.dp_cnn`).

:class:`DPPolicy` is a :class:`uva_jax.serving.policy.Policy` (same ``infer`` / ``infer_batch`` /
``runner_policy`` / ``warmup`` / ``metadata`` surface, AOT compile per input signature) whose
request carries ``agent_pos`` besides ``pixels``: ``{"pixels": (B, To, H, W, 3) uint8,
"agent_pos": (B, To, 2) env units}`` with To = ``n_obs_steps`` (DP sees the To most recent frames,
consecutive). One jitted program normalises ``agent_pos``, runs the DDPM loop (``fori_loop``),
keeps the chunk from the current step (``action_pred[:, To - 1:]``, ``horizon - To + 1`` actions;
the runner executes its first ``n_action_steps``) and unnormalises it to env units.

``Policy.from_checkpoint`` returns a DPPolicy for a ``model.name = "dp_cnn"`` checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.data.transforms import MinMaxNormalizer
from uva_jax.serving.exported import ObsLayout
from uva_jax.serving.policy import Policy, as_normalizer


def dp_action_program(
    model: Any,
    action_normalizer: MinMaxNormalizer,
    agent_pos_normalizer: MinMaxNormalizer | None,
    *,
    num_steps: int | str | None,
    temperature: float | None,
) -> Callable[[Any, Mapping[str, jax.Array], jax.Array], dict[str, jax.Array]]:
    """``(params, {"history_frames", "agent_pos" (env units)}, key) -> {"actions": env units}``."""
    cfg = model.config
    a_scale = np.asarray(action_normalizer.scale, np.float32)
    a_offset = np.asarray(action_normalizer.offset, np.float32)
    p_scale = p_offset = None
    if agent_pos_normalizer is not None:
        p_scale = np.asarray(agent_pos_normalizer.scale, np.float32)
        p_offset = np.asarray(agent_pos_normalizer.offset, np.float32)

    def program(params: Any, obs: Mapping[str, jax.Array], key: jax.Array) -> dict[str, jax.Array]:
        inp = {"history_frames": obs["history_frames"]}
        if cfg.agent_pos_dim:  # MinMaxNormalizer.normalize, on the device
            inp["agent_pos"] = obs["agent_pos"].astype(jnp.float32) * p_scale + p_offset
        a = model.sample_actions(params, inp, key, num_steps=num_steps, temperature=temperature)
        a = a[:, cfg.action_offset :].astype(jnp.float32)
        return {"actions": ((a - a_offset) / a_scale).astype(jnp.float32)}

    return program


class DPPolicy(Policy):
    """Stateless DP-C policy: ``infer({"pixels", "agent_pos"}, key) -> {"actions" (B, horizon - To + 1,
    act_dim) env units, "timing"}``.

    Args: as :class:`Policy`; ``normalizers`` needs ``"action"`` and (if the model observes it)
    ``"agent_pos"``; ``n_obs_steps`` must be the model's; ``frame_stride`` / ``frame_offset`` must
    be 1 / 0 (DP observes consecutive frames); ``num_steps``: DDPM inference steps (None: the
    config's); ``temperature`` scales the per-step noise (None: 1); ``dtype``: compute dtype.
    """

    def __init__(
        self,
        model: Any,
        params: Any,
        normalizers: Mapping[str, Any],
        *,
        n_obs_steps: int | None = None,
        frame_stride: int = 1,
        frame_offset: int = 0,
        n_action_steps: int | None = None,
        num_steps: int | str | None = None,
        temperature: float | None = None,
        dtype: Any | None = None,
        device: Any | None = None,
    ):
        if dtype is not None and model.config.compute_dtype != jnp.dtype(dtype).name:
            model = type(model)(dataclasses.replace(model.config, compute_dtype=jnp.dtype(dtype).name))
        self.model = model
        cfg = model.config
        to = cfg.n_obs_steps
        if n_obs_steps is not None and int(n_obs_steps) != to:
            raise ValueError(f"n_obs_steps={n_obs_steps} does not match the model's n_obs_steps={to}")
        if int(frame_stride) != 1 or int(frame_offset) != 0:
            raise ValueError(
                f"dp_cnn observes the last {to} consecutive frames: frame_stride must be 1 and frame_offset 0 "
                f"(got {frame_stride}, {frame_offset})"
            )
        for k in ("action",) + (("agent_pos",) if cfg.agent_pos_dim else ()):
            if k not in normalizers:
                raise ValueError(f"normalizers must contain {k!r} (got {sorted(normalizers)})")
        self.normalizers = {k: as_normalizer(v) for k, v in normalizers.items()}
        self.action_normalizer = self.normalizers["action"]
        if np.shape(self.action_normalizer.scale) != (cfg.act_dim,):
            raise ValueError(
                f"action normalizer has {np.shape(self.action_normalizer.scale)} dims, model act_dim is {cfg.act_dim}"
            )
        self.n_obs_steps, self.frame_stride, self.frame_offset = to, 1, 0
        self.chunk = cfg.n_actions - cfg.action_offset
        self.n_action_steps = int(n_action_steps) if n_action_steps is not None else self.chunk
        if self.n_action_steps > self.chunk:
            raise ValueError(f"n_action_steps={self.n_action_steps} exceeds the {self.chunk} actions per chunk")
        self.num_steps = num_steps
        self.temperature = temperature
        extras = (("agent_pos", (to, cfg.agent_pos_dim)),) if cfg.agent_pos_dim else ()
        self.layout = ObsLayout(
            n_obs_steps=to,
            history_indices=tuple(range(to)),
            image_size=int(cfg.image_size),
            channels=int(cfg.in_channels),
            extras=extras,
        )
        self.device = device if device is not None else jax.devices()[0]
        self.params = jax.device_put(params, self.device)
        self.program = dp_action_program(
            self.model,
            self.action_normalizer,
            self.normalizers.get("agent_pos"),
            num_steps=num_steps,
            temperature=temperature,
        )
        self._compiled: dict[Any, Any] = {}
        self._lock = threading.Lock()
        self._calls = 0
        self._base_seed = int.from_bytes(os.urandom(4), "little")

    def runner_policy(self) -> Callable[[Any, Mapping[str, np.ndarray], jax.Array], np.ndarray]:
        """``(params, obs_history, key) -> actions`` for the runner (its ``params`` are ignored)."""
        keys = ("pixels", "agent_pos") if self.model.config.agent_pos_dim else ("pixels",)
        to = self.n_obs_steps

        def policy(_params, obs_history, key):
            return self.infer({k: np.asarray(obs_history[k])[:, -to:] for k in keys}, key=key)["actions"]

        return policy

    @property
    def metadata(self) -> dict[str, Any]:
        cfg = self.model.config
        return {
            "model": "dp_cnn",
            "inputs": self.layout.to_dict(),
            "outputs": {"actions": {"shape": ["B", self.chunk, cfg.act_dim], "dtype": "float32", "units": "env"}},
            "n_obs_steps": self.n_obs_steps,
            "history_indices": list(self.layout.history_indices),
            "frame_stride": 1,
            "frame_offset": 0,
            "n_history": cfg.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "n_actions": self.chunk,
            "horizon": cfg.horizon,
            "action_offset": cfg.action_offset,
            "action_dim": cfg.act_dim,
            "image_size": cfg.image_size,
            "num_steps": str(self.num_steps if self.num_steps is not None else cfg.num_inference_steps),
            "temperature": float(self.temperature if self.temperature is not None else 1.0),
            "compute_dtype": cfg.compute_dtype,
        }
