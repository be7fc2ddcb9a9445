"""Real-time chunking: the inpainting loop, the RTC policy wrapper and the delayed-inference runner."""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, perturb_heads, tiny_model_config

from uva_jax.data.transforms import MinMaxNormalizer
from uva_jax.evaluation.delay import evaluate_delayed, feasible
from uva_jax.evaluation.runner import RunnerConfig, evaluate
from uva_jax.models import diffusion as gd
from uva_jax.serving.policy import Policy, window_from_config
from uva_jax.serving.rtc import PREFIX_KEY, RTCPolicy, rtc_weights

NORM = MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0])


def test_inpaint_loop_weights_zero_is_plain_and_one_is_the_known_values():
    d = gd.make_diffusion(1000, "10")

    def model_fn(x, t):  # a toy eps model with a learned-range variance channel
        return jnp.concatenate([0.3 * x + 0.01 * t[..., None], jnp.zeros_like(x)], -1)

    noise = jax.random.normal(jax.random.key(0), (6, 2))
    key = jax.random.key(1)
    plain = gd.p_sample_loop(d, model_fn, noise, key, clip_denoised=True)
    known = jnp.full((6, 2), 0.25)
    zero = gd.p_sample_loop(d, model_fn, noise, key, clip_denoised=True, inpaint=(known, jnp.zeros((6, 1))))
    np.testing.assert_array_equal(np.asarray(zero), np.asarray(plain))
    w = jnp.array([1.0, 1.0, 0.5, 0.0, 0.0, 0.0])[:, None]
    part = gd.p_sample_loop(d, model_fn, noise, key, clip_denoised=True, inpaint=(known, w))
    np.testing.assert_allclose(np.asarray(part[:2]), 0.25, atol=1e-7)  # weight 1: exactly the known values
    np.testing.assert_array_equal(np.asarray(part[3:]), np.asarray(plain[3:]))  # rows are independent
    assert abs(float(part[2, 0]) - 0.25) < abs(float(plain[2, 0]) - 0.25)  # the soft row is pulled towards it
    with pytest.raises(ValueError, match="inpaint"):
        gd.p_sample_loop(d, model_fn, noise, key, inpaint=(jnp.zeros((5, 2)), jnp.zeros((5, 1))))


def test_rtc_weights():
    w = rtc_weights(8, 2, 3)
    assert w[:2].tolist() == [1.0, 1.0] and w[5:].tolist() == [0.0, 0.0, 0.0]
    assert 1.0 > w[2] > w[3] > w[4] > 0.0
    assert rtc_weights(8, 2, 3, n_prefix=3)[3:].sum() == 0.0  # nothing beyond what the prefix holds
    assert rtc_weights(4, 0, 0).sum() == 0.0
    with pytest.raises(ValueError, match="exceeds"):
        rtc_weights(4, 5, 0)


@pytest.fixture(scope="module")
def pol():
    from uva_jax.configs_io import load_config
    from uva_jax.models.uva import UVA

    model = UVA(tiny_model_config())
    params = perturb_heads(model.init(jax.random.key(0)), jax.random.key(1))
    window = window_from_config(load_config(str(ROOT / "configs/uva_pusht.py:tiny")))
    return Policy(model, params, {"action": NORM.to_dict()}, **window)


def frames(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_rtc_policy_prefix_delay_zero_and_cost(pol):
    h = pol.model.config.n_actions  # 4
    x = frames((3, 4, 32, 32, 3))
    plain = pol.infer({"pixels": x}, key=5)["actions"]
    prefix = np.random.default_rng(1).uniform(100, 400, (3, 3, 2)).astype(np.float32)
    # d = 0: the plain policy, with or without a prefix
    r0 = RTCPolicy(pol, delay=0, width=2)
    np.testing.assert_array_equal(r0.infer({"pixels": x, PREFIX_KEY: prefix}, key=5)["actions"], plain)
    np.testing.assert_array_equal(r0.infer({"pixels": x}, key=5)["actions"], plain)
    # d = 2, width 1: the first 2 actions are the prefix's, the 3rd is pulled towards it, the 4th is the plain one
    r2 = RTCPolicy(pol, delay=2, width=1)
    a = r2.infer({"pixels": x, PREFIX_KEY: prefix}, key=5)["actions"]
    assert a.shape == (3, h, 2)
    np.testing.assert_allclose(a[:, :2], prefix[:, :2], atol=1e-3)  # px (float32 normalise round trip)
    np.testing.assert_allclose(NORM.normalize(a[:, 3]), NORM.normalize(plain[:, 3]), atol=1e-5)
    w = rtc_weights(h, 2, 1, 3)[2]
    assert 0 < w < 1
    assert np.abs(a[:, 2] - prefix[:, 2]).sum() < 0.8 * np.abs(plain[:, 2] - prefix[:, 2]).sum()  # pulled towards it
    # unbatched request, and the server interface
    one = r2.infer({"pixels": x[0], PREFIX_KEY: prefix[0]}, key=5)["actions"]
    assert one.shape == (h, 2)
    np.testing.assert_allclose(one[:2], prefix[0, :2], atol=1e-3)
    assert r2.infer_batch({"pixels": x, PREFIX_KEY: prefix}, seed=5)["actions"].shape == (3, h, 2)
    # bad prefixes name the field and the expected shape
    for bad in (prefix[:, :1], prefix[:2], prefix[..., :1], np.full_like(prefix, np.nan)):
        with pytest.raises(ValueError, match=PREFIX_KEY):
            r2.infer({"pixels": x, PREFIX_KEY: bad}, key=5)
    with pytest.raises(ValueError, match="delay must be in"):
        RTCPolicy(pol, delay=h)
    # one jitted program whose cost is one policy call: the same FLOPs up to the blend (< 2 %)
    inputs, _ = pol.layout.prepare({"pixels": x})
    k = jax.random.key(5)
    full = np.concatenate([prefix, prefix[:, -1:]], 1)
    ww = np.broadcast_to(r2.weights(3), (3, h)).astype(np.float32)
    f_rtc = r2._fn.lower(pol._leaves, inputs, full, ww, k).compile().cost_analysis()
    f_pol = pol.compiled(inputs, k)[0].cost_analysis()
    f_rtc = f_rtc[0] if isinstance(f_rtc, list) else f_rtc
    f_pol = f_pol[0] if isinstance(f_pol, list) else f_pol
    assert f_pol["flops"] > 0 and abs(f_rtc["flops"] / f_pol["flops"] - 1) < 0.02


def test_rtc_metadata_requires_the_prefix_on_the_server(pol):
    from uva_jax.serving.server import spec_from_metadata

    m = RTCPolicy(pol, delay=2, width=1).metadata
    assert m["rtc"]["delay"] == 2 and m["rtc"]["execute_from"] == 2
    spec = spec_from_metadata(m)
    assert spec[PREFIX_KEY][0] == ((2, 3, 4), 2) and spec[PREFIX_KEY][1] == np.float32
    assert PREFIX_KEY not in spec_from_metadata(RTCPolicy(pol, delay=0).metadata)


def test_serve_flag_wraps_a_checkpoint_policy():
    from uva_jax.cli.serve import build_parser, load_policy

    ck = str(ROOT / "checkpoints/pusht_uva_tiny_cpu/checkpoints")
    args = build_parser().parse_args(["--checkpoint", ck, "--rtc-delay", "1", "--rtc-width", "1"])
    p = load_policy(args)
    assert isinstance(p, RTCPolicy) and p.delay == 1 and p.width == 1
    assert isinstance(load_policy(build_parser().parse_args(["--checkpoint", ck])), Policy)
    with pytest.raises(ValueError, match="needs --checkpoint"):
        load_policy(argparse.Namespace(export="x", checkpoint=None, rtc_delay=1, rtc_width=0))


class LineBackend:
    """1-D toy: the agent goes to its target (action[0]) at once; reward = clip(x / 100); success at x >= 100."""

    def reset(self, init_states, goals=None):
        self.x = np.asarray(init_states, np.float32)[:, 0].copy()
        self.done = np.zeros(len(self.x), bool)
        return self._obs()

    def _obs(self):
        n = len(self.x)
        return {"pixels": np.zeros((n, 2, 2, 3), np.uint8), "agent_pos": np.stack([self.x, np.zeros(n)], -1)}

    def step_chunk(self, actions):
        n, k = actions.shape[:2]
        seq, rew, done = [], np.zeros((n, k)), np.zeros((n, k), bool)
        for j in range(k):
            self.x = np.where(self.done, self.x, actions[:, j, 0])
            self.done |= self.x >= 100
            rew[:, j], done[:, j] = np.clip(self.x / 100, 0, 1), self.done
            seq.append(self._obs())
        return {key: np.stack([o[key] for o in seq], 1) for key in seq[0]}, rew, done, rew


def chunk_policy(calls, prefixes=None, delay=None, h=6):
    """Chunk c plans x = 10 c + j for its action j; records the agent position it saw."""

    def policy(params, hist, key, prefix=None):
        c = len(calls)
        calls.append(hist["agent_pos"][:, -1, 0].copy())
        if prefixes is not None:
            prefixes.append(None if prefix is None else prefix[..., 0].copy())
        return np.stack([np.full((2, h), 10.0 * c) + np.arange(h), np.zeros((2, h))], -1).astype(np.float32)

    if delay is not None:
        policy.rtc_delay = delay
    return policy


def test_delayed_runner_schemes_on_a_toy_line():
    cfg = RunnerConfig(n_obs_steps=2, n_action_steps=2, max_steps=12, n_video=0, progress=False)
    init = np.zeros((2, 5))
    # d = 0: every scheme is the plain runner
    ref = evaluate(LineBackend(), chunk_policy([]), None, init, jax.random.key(0), config=cfg)
    for scheme in ("sync", "naive", "rtc"):
        r = evaluate_delayed(
            LineBackend(), chunk_policy([], [], 0), None, init, jax.random.key(0), delay=0, scheme=scheme, config=cfg
        )
        np.testing.assert_array_equal(r.result.max_reward, ref.max_reward)
        np.testing.assert_array_equal(r.actions[0, :, 0], [0, 1, 10, 11, 20, 21, 30, 31, 40, 41, 50, 51])
    # sync, d = 2: hold the last target 2 steps, then the chunk's first 2 actions
    r = evaluate_delayed(
        LineBackend(), chunk_policy([]), None, init, jax.random.key(0), delay=2, scheme="sync", config=cfg
    )
    np.testing.assert_array_equal(r.actions[0, :, 0], [0, 0, 0, 1, 1, 1, 10, 11, 11, 11, 20, 21])
    assert r.period == 4
    # naive, d = 1: call every 2 steps; while call c runs, chunk c-1's action 2; then chunk c from action 1
    calls: list = []
    r = evaluate_delayed(
        LineBackend(), chunk_policy(calls), None, init, jax.random.key(0), delay=1, scheme="naive", config=cfg
    )
    np.testing.assert_array_equal(r.actions[0, :, 0], [0, 1, 2, 11, 12, 21, 22, 31, 32, 41, 42, 51])
    np.testing.assert_array_equal([c[0] for c in calls[:3]], [0, 1, 11])  # observed at the call's start
    # switch jumps: chunk c's action 1 after chunk c-1's action 2 = 10 c + 1 - (10 (c-1) + 2) = 9
    assert r.boundary_jump_px == pytest.approx(9.0) and r.step_jump_px == pytest.approx(1.0)
    # rtc, d = 1: the prefix is what runs meanwhile, then the rest of the old plan
    prefixes: list = []
    r = evaluate_delayed(
        LineBackend(), chunk_policy([], prefixes, 1), None, init, jax.random.key(0), delay=1, scheme="rtc", config=cfg
    )
    assert prefixes[0][0].tolist() == [0.0]  # the held start position
    assert prefixes[1][0].tolist() == [2, 3, 4, 5]  # chunk 0 from action 2 on
    with pytest.raises(ValueError, match="built for delay"):
        evaluate_delayed(
            LineBackend(), chunk_policy([], [], 2), None, init, jax.random.key(0), delay=1, scheme="rtc", config=cfg
        )
    with pytest.raises(ValueError, match="needs an RTC policy"):
        evaluate_delayed(
            LineBackend(), chunk_policy([]), None, init, jax.random.key(0), delay=1, scheme="rtc", config=cfg
        )
    # a delay at least the chunk's length cannot run asynchronously (the chunk arrives in the past)
    assert feasible("naive", 6, 2, 6) and feasible("sync", 6, 2, 6) is None and feasible("rtc", 3, 2, 6) is None


def test_rtc_over_the_websocket_server(pol):
    """uva-serve's path: the server derives its input spec from the RTC metadata, so the prefix is
    required, checked and batched with the frames; the reply starts with the prefix."""
    from uva_jax.serving.client import WebsocketClientPolicy
    from uva_jax.serving.server import PolicyServer, spec_from_metadata

    rtc = RTCPolicy(pol, delay=1, width=1)
    srv = PolicyServer(
        rtc, host="127.0.0.1", port=0, seed=3, input_spec=spec_from_metadata(rtc.metadata), max_wait_ms=1.0
    ).start()
    try:
        with WebsocketClientPolicy("127.0.0.1", srv.port, timeout=120) as client:
            assert client.get_server_metadata()["rtc"]["delay"] == 1
            x = frames((4, 32, 32, 3), seed=2)
            prefix = np.array([[200.0, 300.0], [210.0, 310.0], [220.0, 320.0]], np.float32)
            out = client.infer({"pixels": x, PREFIX_KEY: prefix})
            assert out["actions"].shape == (pol.model.config.n_actions, 2)
            np.testing.assert_allclose(out["actions"][0], prefix[0], atol=1e-3)
            with pytest.raises(Exception, match=PREFIX_KEY):  # the prefix is required in RTC mode
                client.infer({"pixels": x})
    finally:
        srv.stop()
