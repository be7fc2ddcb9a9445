"""PushT and PushT-M as pure, vmappable brax environments over MJX physics.

``env.reset(key) -> State`` and ``env.step(state, action) -> State`` follow ``brax.envs.base.Env``
(so brax's ``VmapWrapper``, ``EpisodeWrapper`` and ``AutoResetWrapper`` apply);
``env.reset_to_state(state5, goal_pose)`` starts from a benchmark state (see ``samplers``).

Observation (a dict): ``pixels`` uint8 (96, 96, 3) rendered in JAX like gym-pusht, ``agent_pos``
(2,), ``state`` [agent_x, agent_y, block_x, block_y, block_theta mod 2pi], ``keypoints`` (9, 2)
(Diffusion Policy's block keypoints, world px) and ``goal_pose`` (3,). Reward
``clip(coverage / 0.95, 0, 1)``; ``done`` = success (coverage > 0.95), as the benchmark terminates.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from uva_jax.envs.mjx_quiet import mjx  # before brax, which imports mujoco.mjx too

# isort: split
from brax.envs.base import Env, State
from flax import struct

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs import pusht_physics as phys
from uva_jax.envs import samplers
from uva_jax.envs.coverage import coverage
from uva_jax.envs.render import RenderOptions, render

Array = jax.Array


@struct.dataclass
class PushTPhysics:
    """The env's pipeline state: MJX data plus the kinematic agent and the goal."""

    data: mjx.Data
    agent_pos: Array  # (2,) px
    agent_vel: Array  # (2,) px/s
    goal_pose: Array  # (3,) px, rad


@dataclasses.dataclass(frozen=True)
class PushTConfig:
    random_goal: bool = False  # PushT-M: goal pose sampled per episode (drawn in the image)
    goal_sampler: str = "official"  # PushT-M goals: official | walls (samplers.sample_goal)
    pixels: bool = True  # render the 96x96 image observation
    render: RenderOptions = RenderOptions()
    max_steps: int = geo.MAX_EPISODE_STEPS
    # quasistatic (the T at rest before every sub-step) | pymunk (Chipmunk's sub-step order, the T's
    # velocity carried across sub-steps and env steps; see pusht_physics)
    dynamics: str = phys.DEFAULT_DYNAMICS
    # physics sub-steps per loop iteration (a divisor of 10; 10 = the loop unrolled): the same
    # operations, fewer host-driven loop iterations on a GPU; float rounding may differ where XLA
    # fuses across sub-steps (pusht_physics.physics_step; +3 % env-steps/s on an H200, RESULTS)
    substep_unroll: int = 1


class PushTEnv(Env):
    """PushT (fixed goal (256, 256, pi/4)) or PushT-M (``random_goal=True``)."""

    def __init__(self, config: PushTConfig = PushTConfig()):
        self.config = config

    # ---- brax Env API --------------------------------------------------------------------------
    def reset(self, rng: Array) -> State:
        k_state, k_goal = jax.random.split(rng)
        goal = jnp.asarray(geo.GOAL_POSE)
        if self.config.random_goal:
            goal = samplers.sample_goal(k_goal, self.config.goal_sampler)
        return self.reset_to_state(samplers.random_state(k_state), goal)

    def reset_to_state(self, state5: Array, goal_pose: Array | None = None) -> State:
        """Start from a benchmark state, applying the legacy set order (position, then angle)."""
        state5 = jnp.asarray(state5, jnp.float32)
        goal = jnp.asarray(geo.GOAL_POSE if goal_pose is None else goal_pose, jnp.float32)
        agent = state5[:2]
        block = jnp.concatenate([geo.legacy_origin(state5[2:4], state5[4]), state5[4:5]])
        dyn = self.config.dynamics
        data = phys.settle(phys.make_data(block, agent, dyn), dyn)  # gym-pusht's reset step
        ps = PushTPhysics(data, agent, jnp.zeros(2, jnp.float32), goal)
        cov = coverage(block, goal)
        info = {
            "coverage": cov,
            "success": cov > geo.SUCCESS_COVERAGE,
            "max_reward": jnp.zeros(()),  # over the steps taken, as the benchmark scores (not the reset)
            "t": jnp.zeros((), jnp.int32),
        }
        return State(ps, self._obs(ps), jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state: State, action: Array) -> State:
        ps: PushTPhysics = state.pipeline_state
        data, p, v = phys.physics_step(
            ps.data,
            ps.agent_pos,
            ps.agent_vel,
            jnp.asarray(action, jnp.float32),
            self.config.dynamics,
            unroll=self.config.substep_unroll,
        )
        ps = ps.replace(data=data, agent_pos=p, agent_vel=v)
        block = phys.block_pose_px(data)
        cov = coverage(block, ps.goal_pose)
        reward = self._reward(cov)
        success = cov > geo.SUCCESS_COVERAGE
        info = dict(state.info)
        info.update(
            coverage=cov,
            success=success,
            max_reward=jnp.maximum(state.info["max_reward"], reward),
            t=state.info["t"] + 1,
        )
        return state.replace(
            pipeline_state=ps, obs=self._obs(ps), reward=reward, done=success.astype(jnp.float32), info=info
        )

    @property
    def observation_size(self):
        size = {"agent_pos": (2,), "state": (5,), "keypoints": (9, 2), "goal_pose": (3,)}
        if self.config.pixels:
            size["pixels"] = (96, 96, 3)
        return size

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    # ---- helpers ----------------------------------------------------------------------------------
    @staticmethod
    def _reward(cov: Array) -> Array:
        return jnp.clip(cov / geo.SUCCESS_COVERAGE, 0.0, 1.0)

    def block_pose(self, state: State) -> Array:
        return phys.block_pose_px(state.pipeline_state.data)

    def _obs(self, ps: PushTPhysics) -> dict[str, Array]:
        block = phys.block_pose_px(ps.data)
        theta = jnp.mod(block[2], 2 * jnp.pi)
        obs = {
            "agent_pos": ps.agent_pos,
            "state": jnp.concatenate([ps.agent_pos, block[:2], theta[None]]),
            "keypoints": geo.keypoints(block),
            "goal_pose": ps.goal_pose,
        }
        if self.config.pixels:
            obs["pixels"] = render(ps.agent_pos, block, ps.goal_pose, self.config.render)
        return obs


def make_pusht(task: str = "pusht", **kw) -> PushTEnv:
    """``pusht`` or ``pusht_m`` (random goals)."""
    if task not in ("pusht", "pusht_m"):
        raise ValueError(f"unknown PushT task {task!r} (pusht | pusht_m)")
    return PushTEnv(PushTConfig(random_goal=task == "pusht_m", **kw))
