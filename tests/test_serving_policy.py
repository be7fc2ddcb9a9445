"""Serving Policy / StreamingPolicy on the tiny config (CPU): shapes, history-frame selection,
unbatched requests, input errors, determinism, key forms, streaming == stateless."""

import jax
import numpy as np
import pytest
from conftest import ROOT, perturb_heads, tiny_model_config

from uva_jax.data.transforms import MinMaxNormalizer
from uva_jax.serving.exported import ObsLayout
from uva_jax.serving.policy import (
    Policy,
    StreamingPolicy,
    enable_compilation_cache,
    host_key_data,
    window_from_config,
)

NORM = MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0])  # PushT-like env units


@pytest.fixture(scope="module")
def setup():
    from uva_jax.configs_io import load_config
    from uva_jax.models.uva import UVA

    cfg = tiny_model_config()
    model = UVA(cfg)
    params = perturb_heads(model.init(jax.random.key(0)), jax.random.key(1))
    window = window_from_config(load_config(str(ROOT / "configs/uva_pusht.py:tiny")))
    assert {k: window[k] for k in ("n_obs_steps", "frame_stride", "frame_offset")} == {
        "n_obs_steps": 4,
        "frame_stride": 2,
        "frame_offset": 1,
    }
    pol = Policy(model, params, {"action": NORM.to_dict()}, **window)
    return model, params, pol


def frames(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def close(a, b, tol=1e-5):
    """Compare env-unit actions on the model's normalised scale."""
    np.testing.assert_allclose(NORM.normalize(a), NORM.normalize(b), atol=tol, rtol=0)


def test_infer_shapes_selection_unnormalisation_and_determinism(setup):
    model, params, pol = setup
    cfg = model.config
    x = frames((2, 4, 32, 32, 3))
    out = pol.infer({"pixels": x, "agent_pos": np.zeros((2, 4, 2))}, key=7)  # extra keys are ignored
    a = out["actions"]
    assert a.shape == (2, cfg.n_actions, cfg.act_dim) and a.dtype == np.float32
    assert out["timing"]["compile_ms"] > 0 and out["timing"]["batch_size"] == 2
    # the model sees frames frame_offset + k * frame_stride = {1, 3} of the 4-step history
    assert pol.layout.history_indices == (1, 3)
    sample = jax.jit(lambda p, f, k: model.sample_actions(p, {"history_frames": f}, k))
    ref = NORM.unnormalize(np.asarray(sample(params, x[:, [1, 3]], jax.random.key(7))))
    close(a, ref, 1e-6)
    # already-selected history (T = n_history) gives the same actions; the program is reused
    again = pol.infer({"pixels": x[:, [1, 3]]}, key=7)
    np.testing.assert_array_equal(again["actions"], a)
    assert "compile_ms" not in again["timing"]
    # frames that the model does not see do not matter
    y = x.copy()
    y[:, [0, 2]] = 0
    np.testing.assert_array_equal(pol.infer({"pixels": y}, key=7)["actions"], a)
    # determinism and key forms: int seed == typed key == raw key data; another key differs
    np.testing.assert_array_equal(pol.infer({"pixels": x}, key=jax.random.key(7))["actions"], a)
    np.testing.assert_array_equal(pol.infer({"pixels": x}, key=jax.random.key_data(jax.random.key(7)))["actions"], a)
    assert np.abs(pol.infer({"pixels": x}, key=8)["actions"] - a).max() > 1e-3
    # the server / ExportedPolicy interface
    np.testing.assert_array_equal(pol.infer_batch({"pixels": x}, seed=7)["actions"], a)
    with pytest.raises(ValueError, match="infer_batch expects a batch"):
        pol.infer_batch({"pixels": x[0]}, seed=7)
    # key=None: fresh keys per call
    r1, r2 = pol.infer({"pixels": x})["actions"], pol.infer({"pixels": x})["actions"]
    assert np.abs(r1 - r2).max() > 1e-3


def test_runner_adapter_matches_uva_policy(setup):
    from uva_jax.evaluation.policies import uva_policy

    model, params, pol = setup
    hist = {"pixels": frames((3, 4, 32, 32, 3), seed=4), "agent_pos": np.zeros((3, 4, 2), np.float32)}
    key = jax.random.fold_in(jax.random.key(2), 1)
    ref = uva_policy(model, NORM, n_obs_steps=4, frame_stride=2, frame_offset=1)(params, hist, key)
    close(pol.runner_policy()(None, hist, key), ref, 1e-6)


def test_unbatched_request(setup):
    _, _, pol = setup
    x = frames((1, 4, 32, 32, 3), seed=1)
    batched = pol.infer({"pixels": x}, key=3)["actions"]
    single = pol.infer({"pixels": x[0]}, key=3)["actions"]
    assert single.shape == batched.shape[1:]
    np.testing.assert_array_equal(single, batched[0])


@pytest.mark.parametrize(
    "bad, words",
    [
        ({"pixels": np.zeros((2, 4, 32, 32, 3), np.float32)}, ["'pixels'", "uint8", "float32"]),
        ({"pixels": np.zeros((2, 3, 32, 32, 3), np.uint8)}, ["'pixels'", "T = 2 or 4", "(2, 3, 32, 32, 3)"]),
        ({"pixels": np.zeros((2, 4, 28, 28, 3), np.uint8)}, ["'pixels'", "(B, T, 32, 32, 3)", "(2, 4, 28, 28, 3)"]),
        ({"pixels": np.zeros((32, 32, 3), np.uint8)}, ["'pixels'", "(32, 32, 3)"]),
        ({"image": np.zeros((2, 4, 32, 32, 3), np.uint8)}, ["missing 'pixels'", "image"]),
    ],
)
def test_bad_inputs_name_key_expected_and_got(setup, bad, words):
    _, _, pol = setup
    with pytest.raises(ValueError) as e:
        pol.infer(bad, key=0)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_extra_inputs_checked_for_shape_dtype_and_nan():
    lay = ObsLayout(n_obs_steps=4, history_indices=(1, 3), image_size=8, extras=(("text", (5,)),))
    px = np.zeros((2, 4, 8, 8, 3), np.uint8)
    inputs, batched = lay.prepare({"pixels": px, "text": np.ones((2, 5), np.float64)})
    assert batched and inputs["history_frames"].shape == (2, 2, 8, 8, 3) and inputs["text"].dtype == np.float32
    inputs, batched = lay.prepare({"pixels": px[0], "text": np.ones(5, np.float32)})
    assert not batched and inputs["text"].shape == (1, 5)
    with pytest.raises(ValueError, match=r"obs\['text'\]: expected shape \(B, 5\) float32; got shape \(2, 4\)"):
        lay.prepare({"pixels": px, "text": np.ones((2, 4), np.float32)})
    with pytest.raises(ValueError, match=r"obs\['text'\]: contains NaN"):
        lay.prepare({"pixels": px, "text": np.full((2, 5), np.nan, np.float32)})
    with pytest.raises(ValueError, match=r"obs\['text'\]: expected a float32 array"):
        lay.prepare({"pixels": px, "text": np.ones((2, 5), np.int32)})
    with pytest.raises(ValueError, match="missing 'text'"):
        lay.prepare({"pixels": px})


def test_streaming_equals_stateless_and_encodes_only_new_frames(setup):
    _, _, pol = setup
    sp = StreamingPolicy(pol)
    seq = frames((11, 3, 32, 32, 3), seed=2)
    encoded = {}
    for t, f in enumerate(seq):
        sp.push(f)
        if t in (0, 1, 4, 6, 8, 10):  # at reset (padded history), then every 2 env steps
            out = sp.infer(key=t)
            ref = pol.infer({"pixels": sp.history()}, key=t)["actions"]
            close(out["actions"], ref)
            encoded[t] = out["timing"]["encoded_frames"]
    # history {t-2, t} (clamped at 0): a call 2 steps after the last one reuses frame t-2
    assert encoded == {0: 1, 1: 1, 4: 2, 6: 1, 8: 1, 10: 1}
    assert sorted(sp._moments) == [8, 10] and sorted(sp._frames) == [7, 8, 9, 10]
    # window of the stateless equivalent: the last n_obs_steps frames
    np.testing.assert_array_equal(sp.history(), seq[7:11].transpose(1, 0, 2, 3, 4))
    sp.reset()
    sp.push(seq[0, 0])  # unbatched
    one = sp.infer(key=0)["actions"]
    close(one, pol.infer({"pixels": np.stack([seq[0, 0]] * 4)}, key=0)["actions"])
    with pytest.raises(ValueError, match="as the earlier pushes"):
        sp.push(seq[1])
    with pytest.raises(ValueError, match=r"frame: expected shape"):
        sp.push(np.zeros((32, 32, 3), np.float32))


def test_streaming_runner_policy_equals_stateless_and_encodes_only_new_frames(setup):
    """The runner's protocol: the history shifts by n_action_steps between calls (a reset history
    repeats the first frame); anything else resets the stream, so actions always equal the
    stateless runner policy's."""
    _, _, pol = setup
    sp = StreamingPolicy(pol)
    run, ref = sp.runner_policy(), pol.runner_policy()
    n = pol.n_action_steps
    assert n == 2
    seq = frames((9, 3, 32, 32, 3), seed=5)
    hist = np.repeat(seq[0][:, None], 4, axis=1)
    encoded = []
    for c in range(4):
        key = jax.random.fold_in(jax.random.key(3), c)
        close(run(None, {"pixels": hist}, key), ref(None, {"pixels": hist}, key))
        encoded.append(sp.last_encoded)
        hist = np.concatenate([hist, seq[1 + 2 * c : 3 + 2 * c].transpose(1, 0, 2, 3, 4)], axis=1)[:, -4:]
    # model frames {1, 3} of 4: at reset both (the same frame, two env-step indices), then one new per call
    assert encoded == [2, 1, 1, 1]
    other = frames((3, 4, 32, 32, 3), seed=6)  # not a shift of the last history: a new stream
    key = jax.random.key(9)
    close(run(None, {"pixels": other}, key), ref(None, {"pixels": other}, key))
    assert sp.last_encoded == 2
    with pytest.raises(ValueError, match=r"n_obs_steps = 4"):
        run(None, {"pixels": other[:, :2]}, key)


def _shifted_histories(seed: int, calls: int = 4):
    """(call, key, history) as the runner feeds a policy of n_obs_steps 4 / n_action_steps 2: a
    reset history repeating the first frame, then shifted by 2 new frames per call."""
    seq = frames((9, 3, 32, 32, 3), seed=seed)
    hist = np.repeat(seq[0][:, None], 4, axis=1)
    for c in range(calls):
        yield c, jax.random.fold_in(jax.random.key(4), c), hist
        hist = np.concatenate([hist, seq[1 + 2 * c : 3 + 2 * c].transpose(1, 0, 2, 3, 4)], axis=1)[:, -4:]


def test_runner_policies_on_a_device_history_equal_the_host_path(setup):
    """The MJX runner may keep its history on the device (jax arrays): the stateless and the
    streaming runner policies then give the host path's actions, the streaming one still encodes
    only new frames (its continuation check runs on the device), and a device stream followed by
    a host history starts over."""
    _, _, pol = setup
    sp = StreamingPolicy(pol)
    run, ref = sp.runner_policy(), pol.runner_policy()
    assert run.accepts_device_arrays and ref.accepts_device_arrays
    encoded = []
    for _c, key, hist in _shifted_histories(seed=7):
        want = ref(None, {"pixels": hist}, key)
        close(ref(None, {"pixels": jax.numpy.asarray(hist)}, key), want)
        close(run(None, {"pixels": jax.numpy.asarray(hist)}, key), want)
        encoded.append(sp.last_encoded)
        np.testing.assert_array_equal(sp.history(), hist)
    assert encoded == [2, 1, 1, 1]
    key = jax.random.key(11)
    other = frames((3, 4, 32, 32, 3), seed=8)
    close(run(None, {"pixels": jax.numpy.asarray(other)}, key), ref(None, {"pixels": other}, key))
    assert sp.last_encoded == 2
    close(run(None, {"pixels": other}, key), ref(None, {"pixels": other}, key))  # host history: starts over
    assert sp.last_encoded == 2
    with pytest.raises(ValueError, match=r"obs\['pixels'\]: expected shape.*\(3, 4, 32, 32, 1\)"):
        pol.infer({"pixels": jax.numpy.zeros((3, 4, 32, 32, 1), jax.numpy.uint8)})
    with pytest.raises(ValueError, match=r"\(B, 4, 32, 32, 3\) uint8.*float32"):
        run(None, {"pixels": jax.numpy.zeros((3, 4, 32, 32, 3), jax.numpy.float32)}, key)


def test_device_calls_leave_actions_on_the_device_and_trust_the_runner(setup):
    """The pipelined runner's ``device_call``: the same actions as the runner policy's call, as
    device arrays; the streaming one takes the runner's ``continues`` (env steps moved on) instead
    of its device-side check, encoding only new frames, and starts over without it."""
    _, _, pol = setup
    sp = StreamingPolicy(pol)
    run, ref = sp.runner_policy(), pol.runner_policy()
    encoded = []
    for c, key, hist in _shifted_histories(seed=7):
        want = ref(None, {"pixels": hist}, key)
        got_ref = ref.device_call({"pixels": jax.numpy.asarray(hist)}, key)
        got = run.device_call({"pixels": jax.numpy.asarray(hist)}, key, None if c == 0 else 2)
        assert isinstance(got, jax.Array) and isinstance(got_ref, jax.Array)
        close(np.asarray(got_ref), want)
        close(np.asarray(got), want)
        encoded.append(sp.last_encoded)
    assert encoded == [2, 1, 1, 1]
    key = jax.random.key(12)
    other = frames((3, 4, 32, 32, 3), seed=9)  # the runner says: not a continuation (3 steps moved on)
    close(np.asarray(run.device_call({"pixels": jax.numpy.asarray(other)}, key, 3)), ref(None, {"pixels": other}, key))
    assert sp.last_encoded == 2


def test_enable_compilation_cache(tmp_path):
    old = jax.config.jax_compilation_cache_dir
    try:
        path = enable_compilation_cache(tmp_path / "xla")
        assert jax.config.jax_compilation_cache_dir == path and (tmp_path / "xla").is_dir()
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


def test_bf16_policy_holds_cast_params_and_matches_in_program_cast(setup):
    """A bf16 Policy casts its params once (UVA.compute_params); its actions equal the model
    sampled on the float32 params, whose programs cast them per call; reassigning casts again."""
    model, params, _ = setup
    window = dict(n_obs_steps=4, frame_stride=2, frame_offset=1)
    pol = Policy(model, params, {"action": NORM}, dtype="bfloat16", **window)
    held = {x.dtype for x in jax.tree.leaves(pol.params) if jax.numpy.issubdtype(x.dtype, jax.numpy.floating)}
    assert held == {jax.numpy.dtype("bfloat16")}
    x = frames((2, 4, 32, 32, 3), seed=3)
    sample = jax.jit(lambda p, f, k: pol.model.sample_actions(p, {"history_frames": f}, k))
    ref = NORM.unnormalize(np.asarray(sample(params, x[:, [1, 3]], jax.random.key(5))))
    a = pol.infer({"pixels": x}, key=5)["actions"]
    np.testing.assert_array_equal(NORM.normalize(a), NORM.normalize(ref))
    pol.params = params  # e.g. uva-eval --all-checkpoints swapping checkpoints
    assert {x.dtype for x in jax.tree.leaves(pol.params["trunk"])} == {jax.numpy.dtype("bfloat16")}
    np.testing.assert_array_equal(pol.infer({"pixels": x}, key=5)["actions"], a)
    # float32 policies keep the float32 params (no copy)
    assert jax.tree.leaves(Policy(model, params, {"action": NORM}, **window).params)[0].dtype == np.float32


def test_host_key_data_is_the_device_key_data():
    """Int seeds become key data on the host, equal to ``jax.random.key(seed)``'s (no device
    program per call); typed keys and device arrays are left to ``as_key``."""
    for seed in (0, 1, 7, 123456, 2**31 - 1, 2**31, 2**32 - 1, 2**33 + 5, -1, -5, np.int64(9)):
        got = host_key_data(seed)
        assert got is not None and got.dtype == np.uint32
        np.testing.assert_array_equal(got, np.asarray(jax.random.key_data(jax.random.key(seed))), err_msg=str(seed))
    raw = np.array([3, 4], np.uint32)
    assert host_key_data(raw) is raw
    assert host_key_data(jax.random.key(0)) is None and host_key_data(True) is None
    assert host_key_data(np.zeros(3, np.uint32)) is None
