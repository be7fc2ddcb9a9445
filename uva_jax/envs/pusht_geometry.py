"""PushT constants and geometry, in the benchmark's own frame (Diffusion Policy / gym-pusht 0.1.8).

Units are pymunk = pygame pixels on a 512 x 512 canvas, x to the right, **y downward**. A pose is
``(x, y, theta)`` of the T body's *origin* (the middle of the top edge of the bar) and its pymunk
angle; a local vertex v maps to the world as ``R(theta) v + (x, y)`` with ``R = [[c, -s], [s, c]]``
(positive theta looks clockwise on screen).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

WORLD_SIZE = 512
WALL_INNER_LO = 7.0  # inner faces of the four wall segments (centre 5, radius 2)
WALL_INNER_HI = 504.0
WALL_SEGMENTS = np.array(
    [[[5, 506], [5, 5]], [[5, 5], [506, 5]], [[506, 5], [506, 506]], [[5, 506], [506, 506]]], np.float32
)
WALL_RADIUS = 2.0

AGENT_RADIUS = 15.0
AGENT_START = (256.0, 400.0)
K_P, K_V = 100.0, 20.0  # PD gains of the kinematic agent
SIM_DT = 0.01  # 100 Hz physics
CONTROL_HZ = 10
SUBSTEPS = 10  # physics sub-steps per env step
MAX_EPISODE_STEPS = 300
SUCCESS_COVERAGE = 0.95

# T body: mass 1, moment 3000 (the benchmark's value), centre of gravity (0, 45) in local coords.
T_MASS = 1.0
T_MOMENT = 3000.0
T_COG_LOCAL = np.array([0.0, 45.0], np.float32)
# The two boxes of the T, vertices in pymunk order: bar 120 x 30, stem 30 x 90.
T_BOXES_LOCAL = np.array(
    [
        [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [-60.0, 30.0]],
        [[-15.0, 30.0], [15.0, 30.0], [15.0, 120.0], [-15.0, 120.0]],
    ],
    np.float32,
)
T_AREA = 120.0 * 30.0 + 30.0 * 90.0  # 6300 px^2
GOAL_POSE = np.array([256.0, 256.0, math.pi / 4], np.float32)

# Diffusion Policy's 9 block keypoints (farthest-point samples of the rendered block mask, local coords).
DP_KEYPOINTS_LOCAL = np.array(
    [
        [9.2698, 90.041],
        [-60.9835, -1.1867],
        [60.9128, -1.3934],
        [-0.2705, 25.5436],
        [-14.0649, 122.8159],
        [39.0027, 32.8574],
        [-39.9664, 32.7297],
        [-16.8243, 62.8632],
        [23.5415, -1.7003],
    ],
    np.float32,
)

# Colours (RGB uint8) of the benchmark's pygame rendering.
WHITE = (255, 255, 255)
GOAL_COLOR = (144, 238, 144)  # LightGreen
WALL_COLOR = (211, 211, 211)  # LightGray
AGENT_COLOR = (65, 105, 225)  # RoyalBlue
AGENT_INNER_COLOR = (78, 126, 255)  # min(1.2 * RoyalBlue, 255)
BLOCK_FILL_COLOR = (143, 163, 184)  # 1.2 * LightSlateGray
BLOCK_OUTLINE_COLOR = (119, 136, 153)  # LightSlateGray


def rotation(theta: Array) -> Array:
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def to_world(pose: Array, local: Array) -> Array:
    """Local points (..., N, 2) of a body at ``pose`` (..., 3) -> world points (..., N, 2)."""
    r = rotation(pose[..., 2])
    return jnp.einsum("...ij,...nj->...ni", r, local) + pose[..., None, :2]


def block_vertices(pose: Array) -> Array:
    """World vertices (..., 2, 4, 2) of the two T boxes (bar, stem)."""
    r = rotation(pose[..., 2])
    return jnp.einsum("...ij,bnj->...bni", r, jnp.asarray(T_BOXES_LOCAL)) + pose[..., None, None, :2]


def block_cog(pose: Array) -> Array:
    return to_world(pose, jnp.asarray(T_COG_LOCAL)[None])[..., 0, :]


def keypoints(pose: Array) -> Array:
    """DP's 9 block keypoints in world coords (..., 9, 2)."""
    return to_world(pose, jnp.asarray(DP_KEYPOINTS_LOCAL))


def legacy_origin(pos: Array, theta: Array) -> Array:
    """Body origin after the benchmark's legacy reset (position set, then angle set, which pymunk
    applies about the centre of gravity): ``pos + (I - R(theta)) cog``."""
    cog = jnp.asarray(T_COG_LOCAL)
    return pos + cog - jnp.einsum("...ij,j->...i", rotation(theta), cog)
