"""Checkpoint wrapper: round trips, cross-mesh restore, keep policy, corruption fallback, grain
iterator state, async saves, readable mismatch errors (tiny pytrees on 8 simulated CPU devices)."""

import logging
import os

import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from uva_jax.training import checkpoints as ckpt
from uva_jax.utils.checkpoints import CheckpointError, CheckpointManager, CheckpointMismatchError

LOGGER = "uva_jax.utils.checkpoints"


def make_params(scale: float = 1.0):
    return {
        "dense": {"kernel": jnp.arange(32.0).reshape(8, 4) * scale, "bias": jnp.linspace(-1, 1, 4) * scale},
        "emb": (jnp.arange(16.0).reshape(8, 2) * scale).astype(jnp.bfloat16),
    }


def make_state(scale: float = 1.0):
    params = make_params(scale)
    opt_state = optax.adam(1e-3).init(params)  # namedtuples inside
    return {
        "step": jnp.int32(7),
        "params": params,
        "ema": jax.tree.map(lambda x: x + 1, params),
        "opt_state": opt_state,
        "rng": jax.random.key(42),  # typed key: stored as key_data, re-wrapped on restore
        "rng_raw": jax.random.key_data(jax.random.key(3)),  # legacy raw uint32 key
        "counts": jnp.arange(8, dtype=jnp.int32),
    }


def abstract(tree, sharding_fn):
    """Abstract target: ShapeDtypeStructs with the sharding sharding_fn(leaf)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding_fn(x)), tree)


def mesh_sharding(mesh, axis="fsdp"):
    def fn(x):
        if x.ndim >= 1 and x.shape[0] % mesh.shape[axis] == 0:
            return NamedSharding(mesh, P(axis))
        return NamedSharding(mesh, P())

    return fn


def single(x=None):
    # jax >= 0.12 deprecates constructing jax.sharding.SingleDeviceSharding directly
    make = getattr(jax.sharding, "make_single_device_sharding", None) or jax.sharding.SingleDeviceSharding
    return make(jax.devices()[0])


def assert_bitwise_equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        if ckpt._is_key(x) or ckpt._is_key(y):
            assert x.dtype == y.dtype
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


@pytest.fixture
def mesh8():
    return jax.make_mesh((8,), ("fsdp",), axis_types=(jax.sharding.AxisType.Auto,))


def test_round_trip_state_params_meta(tmp_path):
    d = tmp_path / "does" / "not" / "exist"
    state = make_state()
    ema = state["ema"]
    meta = {"config": {"lr": 1e-3, "name": "tiny"}, "norm": {"min": np.array([-1.0, 0.5]), "max": np.float32(2)}}
    with CheckpointManager(d, save_every=10, async_save=False) as m:
        assert m.latest_step() is None and m.all_steps() == []
        assert not m.should_save(5) and m.should_save(20)
        assert m.save(5, state=state) is False  # not a save step
        assert m.save(20, state=state, params=ema, meta=meta) is True
        assert m.save(20, state=state, force=True) is False  # exists: not overwritten
    assert d.is_dir()
    m = CheckpointManager(d, save_every=10)
    assert m.latest_step() == 20 and m.all_steps() == [20]
    r = m.restore(state=abstract(state, single), params=abstract(ema, single))
    m.close()
    assert r.step == 20
    assert_bitwise_equal(r.state, state)
    assert_bitwise_equal(r.params, ema)
    assert r.state["rng"].dtype == state["rng"].dtype
    assert isinstance(r.state["opt_state"][0], optax.ScaleByAdamState)
    want_meta = {"config": {"lr": 1e-3, "name": "tiny"}, "norm": {"min": [-1.0, 0.5], "max": 2.0}}
    assert r.meta == want_meta
    assert ckpt.read_meta(d) == want_meta and ckpt.read_meta(d / "20") == want_meta
    with CheckpointManager(d, save_every=10) as m:
        m.save(30, state=state)  # no meta
    assert ckpt.read_meta(d) == {}

    # params alone, from the manager dir (latest step) or the step dir; numpy when no target
    host = ckpt.restore_params(d / "20")
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(host))
    assert_bitwise_equal(host, jax.tree.map(np.asarray, ema))
    on_dev = ckpt.restore_params(d / "20", abstract(ema, single))
    assert_bitwise_equal(on_dev, ema)
    on_dev = ckpt.restore_params(d, abstract(ema, single))  # manager dir: step 30 has no params -> 20
    assert_bitwise_equal(on_dev, ema)
    with pytest.raises(CheckpointError):
        ckpt.restore_params(tmp_path / "nothing-here")


def test_restore_without_checkpoints_raises(tmp_path):
    with CheckpointManager(tmp_path, save_every=1) as m:
        assert m.latest_step() is None
        with pytest.raises(CheckpointError, match="no checkpoints"):
            m.restore(state={"a": jax.ShapeDtypeStruct((2,), jnp.float32, sharding=single())})
        with pytest.raises(CheckpointError, match=str(tmp_path / "3")):
            m.restore(3, state={"a": jax.ShapeDtypeStruct((2,), jnp.float32, sharding=single())})


@pytest.mark.parametrize("direction", ["8->1", "1->8", "2x4->8"])
def test_cross_mesh_restore(tmp_path, mesh8, direction):
    mesh24 = jax.make_mesh((2, 4), ("data", "fsdp"), axis_types=(jax.sharding.AxisType.Auto,) * 2)
    save_fn, restore_fn = {
        "8->1": (mesh_sharding(mesh8), single),
        "1->8": (single, mesh_sharding(mesh8)),
        "2x4->8": (mesh_sharding(mesh24), mesh_sharding(mesh8)),
    }[direction]
    state = make_state()
    placed = jax.tree.map(lambda x: jax.device_put(x, save_fn(x)), state)
    if direction != "1->8":
        assert len(placed["params"]["dense"]["kernel"].sharding.device_set) > 1
    with CheckpointManager(tmp_path, save_every=1) as m:
        m.save(1, state=placed, params=placed["ema"])
    target = abstract(state, restore_fn)
    with CheckpointManager(tmp_path, save_every=1) as m:
        r = m.restore(state=target, params=target["ema"])
    assert_bitwise_equal(r.state, state)
    for got, want in zip(jax.tree.leaves(r.state), jax.tree.leaves(target), strict=True):
        assert got.sharding.is_equivalent_to(want.sharding, want.ndim), (got.sharding, want.sharding)
    kernel = r.params["dense"]["kernel"]
    assert kernel.sharding.is_equivalent_to(target["ema"]["dense"]["kernel"].sharding, 2)


@pytest.mark.parametrize("new_policy", [True, False], ids=["preservation_policy", "max_to_keep"])
def test_keep_policy(tmp_path, monkeypatch, new_policy):
    if new_policy and not ckpt.HAS_PRESERVATION_POLICY:
        pytest.skip("installed orbax has no preservation policies")
    monkeypatch.setattr(ckpt, "HAS_PRESERVATION_POLICY", new_policy)
    state = {"x": jnp.zeros((4,))}
    with CheckpointManager(tmp_path, save_every=1, keep_last=2, keep_every=5) as m:
        for step in range(1, 11):
            assert m.save(step, state={"x": state["x"] + step})
    with CheckpointManager(tmp_path, save_every=1, keep_last=2, keep_every=5) as m:
        assert m.all_steps() == [5, 9, 10]
    assert sorted(int(p.name) for p in tmp_path.iterdir() if p.name.isdigit()) == [5, 9, 10]


def _truncate_data_files(item_dir):
    n = 0
    for root, _, files in os.walk(item_dir):
        for f in files:
            if os.sep + "d" in root:  # array chunk files (ocdbt data)
                with open(os.path.join(root, f), "r+b") as fh:
                    fh.truncate(os.path.getsize(os.path.join(root, f)) // 2)
                n += 1
    assert n > 0


# a failed tensorstore read leaves orbax futures whose callbacks hit a closed event loop (harmless noise)
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate", "delete_metadata", "empty_step_dir"])
def test_corrupt_latest_falls_back(tmp_path, caplog, damage):
    state = make_state()
    with CheckpointManager(tmp_path, save_every=1, keep_last=5, async_save=False) as m:
        m.save(1, state=state, meta={"step": 1})
        m.save(2, state=jax.tree.map(lambda x: x, state), meta={"step": 2})
    bad, fallback = tmp_path / "2", 1
    if damage == "truncate":
        _truncate_data_files(bad / "state")
    elif damage == "delete_metadata":
        (bad / "state" / "_METADATA").unlink()
    else:  # a committed-looking but empty step directory
        bad, fallback = tmp_path / "3", 2
        bad.mkdir()
    target = abstract(state, single)
    m = CheckpointManager(tmp_path, save_every=1, keep_last=5)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        r = m.restore(state=target)
    assert r.step == fallback and r.meta == {"step": fallback}
    assert_bitwise_equal(r.state, state)
    warned = [rec.getMessage() for rec in caplog.records if rec.name == LOGGER and rec.levelno == logging.WARNING]
    assert any(str(bad) in msg for msg in warned), warned
    with pytest.raises(CheckpointError, match=str(bad)):
        m.restore(int(bad.name), state=target)
    # the unreadable step found by restore() may be written again when training gets there
    assert m.save(int(bad.name), state=state, meta={"step": "again"})
    m.wait()
    assert m.restore(state=target).meta == {"step": "again"}
    m.close()


def test_all_steps_unreadable_lists_tried(tmp_path):
    state = {"x": jnp.ones((4,))}
    with CheckpointManager(tmp_path, save_every=1, async_save=False) as m:
        m.save(1, state=state)
        m.save(2, state=state)
    for s in ("1", "2"):
        (tmp_path / s / "state" / "_METADATA").unlink()
    with CheckpointManager(tmp_path, save_every=1) as m, pytest.raises(CheckpointError) as e:
        m.restore(state=abstract(state, single))
    assert str(tmp_path / "1") in str(e.value) and str(tmp_path / "2") in str(e.value)


def test_interrupted_save_is_not_a_step(tmp_path):
    with CheckpointManager(tmp_path, save_every=1) as m:
        m.save(1, state={"x": jnp.ones((4,))})
    # what a killed async save leaves behind: orbax's temporary directory, never renamed
    partial = tmp_path / "2.orbax-checkpoint-tmp-1234567"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "_METADATA").write_text("{trunc")
    with CheckpointManager(tmp_path, save_every=1) as m:
        assert m.all_steps() == [1] and m.latest_step() == 1
        assert m.restore(state=abstract({"x": jnp.ones((4,))}, single)).step == 1


def grain_iter():
    return iter(grain.MapDataset.range(100).seed(0).shuffle().batch(4).to_iter_dataset())


@pytest.mark.parametrize("grain_handler", [True, False], ids=["grain_handler", "json_fallback"])
def test_grain_iterator_state(tmp_path, monkeypatch, grain_handler):
    if grain_handler and not ckpt.HAS_GRAIN_HANDLER:
        pytest.skip("grain's orbax handler unavailable")
    monkeypatch.setattr(ckpt, "HAS_GRAIN_HANDLER", grain_handler)
    it = grain_iter()
    for _ in range(7):
        next(it)
    state = {"x": jnp.ones((2,))}
    m = CheckpointManager(tmp_path, save_every=1, async_save=True)
    assert m.save(7, state=state, data_iter=it)
    expected = [next(it) for _ in range(5)]  # the iterator moves on while the save is in flight
    m.close()
    it2 = grain_iter()
    with CheckpointManager(tmp_path, save_every=1) as m:
        m.restore(state=abstract(state, single), data_iter=it2)
    got = [next(it2) for _ in range(5)]
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(next(grain_iter()), expected[0])  # i.e. the state really was restored


def test_async_save_then_close(tmp_path, mesh8):
    big = {"w": jax.device_put(jnp.zeros((1024, 256)), NamedSharding(mesh8, P("fsdp")))}
    m = CheckpointManager(tmp_path, save_every=1, keep_last=3, async_save=True)
    for step in (1, 2, 3):
        assert m.save(step, state={"w": big["w"] + step}, params={"w": big["w"] - step}, meta={"s": step})
    m.close()  # no wait() before: close() must flush the in-flight save
    with CheckpointManager(tmp_path, save_every=1, keep_last=3) as m:
        assert m.all_steps() == [1, 2, 3]
        for step in (1, 2, 3):
            r = m.restore(step, state=abstract(big, single), params=abstract(big, single))
            assert float(r.state["w"][0, 0]) == step and float(r.params["w"][-1, -1]) == -step
            assert r.meta == {"s": step}


def test_tree_mismatch_names_keys(tmp_path):
    state = make_state()
    with CheckpointManager(tmp_path, save_every=1, async_save=False) as m:
        m.save(1, state=state)
        m.save(2, state=state)
    extra = dict(state, new_head={"kernel": jnp.zeros((3, 3))})
    wrong_shape = dict(state, params=dict(state["params"], dense={"kernel": jnp.zeros((8, 5)), "bias": jnp.zeros(4)}))
    missing = {k: v for k, v in state.items() if k != "counts"}
    with CheckpointManager(tmp_path, save_every=1) as m:
        with pytest.raises(CheckpointMismatchError, match=r"new_head/kernel \(3, 3\)"):
            m.restore(state=abstract(extra, single))  # step=None: no fallback for a mismatch
        with pytest.raises(CheckpointError, match=r"params/dense/kernel \(8, 4\) vs \(8, 5\)"):
            m.restore(2, state=abstract(wrong_shape, single))
        with pytest.raises(CheckpointMismatchError, match=r"in the checkpoint but not in the target: counts"):
            m.restore(1, state=abstract(missing, single))
    with pytest.raises(CheckpointMismatchError, match="new_head"):
        ckpt.restore_params(tmp_path, abstract(extra, single), item="state")
