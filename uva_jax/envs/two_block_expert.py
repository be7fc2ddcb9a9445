"""A scripted expert for two-block pushing that satisfies any assignment (pure JAX, vmappable).

For the block being placed (the primary one first, then the other), with d the unit direction
from the block centre to its target: if the agent is behind the block on that line it pushes
through the centre toward the target (no net torque on a frictionless square pushed through its
centre); otherwise it goes to an approach point behind the block, detouring sideways around the
block when the straight path would hit it. ``noise`` (px) on the commanded target and a random
choice of which block goes first (when no primary is set) give diverse demonstrations.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.two_block import BLOCK_SIZE, SUCCESS_DIST

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class TwoBlockExpertParams:
    noise: float = 0.0
    push_step: float = 20.0  # px the command leads the block while pushing
    approach: float = 12.0  # extra clearance behind the block (px)
    line_tol: float = 6.0  # lateral tolerance for "on the push line" (px)
    place_tol: float = SUCCESS_DIST * 0.5  # stop pushing a block this close to its target


def _unit(v: Array) -> Array:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def two_block_expert_act(
    key: Array,
    agent: Array,
    blocks: Array,
    targets: Array,
    assignment: Array,
    first: Array,
    params: TwoBlockExpertParams = TwoBlockExpertParams(),
) -> Array:
    """One action (2,): ``blocks`` (2, 3) poses, ``targets`` (2, 2), ``assignment`` (2,) target per
    block, ``first`` () the block to place first."""
    order = jnp.stack([first, 1 - first])
    goal = targets[assignment]  # (2, 2) goal centre of each block
    dist = jnp.linalg.norm(blocks[:, :2] - goal, axis=-1)
    placed = dist < params.place_tol
    i = jnp.where(placed[order[0]], order[1], order[0])  # current block
    c, g = blocks[i, :2], goal[i]
    d = _unit(g - c)
    reach = BLOCK_SIZE / 2 * jnp.sqrt(2.0) + geo.AGENT_RADIUS
    behind = c - d * (BLOCK_SIZE / 2 + geo.AGENT_RADIUS + params.approach)
    rel = agent - c
    along = rel @ d
    lateral = jnp.abs(rel @ jnp.array([-d[1], d[0]]))
    on_line = (along < -(BLOCK_SIZE / 2)) & (lateral < params.line_tol)
    push_cmd = agent + d * jnp.minimum(dist[i] + 2.0, params.push_step)
    # navigate to the approach point, detouring around the block if the segment passes too close
    seg = behind - agent
    t = jnp.clip(((c - agent) @ seg) / jnp.maximum(seg @ seg, 1e-6), 0.0, 1.0)
    closest = agent + t * seg
    blocked = jnp.linalg.norm(closest - c) < reach + 4.0
    side = jnp.sign(jnp.cross(jnp.append(seg, 0.0), jnp.append(c - agent, 0.0))[2] + 1e-6)
    perp = jnp.array([-seg[1], seg[0]]) / jnp.maximum(jnp.linalg.norm(seg), 1e-6)
    detour = c - side * perp * (reach + 18.0)
    nav = jnp.where(blocked, detour, behind)
    step = nav - agent
    nav_cmd = agent + step * jnp.minimum(1.0, 40.0 / jnp.maximum(jnp.linalg.norm(step), 1e-6))
    cmd = jnp.where(on_line, push_cmd, nav_cmd)
    cmd = jnp.where(jnp.all(placed), agent, cmd)
    cmd = cmd + params.noise * jax.random.normal(key, (2,))
    return jnp.clip(cmd, 0.0, float(geo.WORLD_SIZE))
