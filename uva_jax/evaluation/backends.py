"""Batched environment backends the evaluation runner drives.

A backend holds N episodes and exposes two calls:
``reset(init_states (N, 5), goals (N, 3) | None) -> obs`` and
``step_chunk(actions (N, k, 2)) -> (obs_seq, reward (N, k), done (N, k), coverage (N, k))``, where
``obs`` is a dict of numpy arrays with a leading N (``obs_seq``: leading N, k). An episode that is
done (success) is frozen, as Diffusion Policy's ``MultiStepWrapper`` stops stepping it.

- :class:`MJXBackend`: our vectorised MJX env; a chunk is one jitted ``lax.scan``, sharded over the
  local devices along N when N divides evenly.
- :class:`GymPushTBackend`: the reference gym-pusht 0.1.8 envs (pymunk, CPU), for cross-simulator
  checks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo

Obs = dict[str, np.ndarray]


# XLA command buffers (CUDA graphs) that take in while loops and conditionals: the chunk's step and
# sub-step loops then run on the GPU without the host reading each iteration's predicate, so
# dispatching a chunk does not wait for it (the pipelined runner's host keeps ahead of the device)
GRAPH_LOOP_OPTIONS = {
    "xla_gpu_enable_command_buffer": "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL",
    "xla_gpu_graph_min_graph_size": 1,
}


class MJXBackend:
    """``graph_loops``: on a GPU, compile the chunk with :data:`GRAPH_LOOP_OPTIONS` (else its loops
    are driven from the host: the dispatching thread waits until the chunk's last iteration).
    ``step_unroll``: env steps per iteration of the chunk's loop (``True``: no loop); the same
    operations (float rounding may differ where XLA fuses across steps). With
    ``PushTConfig.substep_unroll`` it sets how many loop iterations a chunk has."""

    def __init__(self, env: Any, shard: bool = True, graph_loops: bool = False, step_unroll: int | bool = 1):
        self.env = env
        self.step_unroll = step_unroll
        self._reset = jax.jit(jax.vmap(env.reset_to_state))
        self.graph_loops = bool(graph_loops) and jax.default_backend() == "gpu"
        self._chunk = jax.jit(self._chunk_fn, compiler_options=GRAPH_LOOP_OPTIONS if self.graph_loops else None)
        self.state = None
        self.shard = shard

    def _chunk_fn(self, state, actions):
        def one(st, a):
            nxt = jax.vmap(self.env.step)(st, a)
            done = st.done > 0
            keep = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), old, new)  # noqa: E731
            nxt = jax.tree_util.tree_map(keep, nxt, st)
            return nxt, (nxt.obs, nxt.reward, nxt.done, nxt.info["coverage"])

        state, (obs, rew, done, cov) = jax.lax.scan(one, state, jnp.swapaxes(actions, 0, 1), unroll=self.step_unroll)
        sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
        return state, jax.tree_util.tree_map(sw, obs), sw(rew), sw(done), sw(cov)

    def _place(self, x):
        devs = jax.local_devices()
        if not self.shard or len(devs) == 1 or x.shape[0] % len(devs):
            return jnp.asarray(x)
        mesh = jax.make_mesh((len(devs),), ("env",), axis_types=(jax.sharding.AxisType.Auto,), devices=devs)
        spec = jax.sharding.PartitionSpec("env", *([None] * (x.ndim - 1)))
        return jax.device_put(x, jax.sharding.NamedSharding(mesh, spec))

    def reset(self, init_states: np.ndarray, goals: np.ndarray | None = None) -> Obs:
        n = len(init_states)
        if goals is None:
            goals = np.tile(geo.GOAL_POSE, (n, 1))
        self.state = self._reset(
            self._place(np.asarray(init_states, np.float32)), self._place(np.asarray(goals, np.float32))
        )
        return jax.tree_util.tree_map(np.asarray, self.state.obs)

    def step_chunk(self, actions: np.ndarray):
        obs, rew, done, cov = self.step_chunk_device(actions)
        return jax.tree_util.tree_map(np.asarray, obs), rew, done, cov

    def step_chunk_async(self, actions: Any):
        """``step_chunk`` with everything left on the device (jax arrays; ``actions`` may be one):
        nothing waits for the device."""
        a = actions if isinstance(actions, jax.Array) else np.asarray(actions, np.float32)
        self.state, obs, rew, done, cov = self._chunk(self.state, self._place(a.astype(jnp.float32)))
        return obs, rew, done, cov

    def step_chunk_device(self, actions: np.ndarray):
        """``step_chunk`` with the observations left on the device (jax arrays, (N, k, ...)); the
        rewards / done / coverage come back as numpy."""
        obs, rew, done, cov = self.step_chunk_async(actions)
        return obs, np.asarray(rew), np.asarray(done) > 0, np.asarray(cov)


class GymPushTBackend:
    """N gym-pusht 0.1.8 envs stepped in a Python loop (``obs_type="pixels_agent_pos"``)."""

    def __init__(self, n: int):
        import gym_pusht  # noqa: F401  (registers the env)
        import gymnasium as gym

        self.envs = [
            gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array") for _ in range(n)
        ]
        self.done = np.zeros(n, bool)
        self.last_cov = np.zeros(n, np.float32)
        self.last: list[dict] = []

    def _obs(self, i: int, o: dict) -> dict:
        u = self.envs[i].unwrapped
        block = np.array([*u.block.position, u.block.angle % (2 * np.pi)], np.float32)
        return {
            "pixels": o["pixels"],
            "agent_pos": np.asarray(o["agent_pos"], np.float32),
            "state": np.concatenate([np.asarray(u.agent.position, np.float32), block]),
            "goal_pose": np.asarray(u.goal_pose, np.float32),
        }

    def reset(self, init_states: np.ndarray, goals: np.ndarray | None = None) -> Obs:
        self.done[:] = False
        self.last_cov[:] = 0.0
        self.last = []
        for i, env in enumerate(self.envs):
            o, _ = env.reset(options={"reset_to_state": np.asarray(init_states[i], np.float64)})
            if goals is not None:
                env.unwrapped.goal_pose = np.asarray(goals[i], np.float64)
            self.last.append(self._obs(i, o))
        return {k: np.stack([d[k] for d in self.last]) for k in self.last[0]}

    def step_chunk(self, actions: np.ndarray):
        n, k = actions.shape[:2]
        obs_seq: list[list[dict]] = [[None] * k for _ in range(n)]  # type: ignore[list-item]
        rew, done, cov = np.zeros((n, k), np.float32), np.zeros((n, k), bool), np.zeros((n, k), np.float32)
        for i, env in enumerate(self.envs):
            for j in range(k):
                if self.done[i]:  # frozen after success: reward stays clip(cov / 0.95) = 1
                    rew[i, j] = 1.0
                else:
                    o, rew[i, j], term, _, info = env.step(np.asarray(actions[i, j], np.float64))
                    self.last[i] = self._obs(i, o)
                    self.last_cov[i] = info["coverage"]
                    self.done[i] = bool(term)
                cov[i, j] = self.last_cov[i]
                done[i, j] = self.done[i]
                obs_seq[i][j] = self.last[i]
        obs = {
            key: np.stack([np.stack([obs_seq[i][j][key] for j in range(k)]) for i in range(n)]) for key in self.last[0]
        }
        return obs, rew, done, cov
