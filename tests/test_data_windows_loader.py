"""Windows with the official sampler semantics, normalisation, augmentation and the grain loader."""

import dataclasses

import numpy as np
import pytest

from uva_jax.data.loader import LoaderConfig, WindowSource, make_loader
from uva_jax.data.transforms import AugmentConfig, MinMaxNormalizer, augment_clip
from uva_jax.data.windows import WindowSpec, extract_window, window_starts


def episode(n, act=True, seed=0):
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, 8, 8, 3), np.uint8)
    frames[:, 0, 0, 0] = np.arange(n)  # the step index, readable back from a frame
    ep = {"frames": frames, "length": n, "agent_pos": rng.uniform(0, 512, (n, 2)).astype(np.float32)}
    if act:
        ep["actions"] = np.stack([np.arange(n), -np.arange(n)], -1).astype(np.float32)
    return ep


def dp_reference_window(ep, start, horizon):
    """Diffusion Policy's create_indices + sample_sequence padding, written independently."""
    n = ep["length"]
    buffer_start, buffer_end = max(start, 0), min(start + horizon, n)
    pre, post = buffer_start - start, (start + horizon) - buffer_end
    idx = [buffer_start] * pre + list(range(buffer_start, buffer_end)) + [buffer_end - 1] * post
    return np.asarray(idx)


def test_official_layout():
    spec = WindowSpec()
    assert spec.frame_indices.tolist() == [3, 7, 11, 15, 19, 23, 27, 31]
    assert spec.action_indices.tolist() == list(range(15, 31))
    assert WindowSpec(shift_action=False).action_indices.tolist() == list(range(16, 32))
    with pytest.raises(ValueError, match="horizon"):
        WindowSpec(horizon=20)


def test_windows_equal_direct_computation_with_edge_padding():
    spec = WindowSpec()
    eps = [episode(40), episode(33), episode(20)]  # 20 < horizon - pads: no window at all
    idx = window_starts([e["length"] for e in eps], spec)
    assert idx[:, 1].min() == -1 and set(idx[:, 0].tolist()) == {0, 1}
    assert (idx[:, 0] == 0).sum() == 40 - 32 + 7 + 1 + 1
    rng = np.random.default_rng(0)
    for k in rng.integers(0, len(idx), 25).tolist() + [0, len(idx) - 1]:
        e, s = idx[k]
        ref = dp_reference_window(eps[e], s, spec.horizon)
        w = extract_window(eps[e], s, spec)
        np.testing.assert_array_equal(w["history_frames"][:, 0, 0, 0], ref[spec.history_indices])
        np.testing.assert_array_equal(w["future_frames"][:, 0, 0, 0], ref[spec.future_indices])
        np.testing.assert_array_equal(w["actions"][:, 0], ref[spec.action_indices])
    w = extract_window(episode(40, act=False), 0, spec)
    assert "actions" not in w and not w["has_actions"]


def test_minmax_normalizer():
    x = np.random.default_rng(0).uniform([0, 100, 5], [512, 300, 5], (500, 3))
    nz = MinMaxNormalizer.fit(x)
    y = nz.normalize(x)
    np.testing.assert_allclose(y[:, :2].min(0), -1, atol=1e-5)
    np.testing.assert_allclose(y[:, :2].max(0), 1, atol=1e-5)
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-6)  # constant dimension: centred, not scaled
    np.testing.assert_allclose(nz.unnormalize(y), x, rtol=1e-5, atol=1e-3)
    back = MinMaxNormalizer.from_dict(nz.to_dict())
    np.testing.assert_array_equal(back.normalize(x), y)


def test_augmentation_uses_one_parameter_set_per_clip():
    frame = np.random.default_rng(1).integers(0, 256, (96, 96, 3), dtype=np.uint8)
    clip = np.repeat(frame[None], 6, 0)
    cfg = AugmentConfig(crop_p=1.0, blur_p=1.0, color_jitter=(0.2, 0.2, 0.2, 0.05))
    out = augment_clip(clip, np.random.default_rng(5), cfg)
    assert out.shape == clip.shape and out.dtype == np.uint8
    assert np.all(out == out[:1])  # every frame got the same crop, blur and jitter
    assert not np.array_equal(out[0], frame)
    np.testing.assert_array_equal(out, augment_clip(clip, np.random.default_rng(5), cfg))
    none = augment_clip(clip, np.random.default_rng(5), AugmentConfig(crop_p=0.0, blur_p=0.0))
    np.testing.assert_array_equal(none, clip)


def _source(eps, spec):
    acts = np.concatenate([e["actions"] for e in eps if "actions" in e])
    norms = {"action": MinMaxNormalizer.fit(acts)}
    return WindowSource(eps, spec, norms, act_dim=2)


def test_loader_determinism_resume_sharding_and_mixing():
    spec = WindowSpec()
    src = _source([episode(40, seed=i) for i in range(3)], spec)
    cfg = LoaderConfig(batch_size=4, seed=3, augment=AugmentConfig())
    seq = lambda it, n: [next(it) for _ in range(n)]  # noqa: E731
    a = seq(iter(make_loader(src, cfg)), 6)
    b = seq(iter(make_loader(src, cfg)), 6)
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert a[0]["history_frames"].shape == (4, 4, 8, 8, 3) and a[0]["actions"].shape == (4, 16, 2)
    assert float(np.abs(a[0]["actions"]).max()) <= 1.0
    it = iter(make_loader(src, cfg))
    seq(it, 3)
    state = it.get_state()
    rest = seq(it, 3)
    it2 = iter(make_loader(src, cfg))
    it2.set_state(state)
    for x, y in zip(rest, seq(it2, 3), strict=True):
        np.testing.assert_array_equal(x["window_start"], y["window_start"])
        np.testing.assert_array_equal(x["future_frames"], y["future_frames"])
    # two hosts see disjoint halves of the global order, in equal numbers
    one = LoaderConfig(batch_size=1, seed=3, augment=None, num_epochs=1)
    full = [int(x["window_start"][0]) * 10 + int(x["episode_index"][0]) for x in make_loader(src, one)]
    halves = [
        [
            int(x["window_start"][0]) * 10 + int(x["episode_index"][0])
            for x in make_loader(
                src, LoaderConfig(batch_size=1, seed=3, augment=None, num_epochs=1, shard_index=i, shard_count=2)
            )
        ]
        for i in range(2)
    ]
    # equal counts (a host with one more batch would run a step alone); only the <2 left over are dropped
    assert len(halves[0]) == len(halves[1]) and 0 <= len(full) - 2 * len(halves[0]) < 2
    assert sorted(halves[0] + halves[1]) == sorted(full[: 2 * len(halves[0])])
    assert not set(halves[0]) & set(halves[1])
    # mixing with action-free video: flags per example
    video = WindowSource([episode(40, act=False)], spec, {}, act_dim=2)
    mixed = seq(
        iter(make_loader([src, video], LoaderConfig(batch_size=16, seed=0, augment=None), weights=[0.5, 0.5])), 2
    )
    flags = np.concatenate([m["has_actions"] for m in mixed])
    assert flags.any() and (~flags).any()


def test_latent_cache_feeds_moments_of_one_variant(tmp_path):
    from uva_jax.data.latent_cache import CachedEpisodes, LatentCache, build_latent_cache

    eps = [episode(36, seed=i) for i in range(2)]

    def encode(frames):  # a fake "VAE": moments carry the step index in the mean channel
        m = np.zeros((len(frames), 2, 2, 4), np.float32)
        m[..., 0] = frames[:, 0, 0, 0].astype(np.float32)[:, None, None]
        m[..., 2:] = -5.0
        return m

    build_latent_cache(eps, encode, tmp_path, variants=2, augment=AugmentConfig(crop_p=0, blur_p=1.0), progress=False)
    cache = LatentCache(tmp_path)
    assert cache[0].shape == (3, 36, 2, 2, 4) and cache[0].dtype == np.float16
    src = _source(CachedEpisodes(eps, cache), WindowSpec())
    batch = next(iter(make_loader(src, LoaderConfig(batch_size=4, seed=1, augment=AugmentConfig()))))
    assert batch["history_moments"].shape == (4, 4, 2, 2, 4) and "history_frames" not in batch
    plain = next(iter(make_loader(src, LoaderConfig(batch_size=4, seed=1, augment=None))))
    ref = [
        extract_window(eps[int(e)], int(s), WindowSpec())
        for e, s in zip(plain["episode_index"], plain["window_start"], strict=True)
    ]
    np.testing.assert_array_equal(
        plain["history_moments"][..., 0, 0, 0], [r["history_frames"][:, 0, 0, 0] for r in ref]
    )


def test_window_source_is_thread_safe_and_picklable():
    """Grain's prefetch threads read windows at once: the episode cache must not race (a
    shared dict once raised "dictionary changed size during iteration"); values equal serial reads."""
    import pickle
    import sys
    import time
    from concurrent.futures import ThreadPoolExecutor

    spec = WindowSpec()
    eps = [episode(40 + 3 * i, seed=i) for i in range(24)]
    src = _source(eps, spec)
    order = np.random.default_rng(0).integers(0, len(src), 3000)
    serial = [src[int(i)]["actions"] for i in order]

    class SlowList(list):  # a decode that releases the GIL, as the array-record reader does
        def __getitem__(self, i):
            time.sleep(1e-4)
            return list.__getitem__(self, i)

    src2 = pickle.loads(pickle.dumps(src))  # fresh lock, empty cache
    src2.episodes = SlowList(eps)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads often: makes the race (if any) show up
    try:
        with ThreadPoolExecutor(16) as pool:
            got = list(pool.map(lambda i: src2[int(i)]["actions"], order))
    finally:
        sys.setswitchinterval(old)
    for a, b in zip(serial, got, strict=True):
        np.testing.assert_array_equal(a, b)


def test_episode_cache_decodes_each_episode_once_within_its_budget(tmp_path):
    """Shuffled windows of a dataset that fits in ``cache_mb`` decode each episode once (a FIFO of 8
    decoded one episode per window: 25 ms a batch of the demo's latent-cache windows); over budget
    the least recently used go, never below MIN_CACHED_EPISODES; the windows are the same."""
    from uva_jax.data.latent_cache import CachedEpisodes, LatentCache, build_latent_cache
    from uva_jax.data.loader import MIN_CACHED_EPISODES

    class Counting(list):
        reads = 0

        def __getitem__(self, i):
            type(self).reads += 1
            return list.__getitem__(self, i)

    spec = WindowSpec()
    eps = [episode(40 + i, seed=i) for i in range(20)]
    order = np.random.default_rng(0).integers(0, 20 * 20, 2000)
    ref = _source(eps, spec)
    ref_windows = [ref[int(i) % len(ref)] for i in order]
    touched = len({int(ref.index[int(i) % len(ref)][0]) for i in order})
    assert touched > MIN_CACHED_EPISODES
    for mb, bounded in ((1.0, False), (0.0, True)):
        src = _source(Counting(eps), spec)
        src.cache_bytes = int(mb * (1 << 20))
        Counting.reads = 0  # (the source read every episode's length once)
        got = [src[int(i) % len(src)] for i in order]
        if bounded:
            assert Counting.reads > 100 and len(src._cache) == MIN_CACHED_EPISODES
        else:
            assert Counting.reads == touched, (Counting.reads, touched)
        for a, b in zip(ref_windows, got, strict=True):
            np.testing.assert_array_equal(a["actions"], b["actions"])
            np.testing.assert_array_equal(a["future_frames"], b["future_frames"])
    # latent-cache episodes: the dataset's episode (its frames the costly part) is decoded once
    build_latent_cache(eps[:3], lambda f: np.zeros((len(f), 2, 2, 4), np.float32), tmp_path, variants=0,
                       augment=AugmentConfig(), progress=False)  # fmt: skip
    Counting.reads = 0
    cached = CachedEpisodes(Counting(eps[:3]), LatentCache(tmp_path))
    for _ in range(4):
        for i in range(3):
            ep = cached[i]
            assert "frames" not in ep and ep["moments"].shape == (1, 40 + i, 2, 2, 4)
            np.testing.assert_array_equal(ep["actions"], eps[i]["actions"])
    assert Counting.reads == 3


def test_host_shards_together_are_the_single_process_batches():
    """Hosts' local batches side by side (process order) equal one process's global batch,
    augmentation included, so training does not depend on the number of processes."""
    spec = WindowSpec()
    src = _source([episode(40, seed=i) for i in range(3)], spec)
    cfg = LoaderConfig(batch_size=6, seed=5, augment=AugmentConfig())
    one = iter(make_loader(src, cfg))
    for count in (2, 3):
        hosts = [
            iter(make_loader(src, dataclasses.replace(cfg, batch_size=6 // count, shard_index=i, shard_count=count)))
            for i in range(count)
        ]
        one = iter(make_loader(src, cfg))
        for _ in range(4):
            ref, parts = next(one), [next(h) for h in hosts]
            for k in ref:
                np.testing.assert_array_equal(np.concatenate([p[k] for p in parts]), ref[k], err_msg=f"{count} {k}")
        state = hosts[0].get_state()
        assert state == hosts[-1].get_state() == one.get_state()  # positions count global batches
    with pytest.raises(ValueError, match="shard_index 2"):
        make_loader(src, dataclasses.replace(cfg, shard_index=2, shard_count=2))
