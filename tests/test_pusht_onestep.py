"""MJX PushT one-step contact dynamics against committed gym-pusht (pymunk) transitions
(tests/data/pymunk_transitions_small.npz, written by data_pipelines.pymunk_transitions)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT

from data_pipelines import pymunk_transitions as pt
from uva_jax.envs import pusht_physics as phys
from uva_jax.envs.pusht import PushTConfig, PushTEnv
from uva_jax.evaluation import onestep
from uva_jax.evaluation.onestep import onestep_errors

SMALL = ROOT / "tests" / "data" / "pymunk_transitions_small.npz"


@pytest.fixture(scope="module")
def data():
    return pt.load(SMALL)


def test_committed_transitions_regenerate_exactly(data):
    """The script in the repo writes the committed set (--per-family 4 --steps 16 --seed 7)."""
    assert [str(n) for n in data["family_names"]] == list(pt.FAMILIES)
    assert len(data["t"]) == 4 * 16 * len(pt.FAMILIES) and (data["contacts"] > 0).mean() > 0.5
    fresh = pt.generate(4, 16, seed=7, progress=False)
    for k in pt.FIELDS:
        np.testing.assert_allclose(fresh[k], data[k], atol=1e-6, err_msg=k)


def test_load_names_a_bad_file(tmp_path):
    bad = tmp_path / "x.npz"
    np.savez(bad, t=np.zeros(3))
    with pytest.raises(ValueError, match=r"x.npz: not a pymunk transition file \(missing fields"):
        pt.load(bad)


def test_pymunk_dynamics_one_step_errors_at_pymunks_floor(data):
    """Over the contact steps: from pymunk's full state (the T's velocity given) the carried-velocity
    dynamics lands within 0.06 px in median; from the observation-level state (the T at rest) it is
    near pymunk's own floor (a fresh pymunk space in that state) and far below the quasi-static
    one; it resolves overlaps at pymunk's rate (figures of 2026-12-24, CPU)."""
    new = onestep_errors(data, dynamics="pymunk")
    old = onestep_errors(data, dynamics="quasistatic")
    assert new["all"]["floor_pos_px"]["median"] < 0.2  # the data: pymunk's floor, 0.149
    assert new["all"]["pos_px_true_vel"]["median"] < 0.07  # measured 0.051 (0.043 on 7,607 contact steps)
    assert new["all"]["pos_px"]["median"] < 0.3  # measured 0.25
    assert new["all"]["pos_px"]["median"] < 0.25 * old["all"]["pos_px"]["median"]  # 1.46 quasi-static
    for fam in ("sweep_dp", "sweep_gym", "exit_return"):
        assert new[fam]["pos_px_true_vel"]["median"] < 0.07, fam  # 0.046 / 0.050 / 0.052
        # the bar: within 1.25x pymunk's own floor (+ 0.05 px for this small set's noise):
        # 0.08 / 0.15 / 0.40 against floors 0.07 / 0.14 / 0.36
        assert new[fam]["pos_px"]["median"] < 1.25 * new[fam]["floor_pos_px"]["median"] + 0.05, fam
        assert new[fam]["pos_px"]["p90"] < 2.5, fam
    push = new["overlap"]["first_push_px"]
    assert abs(push["ours"]["median"] / push["pymunk"]["median"] - 1) < 0.15  # 14.6 vs 14.2 px (old: 31.0)
    assert new["wall_jam"]["depth_abs_diff_px"]["median"] < 0.1


def test_segment_walls_follow_pymunk_where_a_T_straddles_a_wall(data):
    """gym-pusht's walls are thin segments: a T that overlaps one leaves by the side it overlaps
    least. The segment walls (the default) keep the overlap family at pymunk's floor and the jam
    depth near pymunk's; planes push every part of the T back inside (figures of 2026-12-24)."""
    assert phys.WALLS["pymunk"] == "segment"
    seg = onestep_errors(data, dynamics="pymunk")
    try:
        phys.set_walls("pymunk", "plane")
        onestep._mjx_next.clear_cache()  # traced programs keep the model they were traced with
        plane = onestep_errors(data, dynamics="pymunk")
    finally:
        phys.set_walls("pymunk", "segment")
        onestep._mjx_next.clear_cache()
    floor = seg["overlap"]["floor_pos_px"]["p90"]  # 2.67 px
    assert seg["overlap"]["pos_px"]["p90"] < 1.25 * floor  # 2.42
    assert plane["overlap"]["pos_px"]["p90"] > 3 * floor  # 12.86
    depth = lambda r: r["wall_jam"]["depth_abs_diff_px"]["p90"]  # noqa: E731
    assert depth(seg) < 0.5 * depth(plane)  # 3.08 against 10.22 px


def test_wall_and_override_settings_name_bad_values():
    with pytest.raises(ValueError, match=r"PushT walls 'mesh': expected one of \('segment', 'plane'\)"):
        phys.set_walls("pymunk", "mesh")
    with pytest.raises(ValueError, match=r"PushT walls 'pymnk=plane': expected DYNAMICS=VALUE"):
        phys.parse_override("pymnk=plane", "walls")
    assert phys.parse_override("quasistatic=1,1", "solver") == ("quasistatic", "1,1")


def test_pymunk_dynamics_carries_the_T_velocity_across_env_steps():
    """A T that enters a step moving, with nothing touching it, moves one sub-step (pymunk: positions
    integrate with the last solve's velocity, then damping 0 zeroes it); the quasi-static T does
    not. An env step with contact leaves that velocity in the env state."""
    block, agent = jnp.array([256.0, 300.0, 0.3]), jnp.array([60.0, 60.0])
    moved = {}
    for dyn in phys.DYNAMICS:
        d = phys.make_data(block, agent, dyn)
        d = d.replace(qvel=d.qvel.at[2].set(100.0 * phys.PX))  # 100 px/s along x
        d, _, _ = phys.physics_step(d, agent, jnp.zeros(2), agent, dyn)
        moved[dyn] = float(phys.block_pose_px(d)[0] - block[0])
        assert float(jnp.abs(d.qvel[2:5]).max()) < 1e-6  # no contact: the velocity is gone after the step
    np.testing.assert_allclose(moved["pymunk"], 100.0 * phys.geo.SIM_DT, rtol=1e-4)
    assert abs(moved["quasistatic"]) < 1e-4
    env = PushTEnv(PushTConfig(pixels=False, dynamics="pymunk"))
    st = env.reset_to_state(jnp.array([256.0, 420.0, 256.0, 300.0, 0.0]))
    st = jax.jit(env.step)(st, jnp.array([256.0, 250.0]))  # push up into the T's stem
    assert float(jnp.abs(st.pipeline_state.data.qvel[2:4]).max()) > 1e-3


def test_unknown_dynamics_is_named():
    with pytest.raises(ValueError, match=r"PushT dynamics 'soft': expected one of \('pymunk', 'quasistatic'\)"):
        phys.physics_step(phys.make_data(jnp.zeros(3), jnp.zeros(2)), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), "soft")


def test_solver_passes_equal_looped_newton_iterations():
    """``SOLVER`` passes (one-iteration solves repeated with no while loop, the sub-step's warm
    start kept for the next sub-step) reproduce the looped solver with as many iterations on one
    contact solve where the agent overlaps both boxes of the T (gym-pusht seed 247's start); a bad
    setting is named. (Where passes change the result, over many sub-steps in jams, is measured by
    benchmarks/pusht_onestep.py: docs/RESULTS.md "MJX solver limits".)"""
    saved = phys.SOLVER["pymunk"]
    block = jnp.array([201.25255, 330.45135, 0.6228964])  # seed 247 after gym-pusht's reset step
    agent = jnp.array([174.0, 353.0])
    out = {}
    try:
        for sol in ((2, 1, 1), (1, 1, 2)):
            phys.set_solver("pymunk", *sol)
            mx = phys.pusht_model("pymunk")[1]
            solve = jax.jit(lambda p, v, m=mx: phys._solve(m, phys.make_data(block, p, "pymunk"), p, v))
            d = solve(agent, jnp.zeros(2))
            out[sol] = (np.asarray(d.qvel[2:5]), np.asarray(d.qacc_warmstart))
    finally:
        phys.set_solver("pymunk", *saved)
    vel = {k: v[0] / phys.PX for k, v in out.items()}  # px/s (angular: rad/s / PX, only compared)
    assert np.abs(vel[(2, 1, 1)][:2]).max() > 5.0  # the overlap pushes the T out (18 px/s)
    np.testing.assert_allclose(vel[(1, 1, 2)], vel[(2, 1, 1)], rtol=1e-4, atol=1e-2)
    np.testing.assert_array_equal(out[(1, 1, 2)][1], out[(2, 1, 1)][1])  # the warm start is kept
    assert phys.parse_solver("1,1") == (1, 1, 1) and phys.parse_solver("1,1,2") == (1, 1, 2)
    with pytest.raises(ValueError, match=r"PushT solver '1': expected ITERATIONS,LS_ITERATIONS\[,PASSES\]"):
        phys.parse_solver("1")
    with pytest.raises(ValueError, match=r"passes > 1 needs dynamics 'pymunk' and iterations 1"):
        phys.set_solver("quasistatic", 1, 1, 2)
    assert phys.SOLVER["pymunk"] == saved


def test_pymunk_replay_from_its_full_state_reproduces_its_next_state(data):
    """A fresh pymunk space given the full state (the T's velocity too) and gym-pusht's 10 solver
    iterations lands where the recorded step did (no warm-started impulses: a few contact steps
    differ); more iterations move pymunk's own answer most in wall jams."""
    nxt = pt.replay(data, 10)
    err = np.linalg.norm(nxt[:, :2] - data["next_block"][:, :2], axis=1)
    assert np.median(err) < 0.01
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        pt.replay(data, 0)


def test_agent_and_wall_contacts_take_their_own_parameters():
    """Each contact pair takes the agent's or the wall's solref / solimp (geom priority over the T)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(phys.pusht_xml("pymunk"))
    agent = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "agent")
    bar = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "bar")
    wall = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wall_left")
    assert m.geom_priority[agent] == m.geom_priority[wall] == 1 > m.geom_priority[bar]
    assert m.geom_solimp[agent, 0] == phys.PYMUNK_IMPEDANCE["agent"]
    assert m.geom_solimp[wall, 0] == phys.PYMUNK_IMPEDANCE["wall"]
    np.testing.assert_allclose(-m.geom_solref[agent], phys.pymunk_solref(phys.PYMUNK_IMPEDANCE["agent"]), rtol=1e-6)
    np.testing.assert_allclose(phys.pymunk_solref(0.99), (606.4701, 100.0), rtol=1e-6)
