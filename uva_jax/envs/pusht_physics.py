"""PushT physics in MuJoCo MJX, modelled to reproduce the benchmark's pymunk semantics.

- A planar T (slide x, slide y, hinge z at the body origin; mass 1, moment 3000 px^2, COG (0, 45)),
  no gravity, no table, frictionless ``condim=1`` contacts.
- The agent is kinematic: a sphere on slide joints whose position and velocity are *written*
  every sub-step from the benchmark's PD law (k_p 100, k_v 20), so the contact solver sees its
  velocity; it collides with the T but not with the walls (pymunk kinematic bodies ignore static
  shapes).
- Quasi-static T: its velocity is zeroed before every sub-step (pymunk ``space.damping = 0``).
- Walls are planes at the segments' inner faces (7 and 504 px); they only touch the T.

Internally metres (1 m = 1000 px, keeping MuJoCo's solver tolerances in their intended range);
the public API is in benchmark pixels.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.mjx_quiet import mjx

Array = jax.Array
PX = 1e-3  # metres per pixel

PUSHT_XML = f"""
<mujoco model="pusht">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{geo.SIM_DT}" gravity="0 0 0" integrator="Euler" cone="pyramidal" solver="Newton"
          iterations="4" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <geom condim="1" solref="0.02 1" solimp="0.9 0.95 0.001 0.5 2"/>
  </default>
  <worldbody>
    <geom name="wall_left" type="plane" pos="0.007 0.2555 0" zaxis="1 0 0" size="0.3 0.3 0.01"
          contype="0" conaffinity="1"/>
    <geom name="wall_right" type="plane" pos="0.504 0.2555 0" zaxis="-1 0 0" size="0.3 0.3 0.01"
          contype="0" conaffinity="1"/>
    <geom name="wall_top" type="plane" pos="0.2555 0.007 0" zaxis="0 1 0" size="0.3 0.3 0.01"
          contype="0" conaffinity="1"/>
    <geom name="wall_bottom" type="plane" pos="0.2555 0.504 0" zaxis="0 -1 0" size="0.3 0.3 0.01"
          contype="0" conaffinity="1"/>
    <body name="agent">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <geom name="agent" type="sphere" size="{geo.AGENT_RADIUS * PX}" mass="1000" contype="2" conaffinity="0"/>
    </body>
    <body name="block">
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_y" type="slide" axis="0 1 0"/>
      <joint name="block_theta" type="hinge" axis="0 0 1"/>
      <inertial pos="0 {geo.T_COG_LOCAL[1] * PX} 0" mass="{geo.T_MASS}"
                diaginertia="{geo.T_MOMENT * PX**2} {geo.T_MOMENT * PX**2} {geo.T_MOMENT * PX**2}"/>
      <geom name="bar" type="box" pos="0 0.015 0" size="0.06 0.015 0.02" contype="1" conaffinity="2"/>
      <geom name="stem" type="box" pos="0 0.075 0" size="0.015 0.045 0.02" contype="1" conaffinity="2"/>
    </body>
  </worldbody>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def pusht_model() -> tuple[mujoco.MjModel, mjx.Model]:
    """The C model and its MJX device copy (cached, built on first use)."""
    m = mujoco.MjModel.from_xml_string(PUSHT_XML)
    with jax.ensure_compile_time_eval():  # concrete device arrays even if first called under jit
        return m, mjx.put_model(m)


def make_data(block_pose_px: Array, agent_pos_px: Array) -> mjx.Data:
    _, mx = pusht_model()
    d = mjx.make_data(mx)
    qpos = jnp.concatenate([agent_pos_px * PX, block_pose_px[:2] * PX, block_pose_px[2:3]])
    return d.replace(qpos=qpos.astype(jnp.float32), qvel=jnp.zeros_like(d.qvel))


def physics_step(data: mjx.Data, agent_pos: Array, agent_vel: Array, target: Array) -> tuple[mjx.Data, Array, Array]:
    """One 10 Hz env step = 10 sub-steps of the benchmark's PD-driven kinematic agent.

    Positions in px, velocities in px/s, ``target`` the absolute action in px. Returns the new
    physics data (T pose in ``qpos[2:5]``, metres/radians) and the agent's position/velocity."""
    _, mx = pusht_model()

    def sub(_, carry):
        d, p, v = carry
        v = v + (geo.K_P * (target - p) - geo.K_V * v) * geo.SIM_DT
        # pymunk integrates positions before resolving contacts: put the agent where it ends this
        # sub-step (with its velocity) before MuJoCo's collide-then-integrate step.
        p = p + v * geo.SIM_DT
        qpos = d.qpos.at[0:2].set(p * PX)
        qvel = jnp.concatenate([v * PX, jnp.zeros((3,), d.qvel.dtype)])
        d = mjx.step(mx, d.replace(qpos=qpos, qvel=qvel))
        return d.replace(qpos=d.qpos.at[0:2].set(p * PX)), p, v

    return jax.lax.fori_loop(0, geo.SUBSTEPS, sub, (data, agent_pos, agent_vel))


def block_pose_px(data: mjx.Data) -> Array:
    q = data.qpos
    return jnp.stack([q[2] / PX, q[3] / PX, q[4]])
