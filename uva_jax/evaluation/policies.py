"""Policies for the runner built from trained models, and the rollout evaluator the trainer calls.

:func:`uva_policy` wraps ``UVA.sample_actions``: it picks the model's history frames out of the
runner's observation history (the data config's ``frame_offset + k * frame_stride``, e.g. {3, 7,
11, 15} of 16 for PushT, as the official ``process_data(eval=True)``), samples normalised actions in
one jitted call and unnormalises them to env units. :func:`dp_policy` does the same for the
Diffusion Policy baseline (``models.dp_cnn``: the last ``n_obs_steps`` frames + normalised
``agent_pos``; the chunk from the current step, ``action_pred[:, To - 1:]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from uva_jax.data.windows import history_indices
from uva_jax.evaluation.runner import Policy, RunnerConfig, evaluate


def uva_policy(
    model: Any,
    action_normalizer: Any,
    *,
    n_obs_steps: int,
    frame_stride: int,
    frame_offset: int,
    num_steps: int | str | None = None,
    agent_pos_normalizer: Any | None = None,
) -> Policy:
    """``(params, obs_history, key) -> actions (N, n_actions, 2)`` in env units (a model with
    ``agent_pos_dim`` also reads ``obs_history["agent_pos"]`` at its history frames, normalised here)."""
    cfg = model.config
    if cfg.agent_pos_dim and agent_pos_normalizer is None:
        raise ValueError("uva_policy: the model observes agent_pos but no 'agent_pos' normalizer was given")
    idx = history_indices(n_obs_steps, cfg.n_history, frame_stride, frame_offset)
    sample = jax.jit(lambda p, o, k: model.sample_actions(p, o, k, num_steps=num_steps))

    def policy(params, obs_history, key):
        obs = {"history_frames": np.asarray(obs_history["pixels"])[:, idx]}
        if cfg.agent_pos_dim:
            obs["agent_pos"] = agent_pos_normalizer.normalize(np.asarray(obs_history["agent_pos"])[:, idx])
        a = np.asarray(sample(params, obs, key))
        return action_normalizer.unnormalize(a)

    return policy


def dp_policy(
    model: Any,
    action_normalizer: Any,
    agent_pos_normalizer: Any | None = None,
    *,
    num_steps: int | str | None = None,
) -> Policy:
    """Diffusion Policy (``models.dp_cnn``): the last ``n_obs_steps`` frames and ``agent_pos``
    (normalised here) -> ``(N, horizon - n_obs_steps + 1, 2)`` env-unit actions, DP's
    ``action_pred[:, To - 1:]`` (the runner executes the first ``n_action_steps`` of them)."""
    cfg = model.config
    if cfg.agent_pos_dim and agent_pos_normalizer is None:
        raise ValueError("dp_policy: the model observes agent_pos but no 'agent_pos' normalizer was given")
    sample = jax.jit(lambda p, o, k: model.sample_actions(p, o, k, num_steps=num_steps))
    to = cfg.n_obs_steps

    def policy(params, obs_history, key):
        obs = {"history_frames": np.asarray(obs_history["pixels"])[:, -to:]}
        if cfg.agent_pos_dim:
            obs["agent_pos"] = agent_pos_normalizer.normalize(np.asarray(obs_history["agent_pos"])[:, -to:])
        a = np.asarray(sample(params, obs, key))[:, cfg.action_offset :]
        return action_normalizer.unnormalize(a)

    return policy


def rollout_evaluator(
    model: Any,
    data_cfg: Mapping[str, Any],
    *,
    task: str = "pusht",
    episodes: int = 16,
    max_steps: int = 300,
    num_steps: int | str | None = None,
    out_dir: str | None = None,
    seed_start: int = 100000,
):
    """A trainer evaluator: MJX rollouts on ``episodes`` fixed seeds (Diffusion Policy's legacy
    sampler from ``seed_start``) -> ``{"mean_score", "success_rate"}``."""
    from uva_jax.envs import samplers
    from uva_jax.envs.pusht import make_pusht
    from uva_jax.evaluation.backends import MJXBackend

    seeds = list(range(seed_start, seed_start + episodes))
    init = samplers.states_for_seeds(seeds)
    goals = None
    if task == "pusht_m":
        goals = samplers.goals_for_episodes(seed_start, episodes)
    is_dp = getattr(model.config, "name", "uva") == "dp_cnn"
    chunk = model.config.n_actions - (model.config.action_offset if is_dp else 0)
    if int(data_cfg["n_action_steps"]) > chunk:
        raise ValueError(
            f"data.n_action_steps={data_cfg['n_action_steps']} exceeds the model's {chunk} actions per chunk"
        )
    backend = MJXBackend(make_pusht(task))
    rc = RunnerConfig(
        n_obs_steps=int(data_cfg["n_obs_steps"]),
        n_action_steps=int(data_cfg["n_action_steps"]),
        max_steps=max_steps,
        n_video=2 if out_dir else 0,
        progress=False,
    )

    cache: dict[int, Any] = {}  # one jitted policy per normalizer set: compiled once, not per evaluation

    def run(step: int, params: Any, normalizers: Mapping[str, Any]) -> dict[str, float]:
        if id(normalizers) in cache:
            pol = cache[id(normalizers)][1]
        elif is_dp:
            pol = dp_policy(model, normalizers["action"], normalizers.get("agent_pos"), num_steps=num_steps)
        else:
            pol = uva_policy(
                model,
                normalizers["action"],
                n_obs_steps=rc.n_obs_steps,
                frame_stride=int(data_cfg["frame_stride"]),
                frame_offset=int(data_cfg["frame_offset"]),
                num_steps=num_steps,
                agent_pos_normalizer=normalizers.get("agent_pos"),
            )
        cache[id(normalizers)] = (normalizers, pol)  # the normalizers kept alive: their id stays theirs
        res = evaluate(backend, pol, params, init, jax.random.key(step), seeds=seeds, goals=goals, config=rc)
        if out_dir:
            res.write(f"{out_dir}/step_{step:08d}")
        s = res.summary()
        return {"mean_score": s["mean_score"], "success_rate": s["success_rate"]}

    return run
