"""gymnasium adapters for the MJX PushT env (optional dependency: ``pip install uva_jax[gym]``).

``PushTVectorEnv(n)`` is a ``gymnasium.vector.VectorEnv`` whose envs step together in one jitted
call. Seeding follows gym-pusht 0.1.8: ``reset(seed=s)`` draws the same initial state as
``gym.make("gym_pusht/PushT-v0").reset(seed=s)``, and unseeded resets continue each env's
stream. Observations are gym-pusht's ``pixels_agent_pos`` dict (uint8 pixels, agent_pos).
Autoreset follows gymnasium's default next-step mode.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.pusht import PushTConfig, PushTEnv


def _sample(rng: np.random.Generator) -> np.ndarray:
    return np.array(
        [rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400), rng.integers(100, 400),
         rng.uniform(-np.pi, np.pi)],
        np.float64,
    )  # fmt: skip


class PushTVectorEnv(VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_fps": geo.CONTROL_HZ}

    def __init__(self, num_envs: int, config: PushTConfig | None = None, max_episode_steps: int = 300):
        self.num_envs = num_envs
        self.env = PushTEnv(config or PushTConfig())
        self.max_episode_steps = max_episode_steps
        self.single_action_space = spaces.Box(0.0, float(geo.WORLD_SIZE), (2,), np.float32)
        self.single_observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (96, 96, 3), np.uint8),
                "agent_pos": spaces.Box(0.0, float(geo.WORLD_SIZE), (2,), np.float32),
            }
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self._reset_fn = jax.jit(jax.vmap(self.env.reset_to_state))
        self._step_fn = jax.jit(jax.vmap(self.env.step))
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]
        self._state = None
        self._t = np.zeros(num_envs, np.int32)
        self._needs_reset = np.zeros(num_envs, bool)
        self.goal = np.tile(geo.GOAL_POSE, (num_envs, 1))

    def _obs(self, state) -> dict[str, np.ndarray]:
        return {"pixels": np.asarray(state.obs["pixels"]), "agent_pos": np.asarray(state.obs["agent_pos"])}

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed)
            self._rngs = [np.random.Generator(np.random.PCG64(np.random.SeedSequence(s))) for s in seeds]
        states = np.stack([_sample(r) for r in self._rngs])
        if options and options.get("reset_to_state") is not None:
            states = np.broadcast_to(np.asarray(options["reset_to_state"], np.float64), states.shape).copy()
        self._state = self._reset_fn(jnp.asarray(states, jnp.float32), jnp.asarray(self.goal, jnp.float32))
        self._t[:] = 0
        self._needs_reset[:] = False
        return self._obs(self._state), {"coverage": np.asarray(self._state.info["coverage"])}

    def step(self, actions):
        state = self._step_fn(self._state, jnp.asarray(actions, jnp.float32))
        self._t += 1
        if self._needs_reset.any():  # next-step autoreset of envs that finished on the previous step
            fresh = self._reset_fn(
                jnp.asarray(np.stack([_sample(r) for r in self._rngs]), jnp.float32),
                jnp.asarray(self.goal, jnp.float32),
            )
            m = jnp.asarray(self._needs_reset)
            pick = lambda a, b: jnp.where(m.reshape(m.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            state = jax.tree_util.tree_map(pick, fresh, state)
            self._t[self._needs_reset] = 0
        terminated = np.asarray(state.done) > 0
        truncated = (self._t >= self.max_episode_steps) & ~terminated
        reward = np.where(self._needs_reset, 0.0, np.asarray(state.reward))
        terminated &= ~self._needs_reset
        truncated &= ~self._needs_reset
        self._needs_reset = terminated | truncated
        self._state = state
        info = {"coverage": np.asarray(state.info["coverage"]), "is_success": terminated.copy()}
        return self._obs(state), reward.astype(np.float64), terminated, truncated, info
