"""Two-block forward-dynamics planning (``uva_jax.evaluation.mpc``): the frame reward, the GT and
UVA dynamics, MPC with ground-truth dynamics beating the base policy, and ``uva-eval mpc``.

Sizes are chosen so the tests share compiled programs: 8 episodes (2 per assignment) and K = 4
proposals wherever the env is simulated."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_model_config

from uva_jax.envs.two_block import ASSIGNMENTS, render_two_block
from uva_jax.evaluation import mpc

N_PER, K = 2, 4  # episodes per assignment, proposals

AGENT = np.array([60.0, 460.0])
BLOCKS = np.array([[150.0, 150.0, 0.3], [380.0, 330.0, -0.4]])
TARGETS = np.array([[150.0, 360.0], [360.0, 130.0]])


def _frame(agent=AGENT, blocks=BLOCKS, targets=TARGETS):
    return render_two_block(jnp.asarray(agent), jnp.asarray(blocks), jnp.asarray(targets))


def _blur(img, sigma=1.5):
    r = np.arange(-4, 5)
    k = np.exp(-(r**2) / (2 * sigma**2))
    k /= k.sum()
    x = np.asarray(img, np.float32) / 255.0
    x = np.apply_along_axis(lambda v: np.convolve(np.pad(v, 4, mode="edge"), k, "valid"), 0, x)
    x = np.apply_along_axis(lambda v: np.convolve(np.pad(v, 4, mode="edge"), k, "valid"), 1, x)
    return jnp.asarray(x)


@pytest.mark.parametrize("blur", [False, True])
def test_frame_centroids_recover_blocks_and_targets(blur):
    img = _frame()
    img = _blur(img) if blur else img
    cen = mpc.frame_centroids(img)
    px = 512 / 96  # world px per frame pixel
    np.testing.assert_allclose(np.asarray(cen["blocks"][0]), BLOCKS[:, :2], atol=0.5 * px)
    np.testing.assert_allclose(np.asarray(cen["targets"]), TARGETS, atol=0.5 * px)
    lo = 2 * mpc.RewardConfig().min_mass if blur else 30.0
    assert np.all(np.asarray(cen["block_mass"]) > lo) and np.all(np.asarray(cen["target_mass"]) > 2 * lo), cen


@pytest.mark.parametrize("spec", list(ASSIGNMENTS))
@pytest.mark.parametrize("blur", [False, True])
def test_frame_reward_ranks_closer_block_higher(spec, blur):
    b, t = ASSIGNMENTS[spec]
    far = BLOCKS.copy()
    near = BLOCKS.copy()
    near[b, :2] = TARGETS[t] + np.array([45.0, 0.0]) * (1 if TARGETS[t, 0] < 256 else -1)  # 45 px off, beside it
    frames = [_frame(blocks=far), _frame(blocks=near)]
    if blur:
        frames = [_blur(f) for f in frames]
    r_far, r_near = (float(mpc.frame_reward(f, jnp.asarray([b, t]))) for f in frames)
    d_true = np.linalg.norm(near[b, :2] - TARGETS[t])
    assert r_near > r_far + 50.0
    other = np.linalg.norm(near[1 - b, :2] - TARGETS[1 - t])
    assert abs(-r_near - (d_true + 0.25 * other)) < 6.0  # world px


def test_frame_reward_time_weights_context_and_missing_colour():
    seq = jnp.stack([_frame(), _frame(blocks=BLOCKS + np.array([[0.0, 100.0, 0.0], [0.0, 0.0, 0.0]]))])
    d = jnp.asarray(ASSIGNMENTS["R-R"])
    r_last = float(mpc.frame_reward(seq, d))
    assert r_last == pytest.approx(float(mpc.frame_reward(seq[1], d)), abs=1e-3)  # default: the final frame
    w = mpc.RewardConfig(frame_weights=(1.0, 1.0))
    r_mean = float(mpc.frame_reward(seq, d, config=w))
    assert r_mean == pytest.approx((float(mpc.frame_reward(seq[0], d)) + r_last) / 2, abs=1e-2)
    # a block on its target hides most of it; the context frame (target visible) recovers its centre
    on = BLOCKS.copy()
    on[0, :2] = TARGETS[0] + np.array([12.0, 0.0])
    hidden = mpc.frame_centroids(_frame(blocks=on))["targets"][0]
    seen = mpc.frame_centroids(_frame(blocks=on), context=_frame())["targets"][0]
    assert np.linalg.norm(np.asarray(seen) - TARGETS[0]) < 1.0 < np.linalg.norm(np.asarray(hidden) - TARGETS[0])
    # a missing block (white-out) is charged the missing distance, without NaNs; vmappable over demands
    img = np.array(_frame())
    img[np.all(img == np.asarray((44, 160, 44), np.uint8), -1)] = 255
    demands = jnp.asarray([ASSIGNMENTS[s] for s in mpc.SPECS])
    r = np.asarray(jax.vmap(lambda dd: mpc.frame_reward(jnp.asarray(img), dd))(demands))
    assert np.all(np.isfinite(r))
    full = np.asarray(jax.vmap(lambda dd: mpc.frame_reward(_frame(), dd))(demands))
    assert r[2] < -0.9 * mpc.RewardConfig().missing_dist < full[2] - 300  # G-R: the green block is missing
    assert r[0] < full[0] - 100  # R-R: the other (green) block's term is charged too, with its smaller weight


def _easy_states(n_per: int, seed: int = 0) -> np.ndarray:
    """Compact scenes: the targets 140 px apart, each block 55 px from its demanded target and the
    agent right behind the demanded block (the base succeeds fast when its random assignment
    happens to be the demanded one; otherwise it pushes the block to the wrong square)."""
    rng = np.random.default_rng(seed)
    rows = []
    for spec in mpc.SPECS:
        b, t = ASSIGNMENTS[spec]
        for _ in range(n_per):
            c = rng.uniform(200, 312, 2)
            ang = rng.uniform(0, 2 * np.pi)
            e = np.array([np.cos(ang), np.sin(ang)])
            nrm = np.array([-e[1], e[0]])
            targets = np.stack([c - 70 * e, c + 70 * e])
            blocks = np.zeros((2, 3))
            for blk, tg in ((b, t), (1 - b, 1 - t)):
                blocks[blk] = [*(targets[tg] + (1 if tg == 0 else -1) * 55 * nrm), rng.uniform(-np.pi, np.pi)]
            u = targets[t] - blocks[b, :2]
            agent = blocks[b, :2] - 47 * u / np.linalg.norm(u)
            rows.append(mpc.pack_state(agent[None], blocks[None], targets[None], np.array([[b, t]])))
    return np.concatenate(rows)


def test_gt_dynamics_frames_equal_env_rollout():
    init = mpc.initial_states([0, 1])  # scenes of env.reset(key(0)), env.reset(key(1)) for each assignment
    assert init.shape == (4 * N_PER, 14)
    backend = mpc.TwoBlockBackend()
    obs = backend.reset(init)
    hist = {k: obs[k][:, None] for k in mpc.OBS_KEYS}
    props = mpc.scripted_sampler()(None, hist, jax.random.key(3), K)
    assert props.shape == (4 * N_PER, K, 16, 2)
    dyn = mpc.gt_dynamics(lambda: backend.state)
    frames = np.asarray(dyn(hist, props, jax.random.key(0)))
    assert frames.shape == (4 * N_PER, K, 4, 96, 96, 3) and frames.dtype == np.uint8
    for k in (0, K - 1):
        backend.reset(init)
        seq = np.concatenate(
            [backend.step_chunk(np.asarray(props[:, k, i : i + 6]))[0]["pixels"] for i in (0, 6, 12)], 1
        )
        np.testing.assert_array_equal(frames[:, k], seq[:, [3, 7, 11, 15]])
    # the proposals differ (four modes of the scripted expert)
    assert len({np.asarray(props[0, k]).tobytes() for k in range(K)}) == K


def test_mpc_with_gt_dynamics_beats_base():
    res = mpc.evaluate_table(
        mpc.scripted_sampler(), init_states=_easy_states(N_PER), proposals=K, execute=6, max_steps=36
    )
    base, gt = res["table"]["base"]["avg"], res["table"]["base+gt"]["avg"]
    print(mpc.format_table(res))
    assert set(res["table"]) == {"base", "base+gt"}
    assert gt >= 0.75 and gt >= base + 0.25, res["table"]
    same = [(e["spec"], e["seed"]) for e in res["per_episode"]["base"]]
    assert same == [(e["spec"], e["seed"]) for e in res["per_episode"]["base+gt"]]


def test_model_action_steps():
    class C:
        n_future, actions_per_frame = 4, 4
        n_actions = 16

    np.testing.assert_array_equal(mpc.model_action_steps(C, 4), np.arange(16))

    class D:
        n_future, n_actions = 4, 8  # 2 actions per frame, frames every 4 steps: every other step

    np.testing.assert_array_equal(mpc.model_action_steps(D, 4), np.arange(0, 16, 2))


def test_uva_dynamics_end_to_end_with_a_tiny_model():
    from uva_jax.data.transforms import MinMaxNormalizer
    from uva_jax.models.uva import UVA

    cfg = tiny_model_config(image_size=96)  # 96x96 env frames, resized to the 32x32 VAE inside
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    norm = {"action": MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0]).to_dict()}
    # the tiny config's window: 4 observations, history frames {1, 3}, 2 future frames every 2 steps
    dyn = mpc.uva_dynamics(model, params, norm, n_obs_steps=4, frame_stride=2, frame_offset=1, num_steps=2, max_batch=4)
    assert dyn.frame_steps == (2, 4) and dyn.n_obs_steps == 4
    n, k = 2, 3
    rng = np.random.default_rng(0)
    hist = {
        "pixels": np.stack([np.asarray(_frame())] * 4)[None].repeat(n, 0),
        "agent_pos": rng.uniform(0, 512, (n, 4, 2)).astype(np.float32),
        "demand": np.zeros((n, 4, 2), np.int32),
    }
    actions = jnp.asarray(rng.uniform(0, 512, (n, k, 16, 2)), jnp.float32)
    frames = np.asarray(dyn(hist, actions, jax.random.key(1)))  # N*K = 6 rows in batches of 4
    assert frames.shape == (n, k, 2, 96, 96, 3) and np.isfinite(frames).all()
    assert 0.0 <= frames.min() and frames.max() <= 1.0
    pol = mpc.mpc_policy(mpc.random_sampler(), dyn, K=k)
    chunk = pol(None, hist, jax.random.key(2))
    assert chunk.shape == (n, 16, 2) and pol.last["rewards"].shape == (n, k)
    assert np.isfinite(pol.last["rewards"]).all()
    with pytest.raises(ValueError, match="history"):
        dyn({"pixels": hist["pixels"][:, :2]}, actions, jax.random.key(1))
    # a UVA base policy: K proposals per episode in one call (history encoded once), or via any runner policy
    from uva_jax.serving.policy import Policy

    base = Policy(model, params, norm, n_obs_steps=4, frame_stride=2, frame_offset=1, num_steps=2)
    for sampler in (mpc.uva_sampler(base, max_batch=4), mpc.policy_sampler(base.runner_policy(), 4)):
        props = np.asarray(sampler(None, hist, jax.random.key(3), k))
        assert props.shape == (n, k, cfg.n_actions, 2) and np.isfinite(props).all()
        assert not np.allclose(props[:, 0], props[:, 1])  # independent noise per proposal
    chunk = mpc.mpc_policy(mpc.uva_sampler(base), dyn, K=k)(None, hist, jax.random.key(4))
    assert chunk.shape == (n, cfg.n_actions, 2)


def test_cli_mpc_scripted_gt(tmp_path):
    from uva_jax.cli.eval import main

    out = tmp_path / "mpc"
    argv = ["mpc", "--base", "scripted", "--dynamics", "gt", "--episodes", str(N_PER), "--proposals", str(K)]
    argv += ["--max-steps", "12", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    res = json.loads((out / "mpc_table.json").read_text())
    assert set(res["table"]) == {"base", "base+gt"}
    for row in res["table"].values():
        assert set(row) == {*mpc.SPECS, "avg"} and all(0.0 <= v <= 1.0 for v in row.values())
    assert res["paper"]["base+gt"]["avg"] == 0.75 and res["settings"]["proposals"] == K
    assert len(res["per_episode"]["base+gt"]) == 4 * N_PER
    assert "R-R" in (out / "mpc_table.md").read_text()
    with pytest.raises(SystemExit):
        main(["mpc", "--base", "scripted", "--dynamics", "uva"])
