"""Cross-simulator checks of the MJX PushT port against the reference gym-pusht 0.1.8 (pymunk).

Each episode starts both simulators from the same gym-pusht state and plays the same open-loop,
contact-rich action sequence (approach the T from a random side, then sweep through it), then
compares T poses, coverage and rendered observations step by step. Used by the tests (few
episodes) and by ``benchmarks/pusht_fidelity.py`` (the full distribution).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo


def contact_rich_actions(rng: np.random.Generator, agent: np.ndarray, block: np.ndarray, steps: int) -> np.ndarray:
    """Approach the T's COG from a random side in 1/4 of the steps, then sweep 220 px through it."""
    c, s = np.cos(block[2]), np.sin(block[2])
    cog = block[:2] + np.array([[c, -s], [s, c]]) @ geo.T_COG_LOCAL
    ang = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(ang), np.sin(ang)])
    start, end = cog + 120 * d, cog - 100 * d
    n1 = max(steps // 4, 1)
    return np.concatenate([np.linspace(agent, start, n1), np.linspace(start, end, steps - n1)])


def run_crosscheck(
    n_episodes: int = 30,
    steps: int = 60,
    seed0: int = 0,
    check_steps: tuple[int, ...] = (10, 30, 60),
    dynamics: str | None = None,
) -> dict[str, Any]:
    """Pose errors (px, deg) at ``check_steps``, coverage errors, and image differences at the end.
    ``dynamics``: the MJX env's (``PushTConfig.dynamics``; None: its default)."""
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    from uva_jax.envs.pusht import PushTConfig, PushTEnv

    ref = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array")
    rng = np.random.default_rng(1234)
    inits, acts, ref_poses, ref_cov, ref_img = [], [], [], [], []
    for ep in range(n_episodes):
        obs, _ = ref.reset(seed=seed0 + ep)
        u = ref.unwrapped
        block = np.array([*u.block.position, u.block.angle])
        agent = np.array(u.agent.position)
        state5 = np.array([*agent, *block[:2], block[2]])
        a = contact_rich_actions(rng, agent, block, steps)
        poses, covs = [], []
        for t in range(steps):
            obs, _, _, _, info = ref.step(a[t])
            poses.append([*u.block.position, u.block.angle])
            covs.append(info["coverage"])
        # state5 with the *origin* as position: feed as a non-legacy start (angle about the origin)
        inits.append(state5)
        acts.append(a)
        ref_poses.append(poses)
        ref_cov.append(covs)
        ref_img.append(obs["pixels"])
    ref_poses, ref_cov = np.array(ref_poses), np.array(ref_cov)

    env = PushTEnv(PushTConfig(pixels=True) if dynamics is None else PushTConfig(pixels=True, dynamics=dynamics))
    start = jnp.asarray(np.stack(inits), jnp.float32)

    def reset(s5):
        # the reference block already sits at its origin: undo the legacy COG rotation
        pos = s5[2:4] - (geo.legacy_origin(jnp.zeros(2), s5[4]))
        return env.reset_to_state(s5.at[2:4].set(pos))

    st = jax.jit(jax.vmap(reset))(start)
    step = jax.jit(jax.vmap(env.step))
    A = jnp.asarray(np.stack(acts), jnp.float32)
    poses, covs = [], []
    for t in range(steps):
        st = step(st, A[:, t])
        poses.append(np.asarray(jax.vmap(env.block_pose)(st)))
        covs.append(np.asarray(st.info["coverage"]))
    ours = np.stack(poses, 1)
    cov = np.stack(covs, 1)
    img = np.asarray(st.obs["pixels"]).astype(np.float32)
    out: dict[str, Any] = {"n_episodes": n_episodes, "steps": steps}
    for k in check_steps:
        k = min(k, steps)
        e = np.linalg.norm(ours[:, k - 1, :2] - ref_poses[:, k - 1, :2], axis=-1)
        ae = np.degrees(np.abs((ours[:, k - 1, 2] - ref_poses[:, k - 1, 2] + np.pi) % (2 * np.pi) - np.pi))
        out[f"pos_err_px@{k}"] = e
        out[f"ang_err_deg@{k}"] = ae
    out["displacement_px"] = np.linalg.norm(ref_poses[:, -1, :2] - start[:, 2:4], axis=-1)
    out["coverage_abs_err"] = np.abs(cov - ref_cov)
    out["image_mean_abs_diff"] = np.abs(img - np.stack(ref_img).astype(np.float32)).mean(axis=(1, 2, 3))
    return out


def summarize(res: dict[str, Any]) -> dict[str, float]:
    s: dict[str, float] = {}
    for k, v in res.items():
        if isinstance(v, np.ndarray):
            s[f"{k} median"] = float(np.median(v))
            s[f"{k} p90"] = float(np.percentile(v, 90))
            s[f"{k} max"] = float(np.max(v))
    return s
