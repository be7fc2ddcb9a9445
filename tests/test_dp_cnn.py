"""The Diffusion Policy CNN baseline (``models.dp_cnn``) on CPU: config checks, architecture
(GroupNorm groups, parameter counts vs. DP's published model), the diffusers DDPM schedule and
step against closed-form / numpy references, loss decrease, sampling, and the harness path
(trainer -> checkpoint -> ``Policy.from_checkpoint`` -> runner)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import ROOT
from flax import nnx

from uva_jax.configs_io import load_config, model_config
from uva_jax.models import dp_cnn
from uva_jax.models.dp_cnn import DiffusionPolicyCNN, DPConfig, DPNet, ddpm_betas, inference_timesteps
from uva_jax.models.registry import build_model
from uva_jax.utils.params import flatten

CONFIG = str(ROOT / "configs/dp_pusht.py")


def _cfg(arg: str):
    return load_config(f"{CONFIG}:{arg}")


def _count(tree, prefix: str = "") -> int:
    return sum(math.prod(leaf.shape) for p, leaf in flatten(tree) if p.startswith(prefix))


@pytest.fixture(scope="module")
def tiny():
    model = build_model(model_config(_cfg("tiny")))
    params = model.init(jax.random.key(0))
    cfg = model.config
    ks = jax.random.split(jax.random.key(1), 3)
    b, s = 4, cfg.image_size
    batch = {
        "history_frames": jax.random.randint(ks[0], (b, cfg.n_obs_steps, s, s, 3), 0, 256).astype(jnp.uint8),
        "agent_pos": jax.random.uniform(ks[1], (b, cfg.n_obs_steps, 2), minval=-1, maxval=1),
        "actions": jax.random.uniform(ks[2], (b, cfg.horizon, 2), minval=-1, maxval=1),
    }
    return model, params, batch


# ---- config and architecture ---------------------------------------------------------------------
def test_config_variants_validation_and_registry():
    paper = model_config(_cfg("paper"))
    assert isinstance(paper, DPConfig) and paper.name == "dp_cnn"
    assert (paper.horizon, paper.n_obs_steps, paper.down_dims, paper.kernel_size) == (16, 2, (512, 1024, 2048), 5)
    assert (paper.crop, paper.num_train_timesteps, paper.num_inference_steps) == (84, 100, 100)
    assert paper.global_cond_dim == 2 * (64 + 2) and paper.action_offset == 1
    # the history sweep: the horizon grows to hold the executed chunk
    for n, horizon in ((4, 16), (8, 16), (16, 24)):
        c = _cfg(f"paper,history={n}")
        assert (c.model.n_obs_steps, c.model.horizon, c.data.horizon, c.data.pad_before) == (n, horizon, horizon, n - 1)
    d = _cfg("paper")
    assert (d.train.optim.b1, d.train.optim.b2, d.train.optim.weight_decay, d.train.optim.warmup_steps) == (
        0.95,
        0.999,
        1e-6,
        500,
    )
    with pytest.raises(ValueError, match=r"DPConfig\.horizon"):
        DPConfig(horizon=10)  # not divisible by 4 (3 UNet levels)
    with pytest.raises(ValueError, match=r"DPConfig\.gn_group_size"):
        DPConfig(resnet_widths=(8, 16, 32, 64))
    with pytest.raises(ValueError, match=r"DPConfig\.crop"):
        DPConfig(crop=96)
    with pytest.raises(ValueError, match="unknown field"):
        dp_cnn.dp_config_from_dict({"name": "dp_cnn", "down_dim": [1]})
    with pytest.raises(ValueError, match="model.name"):
        build_model({"name": "nope"})
    # UVA configs (no model.name) still build UVA
    uva_cfg = model_config(load_config(str(ROOT / "configs/uva_pusht.py:tiny")))
    assert type(build_model(uva_cfg)).__name__ == "UVA"


def _unet_params_closed_form(in_dim: int, gc: int, dsed: int, dims: tuple[int, ...], k: int) -> int:
    """Parameter count of DP's ConditionalUnet1D (cond_predict_scale=True), from its module list."""

    def res(i, o, c):  # two Conv1dBlocks (conv + GroupNorm), FiLM Linear(c, 2 o), 1x1 residual conv
        return (i * o * k + o + 2 * o) + (o * o * k + o + 2 * o) + (c * 2 * o + 2 * o) + (i * o + o if i != o else 0)

    n = dsed * 4 * dsed + 4 * dsed + 4 * dsed * dsed + dsed  # diffusion step MLP
    c = dsed + gc
    io = list(zip((in_dim,) + dims[:-1], dims, strict=True))
    for j, (a, b) in enumerate(io):
        n += res(a, b, c) + res(b, b, c) + (b * b * 3 + b if j < len(io) - 1 else 0)  # Downsample1d
    n += 2 * res(dims[-1], dims[-1], c)
    for a, b in reversed(io[1:]):
        n += res(2 * b, a, c) + res(a, a, c) + a * a * 4 + a  # Upsample1d (ConvTranspose1d)
    return n + dims[0] * dims[0] * k + dims[0] + 2 * dims[0] + dims[0] * in_dim + in_dim  # final conv


RESNET18_NO_FC = 11_176_512  # torchvision resnet18 without fc (GroupNorm has BatchNorm's 2C affine params)


def test_parameter_counts_paper_small_tiny():
    """DP's PushT-image CNN (hybrid workspace): ResNet-18 trunk + 32-keypoint spatial softmax
    (Conv 512->32) + Linear(64, 64) = 11,197,088; UNet (512, 1024, 2048), kernel 5, step embed 128,
    global cond 2 * 66 = 251,511,938; total 262,709,026 (the paper: 262.69 M)."""
    model = DiffusionPolicyCNN(model_config(_cfg("paper")))
    ab = model.abstract_params()  # eval_shape: no real init
    enc = RESNET18_NO_FC + (512 * 32 + 32) + (64 * 64 + 64)
    unet = _unet_params_closed_form(2, 2 * (64 + 2), 128, (512, 1024, 2048), 5)
    assert (_count(ab, "obs_encoder"), enc) == (11_197_088, 11_197_088)
    assert (_count(ab, "unet"), unet) == (251_511_938, 251_511_938)
    assert _count(ab) == 262_709_026
    assert abs(_count(ab) / 1e6 - 262.69) < 0.03
    # DP's MultiImageObsEncoder variant (torchvision global average pool, 512-d features)
    avg = DiffusionPolicyCNN(DPConfig(image_pool="avg")).abstract_params()
    assert _count(avg, "obs_encoder") == RESNET18_NO_FC
    assert _count(avg, "unet") == _unet_params_closed_form(2, 2 * 514, 128, (512, 1024, 2048), 5)
    assert _count(DiffusionPolicyCNN(model_config(_cfg("small"))).abstract_params()) == 7_700_546
    assert _count(DiffusionPolicyCNN(model_config(_cfg("tiny"))).abstract_params()) == 80_874


def test_group_norm_groups():
    cfg = model_config(_cfg("paper"))
    net = nnx.eval_shape(lambda: DPNet(cfg, rngs=nnx.Rngs(0)))
    enc, unet = set(), set()
    for path, node in nnx.iter_graph(net):
        if isinstance(node, nnx.GroupNorm):
            c = node.scale.shape[0]
            (enc if path[0] == "obs_encoder" else unet).add((c, node.num_groups))
    assert enc == {(64, 4), (128, 8), (256, 16), (512, 32)}  # BatchNorm -> GroupNorm(C // 16, C)
    assert unet == {(512, 8), (1024, 8), (2048, 8)}


def test_shapes_crop_and_transposed_conv(tiny):
    model, params, batch = tiny
    cfg = model.config
    cond = model.global_cond(params, batch)
    assert cond.shape == (4, cfg.global_cond_dim) == (4, 2 * (16 + 2))
    # crops: centre crop at eval (torchvision centre: offset round((32 - 28) / 2) = 2), random per image at train
    frames = batch["history_frames"].reshape(-1, 32, 32, 3)
    x = 2.0 * frames.astype(jnp.float32) / 255.0 - 1.0
    np.testing.assert_allclose(model.preprocess_images(frames, None), x[:, 2:30, 2:30], atol=1e-6)
    rc = model.preprocess_images(frames, jax.random.key(0))
    assert rc.shape == (8, 28, 28, 3)
    offsets = {
        next((i, j) for i in range(4) for j in range(4) if np.allclose(rc[n], x[n, i : i + 28, j : j + 28]))
        for n in range(8)
    }
    assert len(offsets) > 1  # independent crops, offsets in [0, 32 - 28)
    # Upsample1d = torch ConvTranspose1d(k 4, stride 2, pad 1): y[n*s - p + m] += x[n] W[m]
    up = dp_cnn.ConvTranspose1d(3, 5, 4, 2, 1, rngs=nnx.Rngs(0))
    xin = np.asarray(jax.random.normal(jax.random.key(2), (2, 6, 3)))
    w, bias = np.asarray(up.kernel[...]), np.asarray(up.bias[...])
    ref = np.zeros((2, 2 * 6 + 2, 5))
    for n in range(6):
        for m in range(4):
            ref[:, n * 2 + m] += xin[:, n] @ w[m]
    np.testing.assert_allclose(up(jnp.asarray(xin)), ref[:, 1:-1] + bias, atol=1e-5)


def test_spatial_softmax_keypoints():
    """robomimic SpatialSoftmax: expected (x, y) over linspace(-1, 1) grids, [x0, y0, x1, y1, ...]."""
    cfg = DPConfig(
        image_size=32,
        crop=28,
        resnet_widths=(16,),
        resnet_blocks=(1,),
        num_keypoints=2,
        image_feature_dim=0,
        down_dims=(16,),
        n_groups=4,
    )
    enc = dp_cnn.ImageEncoder(cfg, rngs=nnx.Rngs(0))
    kernel = np.zeros((1, 1, 16, 2), np.float32)
    kernel[0, 0, 0, 0] = kernel[0, 0, 1, 1] = 100.0  # keypoint k reads channel k, sharply
    enc.keypoints.kernel[...] = jnp.asarray(kernel)
    enc.keypoints.bias[...] = jnp.zeros((2,))
    x = np.zeros((1, 4, 5, 16), np.float32)  # h = 4, w = 5
    x[0, 3, 4, 0] = 1.0  # y = 1, x = 1
    x[0, 2, 3, 1] = 1.0  # y = 1/3, x = 0.5
    np.testing.assert_allclose(enc._spatial_softmax(jnp.asarray(x))[0], [1.0, 1.0, 0.5, 1 / 3], atol=1e-4)


# ---- the DDPM schedule and step --------------------------------------------------------------
def _alpha_bar(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def test_schedule_is_diffusers_squaredcos_cap_v2():
    cfg = DPConfig()
    betas = ddpm_betas(cfg)
    for i in (0, 1, 10, 50, 98, 99):
        assert betas[i] == pytest.approx(min(1 - _alpha_bar((i + 1) / 100) / _alpha_bar(i / 100), 0.999), rel=1e-12)
    assert betas[-1] == pytest.approx(0.999)  # capped
    d = dp_cnn.ddpm_process(cfg)
    np.testing.assert_allclose(d.alphas_cumprod, np.cumprod(1 - betas), rtol=1e-6)
    np.testing.assert_array_equal(d.timestep_map, np.arange(100))
    np.testing.assert_array_equal(inference_timesteps(100, 100), np.arange(100)[::-1])
    np.testing.assert_array_equal(inference_timesteps(100, 10), np.arange(90, -1, -10))  # "leading"
    np.testing.assert_array_equal(inference_timesteps(100, 30), np.arange(29, -1, -1) * 3)


def _diffusers_ddpm_step(abar, n_train, n_inf, eps, t, x, noise, clip=1.0):
    """numpy ``DDPMScheduler.step`` (diffusers >= 0.13, ``prev_t = t - T // N``; epsilon, clip_sample,
    variance fixed_small). For N = T it is also DP's pinned 0.11.1 step."""
    prev_t = t - n_train // n_inf
    a_t, a_prev = abar[t], (abar[prev_t] if prev_t >= 0 else 1.0)
    b_t, b_prev = 1 - a_t, 1 - a_prev
    cur_a = a_t / a_prev
    cur_b = 1 - cur_a
    x0 = np.clip((x - b_t**0.5 * eps) / a_t**0.5, -clip, clip)
    mean = (a_prev**0.5 * cur_b / b_t) * x0 + (cur_a**0.5 * b_prev / b_t) * x
    var = max((1 - a_prev) / (1 - a_t) * cur_b, 1e-20)
    return mean + (var**0.5 * noise if t > 0 else 0.0)


@pytest.mark.parametrize("n_inf", [100, 10])
def test_ddpm_step_matches_numpy_reference(n_inf):
    model = DiffusionPolicyCNN(DPConfig(down_dims=(16, 32), resnet_widths=(16,), resnet_blocks=(1,), n_groups=4))
    betas = [min(1 - _alpha_bar((i + 1) / 100) / _alpha_bar(i / 100), 0.999) for i in range(100)]
    abar = np.cumprod(1 - np.array(betas))
    d = model.sample_diffusion(n_inf)
    rng = np.random.default_rng(0)
    for i in (n_inf - 1, n_inf // 2, 1, 0):
        t = int(inference_timesteps(100, n_inf)[::-1][i])
        assert int(d.timestep_map[i]) == t
        x = rng.normal(size=(3, 16, 2)).astype(np.float32)
        eps = (2.0 * rng.normal(size=(3, 16, 2))).astype(np.float32)  # large enough for the clip to act
        noise = rng.normal(size=(3, 16, 2)).astype(np.float32)
        got = np.asarray(jax.jit(lambda o, xx, z, i=i: model.denoise_step(d, o, xx, i, z))(eps, x, noise))
        ref = _diffusers_ddpm_step(abar, 100, n_inf, eps.astype(np.float64), t, x.astype(np.float64), noise)
        np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-5)


# ---- training and sampling -----------------------------------------------------------------------
def test_loss_decreases_on_fixed_batch(tiny):
    model, params, batch = tiny
    tx = optax.adam(3e-3)
    key = jax.random.key(3)  # fixed: same timesteps, noise and crops every step

    @jax.jit
    def step(p, opt):
        loss, g = jax.value_and_grad(lambda q: model.compute_loss(q, batch, key)[0])(p)
        upd, opt = tx.update(g, opt, p)
        return optax.apply_updates(p, upd), opt, loss

    p, opt, losses = params, tx.init(params), []
    for _ in range(15):
        p, opt, loss = step(p, opt)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.7 * losses[0], losses
    # action-free rows carry no loss; the centre-crop (eval) loss is finite
    no_act = dict(batch, has_actions=np.zeros(4, bool))
    _, m = jax.jit(lambda q, b: model.compute_loss(q, b, key, train=False))(p, no_act)
    assert float(m["loss"]) == 0.0 and int(m["mode"]) == 0


def test_sampling_deterministic_finite_bounded(tiny):
    model, params, batch = tiny
    obs = {k: batch[k] for k in ("history_frames", "agent_pos")}
    sample = jax.jit(model.sample_actions)
    a = np.asarray(sample(params, obs, jax.random.key(5)))
    assert a.shape == (4, model.config.horizon, 2) and np.all(np.isfinite(a))
    assert a.min() >= -1.0 and a.max() <= 1.0  # the last step returns the clipped x0
    np.testing.assert_array_equal(a, np.asarray(sample(params, obs, jax.random.key(5))))
    assert not np.array_equal(a, np.asarray(sample(params, obs, jax.random.key(6))))
    # bf16 compute: params stay float32, the loss is close to float32
    m16 = DiffusionPolicyCNN(dataclasses.replace(model.config, compute_dtype="bfloat16"))
    l32 = float(jax.jit(model.compute_loss)(params, batch, jax.random.key(0))[0])
    l16 = float(jax.jit(m16.compute_loss)(params, batch, jax.random.key(0))[0])
    assert abs(l16 - l32) < 0.05 * l32


# ---- the harness: data windows, trainer, checkpoint, policy, runner -------------------------------
def _episodes(n: int, length: int, size: int = 32, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        pos = rng.uniform(8, size - 8, 2)
        vel = rng.uniform(-1, 1, 2)
        frames = np.zeros((length, size, size, 3), np.uint8)
        agent = np.zeros((length, 2), np.float32)
        for t in range(length):
            c = np.clip(pos + vel * t, 4, size - 5).astype(int)
            frames[t, c[1] - 3 : c[1] + 3, c[0] - 3 : c[0] + 3] = 255
            agent[t] = c * 16
        acts = np.roll(agent, -1, axis=0)
        eps.append({"frames": frames, "actions": acts, "agent_pos": agent, "episode_id": f"dp{i:03d}"})
    return eps


class _FakeBackend:
    """A runner backend whose observation is a fixed frame and whose agent follows the actions."""

    def __init__(self, n: int):
        self.n = n

    def reset(self, init_states, goals=None):
        self.pos = np.asarray(init_states, np.float32)[:, :2]
        return self._obs()

    def _obs(self):
        px = np.zeros((self.n, 32, 32, 3), np.uint8)
        return {"pixels": px, "agent_pos": self.pos.copy()}

    def step_chunk(self, chunk):
        seq = []
        for k in range(chunk.shape[1]):
            self.pos = np.asarray(chunk[:, k], np.float32)
            seq.append(self._obs())
        obs = {key: np.stack([o[key] for o in seq], 1) for key in seq[0]}
        z = np.zeros(chunk.shape[:2], np.float32)
        return obs, z, z.astype(bool), {}


def test_window_trainer_checkpoint_policy_runner(tmp_path):
    from data_pipelines.writer import write_dataset
    from uva_jax.data.windows import WindowSpec, extract_window
    from uva_jax.evaluation.runner import RunnerConfig, evaluate
    from uva_jax.serving.dp_policy import DPPolicy
    from uva_jax.serving.policy import Policy
    from uva_jax.training.trainer import train
    from uva_jax.utils.checkpoints import read_meta

    cfg = _cfg("tiny")
    mcfg = model_config(cfg)
    # DP's window: the To observation frames at steps 0..To-1, actions at every step of the horizon
    spec = WindowSpec.from_configs(cfg.data, mcfg)
    assert spec.history_indices.tolist() == [0, 1] and spec.action_indices.tolist() == list(range(8))
    ep = _episodes(1, 12)[0]
    w = extract_window({**ep, "length": 12}, -1, spec)  # pad_before 1: the first frame repeated
    assert "future_frames" not in w and w["history_frames"].shape == (2, 32, 32, 3)
    np.testing.assert_array_equal(w["actions"], ep["actions"][[0, 0, 1, 2, 3, 4, 5, 6]])
    np.testing.assert_array_equal(w["agent_pos"], ep["agent_pos"][[0, 0]])

    data = tmp_path / "data"
    write_dataset(_episodes(10, 14), data, metadata={"task": "squares"}, val_ratio=0.2, shard_size=4)
    cfg.data.path = str(data)
    cfg.train.update(dict(num_steps=2, ckpt_every=2, log_every=1, val_every=2, val_batches=1, batch_size=4))
    cfg.train.update(dict(progress=False, tensorboard=False, async_ckpt=False))
    cfg.train.mesh.num_devices = 1
    summary = train(cfg, tmp_path / "wd")
    assert summary["step"] == 2 and np.isfinite(summary["metrics"]["loss"])
    assert "loss/policy" in summary["metrics"]
    meta = read_meta(tmp_path / "wd" / "checkpoints")
    assert meta["model"]["name"] == "dp_cnn" and set(meta["normalizers"]) == {"action", "agent_pos"}

    pol = Policy.from_checkpoint(tmp_path / "wd" / "checkpoints", num_steps="4")
    assert isinstance(pol, DPPolicy) and (pol.n_obs_steps, pol.n_action_steps) == (2, 4)
    n = 3
    rng = np.random.default_rng(0)
    hist = {
        "pixels": rng.integers(0, 256, (n, 2, 32, 32, 3), dtype=np.uint8),
        "agent_pos": rng.uniform(100, 400, (n, 2, 2)).astype(np.float32),
    }
    act = pol.runner_policy()(None, hist, jax.random.key(1))
    assert act.shape == (n, mcfg.horizon - 1, 2)  # DP's action_pred[:, To - 1:]
    # = the model's normalised sample, from the current step, in env units
    norm_a, norm_p = pol.normalizers["action"], pol.normalizers["agent_pos"]
    obs = {"history_frames": hist["pixels"], "agent_pos": norm_p.normalize(hist["agent_pos"])}
    ref = jax.jit(lambda p, o, k: pol.model.sample_actions(p, o, k, num_steps=4))(pol.params, obs, jax.random.key(1))
    np.testing.assert_allclose(norm_a.normalize(act), np.asarray(ref)[:, 1:], atol=1e-5)
    lo, hi = norm_a.input_min, norm_a.input_max
    assert np.all(act >= lo - 1e-3) and np.all(act <= hi + 1e-3)
    # the vectorised runner drives it (chunks of >= n_action_steps actions)
    rc = RunnerConfig(n_obs_steps=2, n_action_steps=4, max_steps=8, n_video=0, progress=False)
    res = evaluate(_FakeBackend(n), pol.runner_policy(), None, np.full((n, 5), 200.0), jax.random.key(0), config=rc)
    assert res.steps.tolist() == [8, 8, 8]
