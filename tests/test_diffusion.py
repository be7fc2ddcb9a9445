"""Diffusion math against an independent float64 numpy reference, and a sampler sanity check."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.models import diffusion as gd


def np_cosine_betas(n):
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return np.array([min(1 - f((i + 1) / n) / f(i / n), 0.999) for i in range(n)])


def test_cosine_schedule_and_respacing_reproduce_alpha_bar():
    base = np_cosine_betas(1000)
    ac = np.cumprod(1 - base)
    for spec, n in [("100", 100), ("16", 16), ("ddim25", 25), ("10,15,20", 45), ("", 1000)]:
        d = gd.make_diffusion(1000, spec, "cosine")
        assert d.num_steps == n
        kept = np.asarray(d.timestep_map)
        assert kept[0] == 0 and np.all(np.diff(kept) > 0)
        # the respaced process has exactly the base alpha-bar at the kept steps
        np.testing.assert_allclose(np.asarray(d.alphas_cumprod, np.float64), ac[kept], rtol=2e-6, atol=1e-7)
        betas64, _ = gd.respaced_betas(base, set(kept.tolist()))
        np.testing.assert_allclose(np.cumprod(1 - betas64), ac[kept], rtol=1e-8)
    assert sorted(gd.space_timesteps(1000, "100"))[-1] == 999
    assert sorted(gd.space_timesteps(300, "10,15,20"))[:3] == [0, 11, 22]
    with pytest.raises(ValueError):
        gd.space_timesteps(10, "20")


def _np_posterior(base, t, x0, xt):
    a = 1 - base
    ac = np.cumprod(a)
    acp = np.append(1.0, ac[:-1])
    var = base * (1 - acp) / (1 - ac)
    logvar = np.log(np.append(var[1], var[1:]))
    mean = (base[t] * np.sqrt(acp[t]) / (1 - ac[t]))[:, None] * x0 + ((1 - acp[t]) * np.sqrt(a[t]) / (1 - ac[t]))[
        :, None
    ] * xt
    return mean, var[t], logvar[t]


def test_q_sample_posterior_and_vlb_match_numpy():
    rng = np.random.default_rng(0)
    base = np_cosine_betas(1000)
    ac = np.cumprod(1 - base)
    d = gd.make_diffusion(1000, "", "cosine")
    n, c = 64, 4
    t = rng.integers(0, 1000, n)
    t[:3] = 0
    x0 = rng.uniform(-1, 1, (n, c))
    noise = rng.normal(size=(n, c))
    xt_ref = np.sqrt(ac[t])[:, None] * x0 + np.sqrt(1 - ac[t])[:, None] * noise
    xt = gd.q_sample(d, jnp.asarray(x0, jnp.float32), jnp.asarray(t), jnp.asarray(noise, jnp.float32))
    np.testing.assert_allclose(xt, xt_ref, rtol=1e-5, atol=1e-5)

    mean_ref, var_ref, logvar_ref = _np_posterior(base, t, x0, xt_ref)
    mean, var, logvar = gd.q_posterior_mean_variance(
        d, *(jnp.asarray(a, jnp.float32) for a in (x0, xt_ref)), jnp.asarray(t)
    )
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(var[:, 0], var_ref, rtol=1e-5, atol=1e-10)
    np.testing.assert_allclose(logvar[:, 0], logvar_ref, rtol=1e-5, atol=1e-5)

    # VLB with a learned-range model output, in float64 numpy
    eps = rng.normal(size=(n, c))
    v = rng.uniform(-1, 1, (n, c))
    x0_pred = np.sqrt(1 / ac[t])[:, None] * xt_ref - np.sqrt(1 / ac[t] - 1)[:, None] * eps
    p_mean, _, _ = _np_posterior(base, t, x0_pred, xt_ref)
    frac = (v + 1) / 2
    p_logvar = frac * np.log(base[t])[:, None] + (1 - frac) * logvar_ref[:, None]
    kl = 0.5 * (
        -1
        + p_logvar
        - logvar_ref[:, None]
        + np.exp(logvar_ref[:, None] - p_logvar)
        + (mean_ref - p_mean) ** 2 * np.exp(-p_logvar)
    )
    kl = kl.mean(-1) / np.log(2)
    cdf = lambda z: 0.5 * (1 + np.tanh(np.sqrt(2 / np.pi) * (z + 0.044715 * z**3)))  # noqa: E731
    inv = np.exp(-0.5 * p_logvar)
    cp, cm = cdf(inv * (x0 - p_mean + 1 / 255)), cdf(inv * (x0 - p_mean - 1 / 255))
    log = lambda a: np.log(np.maximum(a, 1e-12))  # noqa: E731
    logp = np.where(x0 < -0.999, log(cp), np.where(x0 > 0.999, log(1 - cm), log(cp - cm)))
    nll = -logp.mean(-1) / np.log(2)
    vb_ref = np.where(t == 0, nll, kl)
    out = jnp.asarray(np.concatenate([eps, v], -1), jnp.float32)
    vb = gd.vb_terms_bpd(d, out, jnp.asarray(x0, jnp.float32), jnp.asarray(xt_ref, jnp.float32), jnp.asarray(t))
    np.testing.assert_allclose(vb, vb_ref, rtol=2e-3, atol=2e-4)


def test_hybrid_loss_stops_gradient_of_vb_through_the_mean():
    d = gd.make_diffusion(1000, "", "cosine")
    k = jax.random.split(jax.random.key(0), 3)
    x0 = jax.random.uniform(k[0], (32, 3), minval=-1, maxval=1)
    t = jax.random.randint(k[1], (32,), 1, 1000)
    noise = jax.random.normal(k[2], (32, 3))

    def vb_of(eps, v):
        return gd.training_losses(d, lambda x, tt: jnp.concatenate([eps, v], -1), x0, t, noise)["vb"].sum()

    eps0, v0 = jnp.zeros((32, 3)), jnp.zeros((32, 3))
    g_eps, g_v = jax.grad(vb_of, argnums=(0, 1))(eps0, v0)
    assert float(jnp.abs(g_eps).max()) == 0.0 and float(jnp.abs(g_v).max()) > 0.0
    losses = gd.training_losses(d, lambda x, tt: jnp.concatenate([noise, v0], -1), x0, t, noise)
    np.testing.assert_allclose(losses["mse"], 0.0, atol=1e-12)
    np.testing.assert_allclose(losses["loss"], losses["vb"], rtol=1e-6)


@pytest.mark.parametrize("steps,std_rtol", [("100", 0.1), ("1000", 0.03)])
def test_sampler_with_exact_eps_recovers_gaussian_target(steps, std_rtol):
    """Exact eps + the posterior variance (v = -1): ancestral sampling recovers N(mu, sigma^2);
    coarse respacing with the small variance slightly under-disperses, as DDPM does."""
    mu = jnp.array([0.3, -0.5])
    sigma = jnp.array([0.2, 0.4])
    base_ac = jnp.asarray(np.cumprod(1 - np_cosine_betas(1000)), jnp.float32)
    d = gd.make_diffusion(1000, steps, "cosine")

    def exact(x, t_orig):  # E[eps | x_t] for x0 ~ N(mu, sigma^2); v=-1 -> posterior variance
        a = base_ac[t_orig][:, None]
        eps = jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * mu) / (a * sigma**2 + 1 - a)
        return jnp.concatenate([eps, -jnp.ones_like(eps)], -1)

    n = 8000
    k0, k1 = jax.random.split(jax.random.key(1))
    x = jax.jit(lambda k0, k1: gd.p_sample_loop(d, exact, jax.random.normal(k0, (n, 2)), k1))(k0, k1)
    np.testing.assert_allclose(x.mean(0), mu, atol=0.02)
    np.testing.assert_allclose(x.std(0), sigma, rtol=std_rtol)


def test_x0_clip_bounds_sampling_from_an_imperfect_eps():
    """An eps model 20 % off at every step: unclipped cosine-schedule sampling explodes at t~999
    (x0 = x_t / sqrt(abar) ~ 2e4 x_t); x0_clip keeps every x0 and the sample within the clip."""
    import jax
    import jax.numpy as jnp

    from uva_jax.models import diffusion as gd

    d = gd.make_diffusion(1000, "100", "cosine")
    fn = lambda x, t: jnp.concatenate([1.2 * x, jnp.zeros_like(x)], -1)  # noqa: E731
    noise = jax.random.normal(jax.random.key(0), (256, 4))
    first = jnp.full((256,), d.num_steps - 1)
    raw = gd.p_mean_variance(d, fn(noise, None), noise, first, False)  # the first sampling step
    assert float(jnp.std(raw["pred_xstart"])) > 1e3 and float(jnp.std(raw["mean"])) > 10.0
    p = gd.p_mean_variance(d, fn(noise, None), noise, first, False, 5.0)
    assert float(jnp.abs(p["pred_xstart"]).max()) <= 5.0 and float(jnp.std(p["mean"])) < 1.0
    clipped = gd.p_sample_loop(d, fn, noise, jax.random.key(1), temperature=0.0, x0_clip=5.0)
    assert float(jnp.abs(clipped).max()) <= 5.0 + 1e-3


def test_sampling_loop_unroll_does_not_change_the_sample():
    """``unroll`` (1, a divisor, a non-divisor, 0 = full) changes only how the loop is compiled."""
    import jax
    import jax.numpy as jnp

    from uva_jax.models import diffusion as gd

    d = gd.make_diffusion(1000, "10", "cosine")
    fn = lambda x, t: jnp.concatenate([0.5 * x + 1e-3 * t[:, None], jnp.zeros_like(x)], -1)  # noqa: E731
    noise = jax.random.normal(jax.random.key(0), (8, 3))
    run = jax.jit(lambda u: gd.p_sample_loop(d, fn, noise, jax.random.key(1), unroll=u), static_argnums=0)
    ref = np.asarray(run(1))
    for u in (2, 3, 0):
        np.testing.assert_allclose(np.asarray(run(u)), ref, rtol=1e-5, atol=1e-5)  # XLA may fuse differently
