"""One-step MJX PushT errors against pymunk transitions, per case family (issue 23's measure).

From each transition's observation-level state (agent position and velocity, T pose, the T at
rest) our physics takes one env step with the transition's action; the T pose it reaches is
compared with pymunk's true next pose. Beside it, pymunk's own floor for the same question (a
fresh pymunk space in that state: ``floor_next``). Transitions come from
``data_pipelines.pymunk_transitions`` (gym-pusht 0.1.8).

Per family, over the steps with contact: position error (px) and angle error (deg), median and
p90, ours and pymunk's floor. Also:

* ``carried``: steps *without* contact whose T was still moving at the step start (pymunk carries
  the T's velocity across steps; a simulator that starts the T at rest cannot follow it);
* ``depth``: for ``wall_jam``, how far the T's corners reach beyond the walls' inner faces after the
  step, ours vs pymunk's (the absolute difference, px);
* ``first_push``: for ``overlap``, the T's displacement in the first step, ours vs pymunk's.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs import pusht_physics as phys

# the T's corners in body coordinates (gym-pusht: bar 120 x 30 at the origin, stem 30 x 90 below it)
T_CORNERS = np.array([[-60, 0], [60, 0], [60, 30], [-60, 30], [-15, 30], [15, 30], [15, 120], [-15, 120]], np.float64)
WALL_LO, WALL_HI = 7.0, 504.0  # the walls' inner faces (segments at 5 / 506, radius 2)


@functools.partial(jax.jit, static_argnames="dynamics")
def _mjx_next(agent_pos, agent_vel, block, block_vel, action, dynamics):
    def one(p, v, b, bv, a):
        data = phys.make_data(b, p, dynamics)
        # pymunk's body velocity is its centre of gravity's; the joints move the body origin
        c, s_ = jnp.cos(b[2]), jnp.sin(b[2])
        cog = jnp.asarray(geo.T_COG_LOCAL, jnp.float32)
        r = jnp.stack([c * cog[0] - s_ * cog[1], s_ * cog[0] + c * cog[1]])
        v_origin = bv[:2] + bv[2] * jnp.stack([r[1], -r[0]])
        data = data.replace(qvel=data.qvel.at[2:5].set(jnp.concatenate([v_origin * phys.PX, bv[2:]])))
        data, _, _ = phys.physics_step(data, p, v, a, dynamics)
        return phys.block_pose_px(data)

    return jax.vmap(one)(agent_pos, agent_vel, block, block_vel, action)


def mjx_next_block(
    d: dict[str, np.ndarray], dynamics: str = "pymunk", *, true_velocity: bool = False, batch: int = 1024
) -> np.ndarray:
    """Our physics' next T pose (N, 3) from each transition's observation-level state (the T at
    rest), or with ``true_velocity`` from pymunk's full state (the T's velocity at the step start
    too; ``"pymunk"`` dynamics only: the quasi-static one zeroes it)."""
    out = []
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    for i in range(0, len(d["t"]), batch):
        s = slice(i, i + batch)
        bv = d["block_vel"][s] if true_velocity else np.zeros_like(d["block_vel"][s])
        args = (d["agent_pos"][s], d["agent_vel"][s], d["block"][s], bv, d["action"][s])
        out.append(np.asarray(_mjx_next(*map(f32, args), dynamics)))
    return np.concatenate(out).astype(np.float64)


def wall_depth(block: np.ndarray) -> np.ndarray:
    """How far (px) the T's deepest corner lies beyond any wall's inner face (0 if inside)."""
    a = block[..., 2]
    c, s = np.cos(a), np.sin(a)
    x = block[..., None, 0] + c[..., None] * T_CORNERS[:, 0] - s[..., None] * T_CORNERS[:, 1]
    y = block[..., None, 1] + s[..., None] * T_CORNERS[:, 0] + c[..., None] * T_CORNERS[:, 1]
    over = np.maximum.reduce([WALL_LO - x, x - WALL_HI, WALL_LO - y, y - WALL_HI])
    return np.maximum(over.max(-1), 0.0)


def _ang_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs((a - b + np.pi) % (2 * np.pi) - np.pi))


def _q(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"median": float("nan"), "p90": float("nan")}
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def family_masks(d: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """``(name, mask over the transitions)`` per case family, then ``("all", every transition)``."""
    names = [str(n) for n in d["family_names"]]
    return [(n, d["family"] == i) for i, n in enumerate(names)] + [("all", np.ones(len(d["t"]), bool))]


def onestep_errors(
    d: dict[str, np.ndarray], ours_next: np.ndarray | None = None, dynamics: str = "pymunk"
) -> dict[str, dict[str, Any]]:
    """Per family (and ``all``): the one-step figures described in the module docstring; with the
    ``"pymunk"`` dynamics also ``pos_px_true_vel``: the error from pymunk's full state (the T's
    velocity at the step start given too)."""
    ours = mjx_next_block(d, dynamics) if ours_next is None else ours_next
    ours_tv = mjx_next_block(d, dynamics, true_velocity=True) if ours_next is None and dynamics == "pymunk" else None
    true, floor = d["next_block"], d["floor_next"]
    contact = d["contacts"] > 0
    moving = np.linalg.norm(d["block_vel"][:, :2], axis=1) > 1.0
    out: dict[str, dict[str, Any]] = {}
    for name, fam in family_masks(d):
        m = fam & contact
        r: dict[str, Any] = {
            "n_contact": int(m.sum()),
            "move_px": _q(np.linalg.norm(true[m, :2] - d["block"][m, :2], axis=1)),
        }
        r["pos_px"] = _q(np.linalg.norm(ours[m, :2] - true[m, :2], axis=1))
        r["floor_pos_px"] = _q(np.linalg.norm(floor[m, :2] - true[m, :2], axis=1))
        r["ang_deg"] = _q(_ang_deg(ours[m, 2], true[m, 2]))
        if ours_tv is not None:
            r["pos_px_true_vel"] = _q(np.linalg.norm(ours_tv[m, :2] - true[m, :2], axis=1))
        r["floor_ang_deg"] = _q(_ang_deg(floor[m, 2], true[m, 2]))
        c = fam & ~contact & moving
        r["carried"] = {
            "n": int(c.sum()),
            "true_move_px": _q(np.linalg.norm(true[c, :2] - d["block"][c, :2], axis=1)),
            "ours_move_px": _q(np.linalg.norm(ours[c, :2] - d["block"][c, :2], axis=1)),
        }
        if name == "wall_jam":
            r["depth_abs_diff_px"] = _q(np.abs(wall_depth(ours[m]) - wall_depth(true[m])))
            r["depth_px"] = {"ours": _q(wall_depth(ours[m])), "pymunk": _q(wall_depth(true[m]))}
        if name == "overlap":
            f = fam & (d["t"] == 0)
            r["first_push_px"] = {
                "ours": _q(np.linalg.norm(ours[f, :2] - d["block"][f, :2], axis=1)),
                "pymunk": _q(np.linalg.norm(true[f, :2] - d["block"][f, :2], axis=1)),
            }
        out[name] = r
    return out


def open_loop_errors(
    d: dict[str, np.ndarray], dynamics: str = "pymunk", checks: tuple[int, ...] = (5, 10, 20, 40)
) -> dict[str, dict[str, Any]]:
    """Each scripted episode of the transitions replayed open loop from its first state: T position
    error (px) after ``checks`` env steps, per family. Contact-rich pushing is chaotic, so this
    distance grows with any one-step error; reported beside the one-step figures."""
    key = d["family"].astype(np.int64) * 1_000_000 + d["episode"]
    eps = np.unique(key)
    rows = [np.where(key == e)[0] for e in eps]
    n_t = min(len(r) for r in rows)
    first = np.array([r[np.argmin(d["t"][r])] for r in rows])
    acts = np.stack([d["action"][r][np.argsort(d["t"][r])][:n_t] for r in rows])
    truth = np.stack([d["next_block"][r][np.argsort(d["t"][r])][:n_t] for r in rows])

    @jax.jit
    def run(ap, b, a):
        def one(ap, b, a):
            def body(c, act):
                data, p, v = phys.physics_step(*c, act, dynamics)
                return (data, p, v), phys.block_pose_px(data)

            return jax.lax.scan(body, (phys.make_data(b, ap, dynamics), ap, jnp.zeros(2)), a)[1]

        return jax.vmap(one)(ap, b, a)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    poses = np.asarray(run(f32(d["agent_pos"][first]), f32(d["block"][first]), f32(acts))).astype(np.float64)
    err = np.linalg.norm(poses[..., :2] - truth[..., :2], axis=-1)
    fam = d["family"][first]
    out = {}
    for i, name in enumerate(str(n) for n in d["family_names"]):
        m = fam == i
        out[name] = {f"@{k}": _q(err[m, k - 1]) for k in checks if k <= n_t}
    out["all"] = {f"@{k}": _q(err[:, k - 1]) for k in checks if k <= n_t}
    return out
