"""Success rate of the scripted PushT expert (:mod:`uva_jax.envs.experts`) in gym-pusht 0.1.8.

Settings:
  * ``pusht``:    gym-pusht's own initial states, ``env.reset(seed=s)`` for s in ``--pusht-seeds``;
  * ``dp``:       Diffusion Policy's legacy test states (``RandomState(seed)`` sampler, seeds 100000-100049)
                  via ``reset(options={"reset_to_state": state})``;
  * ``pusht_m``:  PushT-M, random goals (COG uniform in [110, 402]^2, angle uniform, every goal vertex
                  >= 20 px inside the walls) written to ``env.unwrapped.goal_pose`` after a seeded reset
                  (gym-pusht uses ``goal_pose`` for both the coverage and the rendering).

Usage::

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/expert_success.py [--pusht-seeds 0:100] [--dp-seeds 100000:100050]
        [--pusht-m-seeds 0:100] [--settings pusht,dp,pusht_m] [--noise-std 0] [--top-k 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.experts import ExpertParams, pusht_expert_act, pusht_expert_act_batch, pusht_expert_init
from uva_jax.envs.samplers import dp_legacy_state

warnings.filterwarnings("ignore", category=UserWarning)
warnings.filterwarnings("ignore", category=DeprecationWarning)


def pusht_m_goal(seed: int, margin: float = 20.0) -> np.ndarray:
    """A PushT-M goal (body-origin pose): COG ~ U[110, 402]^2, angle ~ U(-pi, pi), vertices >= margin from walls."""
    rng = np.random.default_rng(10_000 + seed)
    while True:
        cog = rng.uniform(110.0, 402.0, 2)
        theta = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        origin = cog - rot @ geo.T_COG_LOCAL
        verts = geo.T_BOXES_LOCAL.reshape(-1, 2) @ rot.T + origin
        if np.all(verts > geo.WALL_INNER_LO + margin) and np.all(verts < geo.WALL_INNER_HI - margin):
            return np.array([origin[0], origin[1], theta])


def run_episode(env: gym.Env, act, key: jax.Array, reset_kwargs: dict, goal: np.ndarray | None) -> dict:
    """One closed-loop episode (<= 300 steps); returns success, max coverage, score, steps, expert time."""
    obs, _ = env.reset(**reset_kwargs)
    if goal is not None:
        env.unwrapped.goal_pose = np.asarray(goal, np.float64)
    goal_pose = jnp.asarray(env.unwrapped.goal_pose, jnp.float32)
    state = pusht_expert_init()
    max_cov, expert_time, success, steps = 0.0, 0.0, False, 0
    while steps < geo.MAX_EPISODE_STEPS:
        steps += 1
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        state, action = act(k, state, jnp.asarray(obs[:2], jnp.float32), jnp.asarray(obs[2:], jnp.float32), goal_pose)
        action = np.asarray(action, np.float64)
        expert_time += time.perf_counter() - t0
        obs, _, terminated, _, info = env.step(action)
        max_cov = max(max_cov, float(info["coverage"]))
        if terminated:
            success = True
            break
    return {
        "success": success,
        "max_cov": max_cov,
        "score": min(max_cov / geo.SUCCESS_COVERAGE, 1.0),
        "steps": steps,
        "expert_time": expert_time,
    }


def summarise(name: str, results: list[dict], seeds: list[int]) -> dict:
    succ = np.array([r["success"] for r in results])
    steps = np.array([r["steps"] for r in results])
    out = {
        "setting": name,
        "n": len(results),
        "success": float(succ.mean()),
        "mean_max_cov": float(np.mean([r["max_cov"] for r in results])),
        "mean_score": float(np.mean([r["score"] for r in results])),
        "median_steps_to_success": float(np.median(steps[succ])) if succ.any() else float("nan"),
        "expert_steps_per_s": float(steps.sum() / max(sum(r["expert_time"] for r in results), 1e-9)),
        "failed_seeds": [s for s, ok in zip(seeds, succ, strict=True) if not ok],
    }
    print(
        f"[{name}] n={out['n']} success={out['success']:.3f} mean_max_cov={out['mean_max_cov']:.4f} "
        f"mean_score={out['mean_score']:.4f} median_steps={out['median_steps_to_success']:.0f} "
        f"expert_steps/s={out['expert_steps_per_s']:.0f} failed={out['failed_seeds']}",
        flush=True,
    )
    return out


def batch_throughput(params: ExpertParams, batch: int = 256, iters: int = 20) -> float:
    """Env-steps/s of the vmapped jitted expert on random states (no physics)."""
    fn = jax.jit(lambda k, s, a, b, g: pusht_expert_act_batch(k, s, a, b, g, params))
    key = jax.random.PRNGKey(0)
    ka, kb, kt = jax.random.split(key, 3)
    agent = jax.random.uniform(ka, (batch, 2), minval=50.0, maxval=450.0)
    block = jnp.concatenate(
        [jax.random.uniform(kb, (batch, 2), minval=100.0, maxval=400.0), jax.random.uniform(kt, (batch, 1)) * 6.28],
        -1,
    )
    goal = jnp.broadcast_to(jnp.asarray(geo.GOAL_POSE), (batch, 3))
    keys = jax.random.split(key, batch)
    state = pusht_expert_init((batch,))
    jax.block_until_ready(fn(keys, state, agent, block, goal))
    t0 = time.perf_counter()
    for _ in range(iters):
        state, act = fn(keys, state, agent, block, goal)
    jax.block_until_ready(act)
    return batch * iters / (time.perf_counter() - t0)


def _range(text: str) -> list[int]:
    lo, hi = (int(x) for x in text.split(":"))
    return list(range(lo, hi))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", default="pusht,dp,pusht_m")
    ap.add_argument("--pusht-seeds", default="0:100")
    ap.add_argument("--dp-seeds", default="100000:100050")
    ap.add_argument("--pusht-m-seeds", default="0:100")
    ap.add_argument("--noise-std", type=float, default=0.0)
    ap.add_argument("--top-k", type=int, default=1)
    ap.add_argument("--batch", type=int, default=256, help="batch size of the vmapped throughput test (0: skip)")
    args = ap.parse_args()

    import gym_pusht  # noqa: F401  (registers the env)

    params = dataclasses.replace(ExpertParams(), noise_std=args.noise_std, top_k=args.top_k)
    print(params)
    act = jax.jit(lambda k, s, a, b, g: pusht_expert_act(k, s, a, b, g, params))
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    settings = args.settings.split(",")
    t_all = time.time()
    if "pusht" in settings:
        seeds = _range(args.pusht_seeds)
        res = [run_episode(env, act, jax.random.PRNGKey(s), {"seed": s}, None) for s in seeds]
        summarise("pusht gym-pusht reset(seed)", res, seeds)
    if "dp" in settings:
        seeds = _range(args.dp_seeds)
        res = [
            run_episode(env, act, jax.random.PRNGKey(s), {"options": {"reset_to_state": dp_legacy_state(s)}}, None)
            for s in seeds
        ]
        summarise("dp legacy test seeds", res, seeds)
    if "pusht_m" in settings:
        seeds = _range(args.pusht_m_seeds)
        res = [run_episode(env, act, jax.random.PRNGKey(s), {"seed": s}, pusht_m_goal(s)) for s in seeds]
        summarise("pusht_m random goals", res, seeds)
    if args.batch > 0:
        print(f"[vmap] batch={args.batch} expert env-steps/s={batch_throughput(params, args.batch):.0f}")
    print(f"total wall time {time.time() - t_all:.1f} s")


if __name__ == "__main__":
    main()
