"""One-step PushT transitions from gym-pusht 0.1.8 (pymunk), by case family, for the MJX fidelity checks.

    python -m data_pipelines.pymunk_transitions --per-family 400 --out data/pymunk_transitions.npz
    python -m data_pipelines.pymunk_transitions --per-family 12 --steps 24 --seed 7 \
        --out tests/data/pymunk_transitions_small.npz          # the committed test set

Every env step of the scripted episodes below is one transition: the full pymunk state at the step's
start (agent position and velocity, the T's pose *and* velocity, which pymunk carries between steps
but no observation shows), the action, the state after the step and the contact points counted in
it. Each transition is also replayed in a fresh pymunk space put into the *observation-level* state
(agent position and velocity, T pose, T at rest) with the same action: ``floor_next`` is where
pymunk itself puts the T from what a simulator that does not know the T's velocity is given. The
distance between it and the true next pose is pymunk's own floor for a one-step error from such a
state.

Case families (``family`` codes in :data:`FAMILIES`):

* ``sweep_dp`` / ``sweep_gym``: starts from Diffusion Policy's legacy sampler / gym-pusht's own
  sampler; approach the T from a random side, then sweep 220 px through it;
* ``wall_jam``: the T near a wall or in a corner, pushed into it from the far side and held there;
* ``exit_return``: the agent leaves through a wall (the kinematic agent ignores walls), then
  sweeps back through the T;
* ``overlap``: starts where the T overlaps a wall or the agent (the first steps resolve it).

Positions are gym-pusht's: the T's body origin (``block.position``), angle in radians; velocities
in px/s and rad/s.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

FAMILIES = ("sweep_dp", "sweep_gym", "wall_jam", "exit_return", "overlap")
FIELDS = (
    "family",  # int index into FAMILIES
    "episode",
    "t",
    "agent_pos",
    "agent_vel",
    "block",  # (x, y, angle) at the step start
    "block_vel",  # (vx, vy, omega) at the step start
    "action",
    "next_agent_pos",
    "next_agent_vel",
    "next_block",
    "next_block_vel",
    "contacts",  # contact points counted by gym-pusht's post-solve handler in this step
    "floor_next",  # the next T pose from a fresh space in the observation-level state (T at rest)
)
T_COG = np.array([0.0, 45.0])  # the T's centre of gravity in body coordinates (gym-pusht's shapes)


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _cog(block: np.ndarray) -> np.ndarray:
    return block[:2] + _rot(block[2]) @ T_COG


def _sweep(rng: np.random.Generator, agent: np.ndarray, block: np.ndarray, steps: int) -> np.ndarray:
    """Approach the T's centre of gravity from a random side in 1/4 of the steps, then sweep 220 px."""
    cog, ang = _cog(block), rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(ang), np.sin(ang)])
    start, end = cog + 120 * d, cog - 100 * d
    n1 = max(steps // 4, 1)
    return np.concatenate([np.linspace(agent, start, n1), np.linspace(start, end, steps - n1)])


def _episode(family: str, rng: np.random.Generator, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(state5 with the T's body origin, actions (steps, 2)) of one scripted episode."""
    from uva_jax.envs.samplers import dp_legacy_state, gym_pusht_state

    if family in ("sweep_dp", "sweep_gym"):
        s = (dp_legacy_state if family == "sweep_dp" else gym_pusht_state)(seed)
        block = np.array([s[2], s[3], s[4]])
        return np.array([s[0], s[1], *block]), _sweep(rng, s[:2], block, steps)
    if family == "wall_jam":
        corner = rng.random() < 0.4
        ang = rng.uniform(-np.pi, np.pi)
        # a wall direction (or a corner's diagonal), the T's centre of gravity 60-110 px from it
        if corner:
            d = np.array([rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0])]) / np.sqrt(2)
            cog = np.array([256.0, 256.0]) + d * np.sqrt(2) * rng.uniform(150, 190)
        else:
            k = rng.integers(4)
            d = np.array([[1.0, 0], [-1.0, 0], [0, 1.0], [0, -1.0]])[k]
            cog = np.array([256.0, 256.0]) + d * rng.uniform(150, 190) + (1 - np.abs(d)) * rng.uniform(-120, 120)
        block = np.array([*(cog - _rot(ang) @ T_COG), ang])
        agent = np.clip(cog - d * 140 + rng.normal(0, 20, 2), 20, 490)
        target = cog + d * 160 + rng.normal(0, 30, 2)  # beyond the wall: the T jams and stays jammed
        n1 = steps // 3
        acts = np.concatenate([np.linspace(agent, cog - d * 40, n1), np.linspace(cog - d * 40, target, steps - n1)])
        return np.array([*agent, *block]), acts
    if family == "exit_return":
        s = gym_pusht_state(seed)
        block = np.array([s[2], s[3], s[4]])
        out_dir = rng.integers(4)
        exit_pt = np.array([[-40.0, s[1]], [552.0, s[1]], [s[0], -40.0], [s[0], 552.0]])[out_dir]
        n1 = steps // 3
        back = _sweep(rng, exit_pt, block, steps - n1)
        return np.array([s[0], s[1], *block]), np.concatenate([np.linspace(s[:2], exit_pt, n1), back])
    if family == "overlap":
        ang = rng.uniform(-np.pi, np.pi)
        if rng.random() < 0.5:  # the T across a wall: its centre of gravity 10-45 px inside
            k = rng.integers(4)
            d = np.array([[1.0, 0], [-1.0, 0], [0, 1.0], [0, -1.0]])[k]
            cog = np.array([256.0, 256.0]) + d * (250 - rng.uniform(10, 45)) + (1 - np.abs(d)) * rng.uniform(-150, 150)
            block = np.array([*(cog - _rot(ang) @ T_COG), ang])
            agent = cog - d * 150
        else:  # the agent's centre inside the T
            cog = rng.uniform(150, 360, 2)
            block = np.array([*(cog - _rot(ang) @ T_COG), ang])
            local = (
                np.array([rng.uniform(-50, 50), rng.uniform(5, 25)])
                if rng.random() < 0.6
                else np.array([rng.uniform(-10, 10), rng.uniform(35, 110)])
            )
            agent = block[:2] + _rot(ang) @ local
        hold = np.repeat(agent[None], steps // 2, axis=0)  # hold still, then sweep
        return np.array([*agent, *block]), np.concatenate([hold, _sweep(rng, agent, block, steps - len(hold))])
    raise ValueError(f"unknown family {family!r} (one of {FAMILIES})")


def _env():
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    env = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
    env.reset(seed=0)
    return env


def _put(env, agent_pos, agent_vel, block, block_vel):
    """Give ``env`` a fresh pymunk space holding exactly this state (gym-pusht's ``reset`` would
    take one physics step after setting it: not wanted here)."""
    env._setup()
    env.agent.position = tuple(map(float, agent_pos))
    env.agent.velocity = tuple(map(float, agent_vel))
    env.block.angle = float(block[2])  # angle first (pymunk turns about the centre of gravity), then the origin
    env.block.position = tuple(map(float, block[:2]))
    env.block.velocity = tuple(map(float, block_vel[:2]))
    env.block.angular_velocity = float(block_vel[2])
    return env


def _state(env) -> tuple[np.ndarray, ...]:
    a, b = env.agent, env.block
    return (
        np.array(a.position, np.float64),
        np.array(a.velocity, np.float64),
        np.array([*b.position, b.angle], np.float64),
        np.array([*b.velocity, b.angular_velocity], np.float64),
    )


def generate(per_family: int, steps: int = 40, seed: int = 0, families=FAMILIES, progress: bool = True) -> dict:
    """``per_family`` episodes of ``steps`` env steps per family -> arrays keyed by :data:`FIELDS`."""
    from tqdm import tqdm

    rows: dict[str, list] = {k: [] for k in FIELDS}
    rng = np.random.default_rng(seed)
    env, fresh = _env(), _env()
    bar = tqdm(total=per_family * len(families), desc="pymunk episodes", disable=not progress)
    for fi, fam in enumerate(families):
        for ep in range(per_family):
            s5, acts = _episode(fam, rng, seed * 100_000 + fi * 10_000 + ep, steps)
            _put(env, s5[:2], (0.0, 0.0), s5[2:], (0.0, 0.0, 0.0))
            for t, a in enumerate(acts):
                pre = _state(env)
                env.step(np.asarray(a, np.float64))
                post = _state(env)
                _put(fresh, pre[0], pre[1], pre[2], (0.0, 0.0, 0.0))
                fresh.step(np.asarray(a, np.float64))
                vals = (fi, ep, t, *pre, a, *post, env.n_contact_points, _state(fresh)[2])
                for k, v in zip(FIELDS, vals, strict=True):
                    rows[k].append(v)
            bar.update(1)
    bar.close()
    return {k: np.asarray(v) for k, v in rows.items()}


def replay(d: dict[str, np.ndarray], iterations: int, progress: bool = False) -> np.ndarray:
    """pymunk's next T pose (N, 3) from each transition's full state (agent, T and the T's velocity)
    in a fresh space whose solver runs ``iterations`` (gym-pusht keeps Chipmunk's 10): how much
    pymunk's own answer depends on its solver budget (it has no warm-started impulses either)."""
    from tqdm import tqdm

    if iterations < 1:
        raise ValueError(f"pymunk iterations must be >= 1 (got {iterations})")
    env, out = _env(), np.zeros((len(d["t"]), 3))
    for i in tqdm(range(len(d["t"])), desc=f"pymunk x{iterations}", disable=not progress):
        _put(env, d["agent_pos"][i], d["agent_vel"][i], d["block"][i], d["block_vel"][i])
        env.space.iterations = int(iterations)
        env.step(np.asarray(d["action"][i], np.float64))
        out[i] = _state(env)[2]
    return out


def load(path: str | Path) -> dict[str, np.ndarray]:
    """Transitions written by :func:`main`; a clear error names a missing field."""
    with np.load(path) as z:
        missing = [k for k in FIELDS if k not in z.files]
        if missing:
            raise ValueError(f"{path}: not a pymunk transition file (missing fields {missing})")
        out = {k: z[k] for k in FIELDS}
        out["family_names"] = z["family_names"] if "family_names" in z.files else np.array(FAMILIES)
        return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--per-family", type=int, default=100, help="episodes per case family")
    p.add_argument("--steps", type=int, default=40, help="env steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    fams = tuple(f for f in a.families.split(",") if f)
    bad = [f for f in fams if f not in FAMILIES]
    if bad:
        raise SystemExit(f"--families: unknown {bad} (choose from {FAMILIES})")
    data = generate(a.per_family, a.steps, a.seed, fams)
    data["family_names"] = np.array(fams)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **data)
    n = len(data["t"])
    print(f"wrote {out}: {n} transitions, {int((data['contacts'] > 0).sum())} with contact")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
