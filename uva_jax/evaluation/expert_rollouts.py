"""Vectorised expert rollouts in the MJX envs (one jitted ``lax.scan`` over the episode), the
open-loop replay of their actions in gym-pusht, and helpers shared by tests, benchmarks and the
dataset generator.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs import pusht_physics as phys
from uva_jax.envs.experts import ExpertParams, pusht_expert_act, pusht_expert_init
from uva_jax.envs.pusht import PushTConfig, PushTEnv


@dataclasses.dataclass
class Rollouts:
    actions: np.ndarray  # (N, T, 2) commanded targets (px)
    success: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,) env steps until first success (T if none)
    max_coverage: np.ndarray  # (N,)
    init_states: np.ndarray  # (N, 5) benchmark states
    goals: np.ndarray  # (N, 3)
    pixels: np.ndarray | None = None  # (N, T + 1, 96, 96, 3) uint8 when rendered
    agent_pos: np.ndarray | None = None  # (N, T + 1, 2)
    block_pose: np.ndarray | None = None  # (N, T + 1, 3)


@functools.lru_cache(maxsize=8)
def _rollout_fn(pixels: bool, steps: int, params: ExpertParams, dynamics: str = phys.DEFAULT_DYNAMICS):
    env = PushTEnv(PushTConfig(pixels=pixels, dynamics=dynamics))

    def run(init_states, goals, key):
        n = init_states.shape[0]
        st = jax.vmap(env.reset_to_state)(init_states, goals)
        es = pusht_expert_init((n,))

        def body(carry, k):
            st, es = carry
            block = jax.vmap(env.block_pose)(st)
            es2, act = jax.vmap(functools.partial(pusht_expert_act, params=params))(
                jax.random.split(k, n), es, st.obs["agent_pos"], block, st.obs["goal_pose"]
            )
            nxt = jax.vmap(env.step)(st, act)
            done = st.done > 0  # frozen after success, like the benchmark
            keep = lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
            nxt = jax.tree_util.tree_map(keep, nxt, st)
            rec = {"action": act, "success": nxt.info["success"], "coverage": nxt.info["coverage"]}
            rec["agent_pos"] = nxt.obs["agent_pos"]
            rec["block_pose"] = jax.vmap(env.block_pose)(nxt)
            if pixels:
                rec["pixels"] = nxt.obs["pixels"]
            return (nxt, es2), rec

        (st_f, _), rec = jax.lax.scan(body, (st, es), jax.random.split(key, steps))
        first = {"agent_pos": st.obs["agent_pos"], "block_pose": jax.vmap(env.block_pose)(st)}
        if pixels:
            first["pixels"] = st.obs["pixels"]
        return rec, first

    return jax.jit(run)


def expert_rollouts(
    init_states: np.ndarray,
    key: jax.Array,
    goals: np.ndarray | None = None,
    *,
    steps: int = geo.MAX_EPISODE_STEPS,
    pixels: bool = False,
    params: ExpertParams | None = None,
    dynamics: str = phys.DEFAULT_DYNAMICS,
) -> Rollouts:
    params = params or ExpertParams()
    n = len(init_states)
    goals = np.tile(geo.GOAL_POSE, (n, 1)) if goals is None else np.asarray(goals, np.float32)
    rec, first = _rollout_fn(pixels, steps, params, dynamics)(
        jnp.asarray(init_states, jnp.float32), jnp.asarray(goals, jnp.float32), key
    )
    rec = jax.tree_util.tree_map(lambda x: np.swapaxes(np.asarray(x), 0, 1), rec)
    success = rec["success"].any(1)
    steps_to = np.where(success, rec["success"].argmax(1) + 1, steps)
    cat = lambda k: np.concatenate([np.asarray(first[k])[:, None], rec[k]], 1)  # noqa: E731
    return Rollouts(
        actions=rec["action"],
        success=success,
        steps=steps_to,
        max_coverage=rec["coverage"].max(1),
        init_states=np.asarray(init_states),
        goals=goals,
        pixels=cat("pixels") if pixels else None,
        agent_pos=cat("agent_pos"),
        block_pose=cat("block_pose"),
    )


def replay_in_gym_pusht(
    init_states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, goals: np.ndarray | None = None
) -> dict[str, Any]:
    """Replay recorded actions open-loop in gym-pusht from the same states; success if coverage
    exceeds 0.95 at any step within the recorded length (plus the rest of the 300-step budget
    holding the last action)."""
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    success, max_cov = [], []
    for i in range(len(init_states)):
        env.reset(options={"reset_to_state": np.asarray(init_states[i], np.float64)})
        if goals is not None:
            env.unwrapped.goal_pose = np.asarray(goals[i], np.float64)
        ok, best = False, 0.0
        for t in range(geo.MAX_EPISODE_STEPS):
            a = actions[i, min(t, int(lengths[i]) - 1)]
            _, _, term, _, info = env.step(np.asarray(a, np.float64))
            best = max(best, float(info["coverage"]))
            if term:
                ok = True
                break
        success.append(ok)
        max_cov.append(best)
    return {"success": np.array(success), "max_coverage": np.array(max_cov)}
