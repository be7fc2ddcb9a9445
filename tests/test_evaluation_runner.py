"""The vectorised runner's protocol (history padding, chunking, scoring) on a fake backend."""

import dataclasses

import jax
import numpy as np

from uva_jax.evaluation.runner import RunnerConfig, evaluate, replay_policy, wilson_interval


class CountingBackend:
    """1-D toy: the 'block' is the agent; reward = clip(x / 10); success at x >= 10."""

    def __init__(self):
        self.x = None

    def reset(self, init_states, goals=None):
        self.x = np.asarray(init_states, np.float32)[:, 0].copy()
        self.done = np.zeros(len(self.x), bool)
        return self._obs()

    def _obs(self):
        n = len(self.x)
        pix = np.zeros((n, 4, 4, 3), np.uint8)
        pix[..., 0] = np.clip(self.x * 20, 0, 255)[:, None, None].astype(np.uint8)
        return {"pixels": pix, "agent_pos": np.stack([self.x, self.x], -1)}

    def step_chunk(self, actions):
        n, k = actions.shape[:2]
        obs_seq = {"pixels": [], "agent_pos": []}
        rew, done = np.zeros((n, k)), np.zeros((n, k), bool)
        for j in range(k):
            self.x = np.where(self.done, self.x, self.x + actions[:, j, 0])
            self.done |= self.x >= 10
            rew[:, j] = np.clip(self.x / 10, 0, 1)
            done[:, j] = self.done
            o = self._obs()
            for key in obs_seq:
                obs_seq[key].append(o[key])
        return {key: np.stack(v, 1) for key, v in obs_seq.items()}, rew, done, rew


def test_runner_scores_history_and_early_stop():
    seen = []

    def policy(params, hist, key):
        seen.append(hist["agent_pos"].copy())
        return np.ones((3, 8, 2), np.float32) * np.array([1.0, 0.5, 0.0])[:, None, None]

    cfg = RunnerConfig(n_obs_steps=4, n_action_steps=4, max_steps=40, n_video=2, progress=False)
    res = evaluate(CountingBackend(), policy, None, np.zeros((3, 5)), jax.random.key(0), seeds=[7, 8, 9], config=cfg)
    assert seen[0].shape == (3, 4, 2) and np.all(seen[0] == 0)  # padded by repetition at reset
    np.testing.assert_allclose(seen[1][0, :, 0], [1, 2, 3, 4])  # history of the last 4 steps
    assert res.success.tolist() == [True, True, False]
    np.testing.assert_allclose(res.max_reward, [1.0, 1.0, 0.0])
    assert res.steps.tolist() == [10, 20, 40]
    assert len(res.videos[0]) == 11  # reset frame + 10 steps until success
    s = res.summary()
    assert abs(s["mean_score"] - 2 / 3) < 1e-6 and s["n_episodes"] == 3
    assert [r["seed"] for r in res.per_seed()] == [7, 8, 9]


def test_replay_policy_and_interval():
    acts = np.arange(20, dtype=np.float32).reshape(1, 10, 2)
    pol = replay_policy(acts, n_action_steps=4)
    np.testing.assert_array_equal(pol(None, {}, None)[0, :, 0], [0, 2, 4, 6])
    np.testing.assert_array_equal(pol(None, {}, None)[0, :, 0], [8, 10, 12, 14])
    np.testing.assert_array_equal(pol(None, {}, None)[0, :, 0], [16, 18, 18, 18])
    lo, hi = wilson_interval(45, 50)
    assert 0.78 < lo < 0.8 and 0.95 < hi < 0.97


def test_mjx_pusht_scripted_perfect_and_zero_policies():
    """In MJX PushT through the runner: the scripted expert's actions replayed score 1.0 (every
    episode a success); a policy that holds the agent still scores about the initial-state reward
    (at least it; a little more where the resting agent touches the T and the contact settles it)."""
    from uva_jax.envs import coverage, samplers
    from uva_jax.envs import pusht_geometry as geo
    from uva_jax.envs.pusht import make_pusht
    from uva_jax.evaluation.backends import MJXBackend
    from uva_jax.evaluation.expert_rollouts import expert_rollouts

    seeds = [100000, 100001]
    init = samplers.states_for_seeds(seeds)
    ex = expert_rollouts(init, jax.random.key(0))
    assert ex.success.all()
    backend = MJXBackend(make_pusht("pusht"))
    cfg = RunnerConfig(n_obs_steps=2, n_action_steps=8, max_steps=int(ex.steps.max()) + 8, n_video=0, progress=False)
    res = evaluate(backend, replay_policy(ex.actions, 8), None, init, jax.random.key(0), seeds=seeds, config=cfg)
    assert res.success.all() and res.mean_score == 1.0

    def hold(params, hist, key):
        return np.repeat(hist["agent_pos"][:, -1:], 8, axis=1)

    res0 = evaluate(backend, hold, None, init, jax.random.key(0), seeds=seeds, config=cfg)
    block = np.asarray(init)[:, 2:5]
    r0 = np.asarray([float(coverage.reward(b, geo.GOAL_POSE)) for b in block])
    assert np.all(res0.max_reward >= r0 - 1e-4) and np.all(res0.max_reward <= r0 + 0.1), (res0.max_reward, r0)
    assert not res0.success.any()


def test_mjx_device_history_equals_the_host_history():
    """A policy marked ``accepts_device_arrays`` gets the MJX runner's history as jax arrays: the
    same values as the numpy history (so the same episodes), and videos still come back."""
    from uva_jax.envs import samplers
    from uva_jax.envs.pusht import make_pusht
    from uva_jax.evaluation.backends import MJXBackend

    seeds = [100002, 100003]
    init = samplers.states_for_seeds(seeds)
    backend = MJXBackend(make_pusht("pusht"), shard=False)  # one device holds the history
    seen: dict[str, list] = {"device": [], "host": []}

    def policy(params, hist, key):  # moves right from the newest position, records the history it saw
        where = "device" if isinstance(hist["pixels"], jax.Array) else "host"
        seen[where].append({k: np.asarray(v) for k, v in hist.items()})
        pos = np.asarray(hist["agent_pos"])[:, -1:]
        return np.repeat(pos + np.array([6.0, -3.0], np.float32), 4, axis=1)

    policy.accepts_device_arrays = True
    cfg = RunnerConfig(n_obs_steps=3, n_action_steps=4, max_steps=12, n_video=1, progress=False)
    dev = evaluate(backend, policy, None, init, jax.random.key(0), seeds=seeds, config=cfg)
    host = evaluate(
        backend,
        policy,
        None,
        init,
        jax.random.key(0),
        seeds=seeds,
        config=dataclasses.replace(cfg, device_history=False),
    )
    assert len(seen["device"]) == len(seen["host"]) == 3
    for a, b in zip(seen["device"], seen["host"], strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(dev.max_reward, host.max_reward)
    np.testing.assert_array_equal(dev.videos[0], host.videos[0])
    assert dev.videos[0].shape == (13, 96, 96, 3)


class _ScriptedBackend:
    """A device backend whose episode i succeeds at env step ``succeed_at[i]`` (never if < 0); its
    reward rises by 0.01 a step; frames carry the step number."""

    shard = False

    def __init__(self, succeed_at):
        self.succeed_at = np.asarray(succeed_at)
        self.t = 0

    def reset(self, init_states, goals=None):
        self.t = 0
        return self._obs(np.zeros((len(self.succeed_at), 1), np.int32))[0]

    def _obs(self, ts):
        n, k = ts.shape
        px = np.broadcast_to((ts % 251).astype(np.uint8)[:, :, None, None, None], (n, k, 4, 4, 3)).copy()
        pos = np.stack([ts, -ts], -1).astype(np.float32)
        return {"pixels": px[:, 0], "agent_pos": pos[:, 0]}, {"pixels": px, "agent_pos": pos}

    def _chunk(self, actions):
        n, k, _ = np.shape(actions)
        ts = self.t + 1 + np.arange(k)[None].repeat(n, 0)
        self.t += k
        hit = (self.succeed_at[:, None] >= 0) & (ts >= self.succeed_at[:, None])
        rew = np.where(hit, 1.0, 0.01 * ts).astype(np.float32)
        return self._obs(ts)[1], rew, hit.astype(np.float32)

    def step_chunk(self, actions):
        obs, rew, done = self._chunk(actions)
        return obs, rew, done > 0, rew

    def step_chunk_device(self, actions):
        obs, rew, done = self._chunk(actions)
        return {k: jax.numpy.asarray(v) for k, v in obs.items()}, rew, done > 0, rew

    def step_chunk_async(self, actions):
        obs, rew, done = self._chunk(np.asarray(actions))
        dev = jax.numpy.asarray
        return {k: dev(v) for k, v in obs.items()}, dev(rew), dev(done), dev(rew)


def test_pipelined_runner_equals_the_synchronous_loop():
    """RunnerConfig.pipelined (actions, scores and the early-exit check on the device, read a chunk
    late): the same scores, steps and videos as the synchronous loop, with episodes that succeed
    mid-chunk, at a chunk's end, never, and all of them early (the extra chunk changes nothing)."""
    seen = []

    def run(params, hist, key):
        return np.repeat(np.asarray(hist["agent_pos"])[:, -1:], 3, axis=1)

    def device_call(hist, key, continues):
        seen.append(continues)
        return jax.numpy.repeat(hist["agent_pos"][:, -1:], 3, axis=1)

    run.accepts_device_arrays = True
    run.device_call = device_call
    cfg = RunnerConfig(n_obs_steps=2, n_action_steps=3, max_steps=20, n_video=3, progress=False)
    for succeed_at in ([5, 9, -1, 2], [2, 3, 4, 6]):
        n = len(succeed_at)
        init = np.zeros((n, 5), np.float32)
        results = {}
        for name, c in (("sync", dataclasses.replace(cfg, pipelined=False)), ("pipelined", cfg)):
            seen.clear()
            results[name] = evaluate(_ScriptedBackend(succeed_at), run, None, init, jax.random.key(0), config=c)
        a, b = results["sync"], results["pipelined"]
        np.testing.assert_array_equal(a.max_reward, b.max_reward)
        np.testing.assert_array_equal(a.success, b.success)
        np.testing.assert_array_equal(a.steps, b.steps)
        for va, vb in zip(a.videos, b.videos, strict=True):
            np.testing.assert_array_equal(va, vb)
        assert seen[0] is None and set(seen[1:]) <= {3, 2}  # the first call, then the steps moved on
    assert list(results["sync"].steps) == [2, 3, 4, 6] and results["sync"].success.all()
    assert len(seen) == 3  # success at step 6 (chunk 2): chunk 3 runs while its flag is read


def test_graph_loop_options_compile_and_keep_values():
    """``MJXBackend(graph_loops=True)`` compiles its chunk with ``GRAPH_LOOP_OPTIONS`` only on a GPU
    (on this CPU the flag is off); the options themselves are valid XLA options that change no value."""
    from uva_jax.evaluation.backends import GRAPH_LOOP_OPTIONS, MJXBackend

    class _Env:
        reset_to_state = staticmethod(lambda s, g: s)

    assert MJXBackend(_Env(), graph_loops=True).graph_loops is (jax.default_backend() == "gpu")

    def f(x):
        return jax.lax.fori_loop(0, 7, lambda i, c: c * 1.5 + i, x)

    x = np.arange(4, dtype=np.float32)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(f, compiler_options=GRAPH_LOOP_OPTIONS)(x)), np.asarray(jax.jit(f)(x))
    )
