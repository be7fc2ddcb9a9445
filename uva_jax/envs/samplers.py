"""Initial-state samplers of the PushT benchmarks (host-side numpy, seed-exact) and the PushT-M
goal sampler (JAX).

A benchmark "state" is ``[agent_x, agent_y, block_x, block_y, block_theta]`` as passed to
``reset_to_state``; both benchmarks apply it in the legacy order (position, then angle about the
centre of gravity), see :func:`uva_jax.envs.pusht_geometry.legacy_origin`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo

Array = jax.Array

DP_TEST_SEEDS = tuple(range(100000, 100050))  # Diffusion Policy / UVA PushT evaluation seeds
DP_TRAIN_SEEDS = tuple(range(0, 6))


def dp_legacy_state(seed: int) -> np.ndarray:
    """Diffusion Policy's ``PushTEnv`` sampler: ``RandomState(seed)``, normal angle."""
    rs = np.random.RandomState(seed)
    return np.array(
        [
            rs.randint(50, 450),
            rs.randint(50, 450),
            rs.randint(100, 400),
            rs.randint(100, 400),
            rs.randn() * 2 * np.pi - np.pi,
        ],
        np.float64,
    )


def gym_pusht_state(seed: int) -> np.ndarray:
    """gym-pusht 0.1.8's sampler after ``reset(seed=seed)`` (gymnasium's PCG64 seeding), uniform angle."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
    return np.array(
        [rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400), rng.integers(100, 400),
         rng.uniform(-np.pi, np.pi)],
        np.float64,
    )  # fmt: skip


def states_for_seeds(seeds, sampler: str = "dp_legacy") -> np.ndarray:
    fn = {"dp_legacy": dp_legacy_state, "gym_pusht": gym_pusht_state}.get(sampler)
    if fn is None:
        raise ValueError(f"unknown sampler {sampler!r} (dp_legacy | gym_pusht)")
    return np.stack([fn(int(s)) for s in seeds])


def random_state(key: Array) -> Array:
    """A JAX draw from gym-pusht 0.1.8's initial-state distribution (for jitted resets)."""
    k = jax.random.split(key, 3)
    agent = jax.random.randint(k[0], (2,), 50, 450).astype(jnp.float32)
    block = jax.random.randint(k[1], (2,), 100, 400).astype(jnp.float32)
    theta = jax.random.uniform(k[2], (1,), jnp.float32, -jnp.pi, jnp.pi)
    return jnp.concatenate([agent, block, theta])


GOAL_SAMPLERS = ("official", "walls")


def official_goal(key: Array) -> Array:
    """The official PushT-M goal (UVA ``PushTEnv(fix_goal=False)``): body origin uniform in
    [156, 356]^2 (256 +- 100), angle uniform in [0, 2 pi)."""
    kx, kt = jax.random.split(key)
    xy = jax.random.uniform(kx, (2,), jnp.float32, 156.0, 356.0)
    theta = jax.random.uniform(kt, (1,), jnp.float32, 0.0, 2 * jnp.pi)
    return jnp.concatenate([xy, theta])


def sample_goal(key: Array, sampler: str = "official") -> Array:
    """A PushT-M goal pose (body origin x, y in px, angle) from ``sampler``: ``official`` (the
    official env's) or ``walls`` (:func:`random_goal`: anywhere with a 20 px wall margin)."""
    if sampler == "official":
        return official_goal(key)
    if sampler == "walls":
        return random_goal(key)
    raise ValueError(f"unknown PushT-M goal sampler {sampler!r} ({' | '.join(GOAL_SAMPLERS)})")


def goals_for_episodes(seed_start: int, episodes: int, sampler: str = "official") -> np.ndarray:
    """The evaluation goals of PushT-M episodes ``seed_start ...``: (episodes, 3)."""
    keys = jax.random.split(jax.random.key(seed_start), episodes)
    return np.asarray(jax.vmap(lambda k: sample_goal(k, sampler))(keys))


def random_goal(
    key: Array, margin: float = 20.0, cog_lo: float = 110.0, cog_hi: float = 402.0, tries: int = 32
) -> Array:
    """PushT-M goal pose (body origin, angle), the ``walls`` sampler: COG uniform in [lo, hi]^2,
    angle uniform; the first of ``tries`` candidates whose every vertex is at least ``margin`` px
    inside the walls (wider than the official sampler's, :func:`official_goal`)."""
    kc, kt = jax.random.split(key)
    cog = jax.random.uniform(kc, (tries, 2), jnp.float32, cog_lo, cog_hi)
    theta = jax.random.uniform(kt, (tries,), jnp.float32, -jnp.pi, jnp.pi)
    origin = cog - jnp.einsum("nij,j->ni", geo.rotation(theta), jnp.asarray(geo.T_COG_LOCAL))
    poses = jnp.concatenate([origin, theta[:, None]], -1)
    v = geo.block_vertices(poses).reshape(tries, -1, 2)
    ok = jnp.all((v > geo.WALL_INNER_LO + margin) & (v < geo.WALL_INNER_HI - margin), axis=(1, 2))
    return poses[jnp.argmax(ok)]  # candidate 0 if none is valid (practically never)
