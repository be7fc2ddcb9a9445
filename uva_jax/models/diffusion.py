"""Gaussian diffusion (IDDPM / ADM / DiT semantics, as used by MAR and UVA), pure JAX.

Schedules are computed in float64 numpy, exactly like the official code, then stored as float32
device arrays in a pytree, so the whole sampling loop runs inside ``jit`` (``lax.fori_loop``)
with no host work per step.

Conventions (official): epsilon prediction, learned-range variance (the net outputs 2C channels:
eps and v in [-1, 1] interpolating log(beta~) .. log(beta)), hybrid loss = eps-MSE + VLB (in bits,
with a stop-gradient on the mean), the model always receives the *original* timestep index.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
# model_fn(x_t, t_original) -> (N, 2C) = [eps, v]
ModelFn = Callable[[Array, Array], Array]


# ---- schedules (numpy float64) ---------------------------------------------------------------
def betas_for_alpha_bar(n: int, alpha_bar: Callable[[float], float], max_beta: float = 0.999) -> np.ndarray:
    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)]
    return np.array(betas, dtype=np.float64)


def named_beta_schedule(name: str, n: int) -> np.ndarray:
    if name == "cosine":
        return betas_for_alpha_bar(n, lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2)
    if name == "linear":
        scale = 1000 / n
        return np.linspace(scale * 0.0001, scale * 0.02, n, dtype=np.float64)
    raise ValueError(f"unknown noise schedule {name!r} (expected 'cosine' or 'linear')")


def space_timesteps(num_timesteps: int, section_counts: str | list[int]) -> set[int]:
    """The official/IDDPM respacing rule ("100", "10,15,20", "ddim25")."""
    if isinstance(section_counts, str):
        if section_counts.startswith("ddim"):
            desired = int(section_counts[len("ddim") :])
            for i in range(1, num_timesteps):
                if len(range(0, num_timesteps, i)) == desired:
                    return set(range(0, num_timesteps, i))
            raise ValueError(f"cannot create exactly {desired} steps with an integer stride")
        section_counts = [int(x) for x in section_counts.split(",")]
    size_per = num_timesteps // len(section_counts)
    extra = num_timesteps % len(section_counts)
    start, steps = 0, []
    for i, count in enumerate(section_counts):
        size = size_per + (1 if i < extra else 0)
        if size < count:
            raise ValueError(f"cannot divide section of {size} steps into {count}")
        stride = 1 if count <= 1 else (size - 1) / (count - 1)
        cur = 0.0
        for _ in range(count):
            steps.append(start + round(cur))
            cur += stride
        start += size
    return set(steps)


def respaced_betas(base_betas: np.ndarray, use_timesteps: set[int]) -> tuple[np.ndarray, np.ndarray]:
    """Betas of the respaced process (recomputed from alpha-bar) and the timestep map."""
    alphas_cumprod = np.cumprod(1.0 - base_betas)
    last, new_betas, tmap = 1.0, [], []
    for i, ac in enumerate(alphas_cumprod):
        if i in use_timesteps:
            new_betas.append(1 - ac / last)
            last = ac
            tmap.append(i)
    return np.array(new_betas, dtype=np.float64), np.array(tmap, dtype=np.int64)


def schedule_arrays(betas: np.ndarray) -> dict[str, np.ndarray]:
    """All per-step coefficients in float64 (GaussianDiffusion.__init__)."""
    betas = np.asarray(betas, dtype=np.float64)
    alphas = 1.0 - betas
    ac = np.cumprod(alphas)
    ac_prev = np.append(1.0, ac[:-1])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    post_logvar = np.log(np.append(post_var[1], post_var[1:])) if len(post_var) > 1 else np.array([np.log(betas[0])])
    return {
        "betas": betas,
        "log_betas": np.log(betas),
        "alphas_cumprod": ac,
        "alphas_cumprod_prev": ac_prev,
        "sqrt_alphas_cumprod": np.sqrt(ac),
        "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - ac),
        "sqrt_recip_alphas_cumprod": np.sqrt(1.0 / ac),
        "sqrt_recipm1_alphas_cumprod": np.sqrt(1.0 / ac - 1),
        "posterior_variance": post_var,
        "posterior_log_variance_clipped": post_logvar,
        "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
        "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
    }


@struct.dataclass
class Diffusion:
    """A (possibly respaced) diffusion process; every array is (num_steps,) float32.

    Arrays are kept as host numpy constants (safe to cache across traces); inside ``jit`` they
    become device constants of the compiled program."""

    betas: Array
    log_betas: Array
    alphas_cumprod: Array
    alphas_cumprod_prev: Array
    sqrt_alphas_cumprod: Array
    sqrt_one_minus_alphas_cumprod: Array
    sqrt_recip_alphas_cumprod: Array
    sqrt_recipm1_alphas_cumprod: Array
    posterior_variance: Array
    posterior_log_variance_clipped: Array
    posterior_mean_coef1: Array
    posterior_mean_coef2: Array
    timestep_map: Array  # (num_steps,) int32: original step index fed to the model

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


def make_diffusion(train_steps: int = 1000, respacing: str | None = "", schedule: str = "cosine") -> Diffusion:
    """``create_diffusion(timestep_respacing, noise_schedule)``; "" or None = no respacing."""
    base = named_beta_schedule(schedule, train_steps)
    spec = respacing if respacing not in (None, "") else [train_steps]
    betas, tmap = respaced_betas(base, space_timesteps(train_steps, spec))
    arrs = schedule_arrays(betas)
    return Diffusion(
        **{k: np.asarray(v, np.float32) for k, v in arrs.items()},
        timestep_map=np.asarray(tmap, np.int32),
    )


# ---- elementwise math ----------------------------------------------------------------------------
def _ex(arr: Array, t: Array, x: Array) -> Array:
    """Gather per-row coefficients and broadcast to x's shape (``_extract_into_tensor``)."""
    v = jnp.asarray(arr)[t]
    return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def q_sample(d: Diffusion, x0: Array, t: Array, noise: Array) -> Array:
    return _ex(d.sqrt_alphas_cumprod, t, x0) * x0 + _ex(d.sqrt_one_minus_alphas_cumprod, t, x0) * noise


def q_posterior_mean_variance(d: Diffusion, x0: Array, xt: Array, t: Array) -> tuple[Array, Array, Array]:
    mean = _ex(d.posterior_mean_coef1, t, xt) * x0 + _ex(d.posterior_mean_coef2, t, xt) * xt
    return mean, _ex(d.posterior_variance, t, xt), _ex(d.posterior_log_variance_clipped, t, xt)


def predict_xstart_from_eps(d: Diffusion, xt: Array, t: Array, eps: Array) -> Array:
    return _ex(d.sqrt_recip_alphas_cumprod, t, xt) * xt - _ex(d.sqrt_recipm1_alphas_cumprod, t, xt) * eps


def learned_range_log_variance(d: Diffusion, v: Array, t: Array) -> Array:
    min_log = _ex(d.posterior_log_variance_clipped, t, v)
    max_log = _ex(d.log_betas, t, v)
    frac = (v + 1.0) / 2.0
    return frac * max_log + (1.0 - frac) * min_log


def p_mean_variance(
    d: Diffusion, out: Array, xt: Array, t: Array, clip_denoised: bool, x0_clip: float = 0.0
) -> dict[str, Array]:
    """Model output (N, 2C) -> mean, log-variance and x0 prediction of p(x_{t-1} | x_t).

    ``clip_denoised``: x0 clipped to [-1, 1] (official, actions). ``x0_clip > 0``: x0 clipped to
    [-x0_clip, x0_clip] (not official; see DiffusionHeadConfig.x0_clip)."""
    c = xt.shape[-1]
    eps, v = out[..., :c], out[..., c:]
    log_var = learned_range_log_variance(d, v, t)
    x0 = predict_xstart_from_eps(d, xt, t, eps)
    if clip_denoised:
        x0 = jnp.clip(x0, -1.0, 1.0)
    elif x0_clip > 0:
        x0 = jnp.clip(x0, -x0_clip, x0_clip)
    mean, _, _ = q_posterior_mean_variance(d, x0, xt, t)
    return {"mean": mean, "log_variance": log_var, "pred_xstart": x0}


def normal_kl(mean1: Array, logvar1: Array, mean2: Array, logvar2: Array) -> Array:
    return 0.5 * (-1.0 + logvar2 - logvar1 + jnp.exp(logvar1 - logvar2) + (mean1 - mean2) ** 2 * jnp.exp(-logvar2))


def _approx_std_normal_cdf(x: Array) -> Array:
    return 0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def discretized_gaussian_log_likelihood(x: Array, means: Array, log_scales: Array) -> Array:
    centered = x - means
    inv_std = jnp.exp(-log_scales)
    cdf_plus = _approx_std_normal_cdf(inv_std * (centered + 1.0 / 255.0))
    cdf_min = _approx_std_normal_cdf(inv_std * (centered - 1.0 / 255.0))
    log_cdf_plus = jnp.log(jnp.maximum(cdf_plus, 1e-12))
    log_one_minus_cdf_min = jnp.log(jnp.maximum(1.0 - cdf_min, 1e-12))
    log_delta = jnp.log(jnp.maximum(cdf_plus - cdf_min, 1e-12))
    return jnp.where(x < -0.999, log_cdf_plus, jnp.where(x > 0.999, log_one_minus_cdf_min, log_delta))


def vb_terms_bpd(d: Diffusion, out: Array, x0: Array, xt: Array, t: Array) -> Array:
    """Per-row VLB term in bits: KL(q(x_{t-1}|x_t,x_0) || p) for t > 0, decoder NLL at t == 0."""
    true_mean, _, true_logvar = q_posterior_mean_variance(d, x0, xt, t)
    p = p_mean_variance(d, out, xt, t, clip_denoised=False)
    kl = jnp.mean(normal_kl(true_mean, true_logvar, p["mean"], p["log_variance"]), axis=-1) / math.log(2.0)
    nll = -discretized_gaussian_log_likelihood(x0, p["mean"], 0.5 * p["log_variance"])
    nll = jnp.mean(nll, axis=-1) / math.log(2.0)
    return jnp.where(t == 0, nll, kl)


def training_losses(d: Diffusion, model_fn: ModelFn, x0: Array, t: Array, noise: Array) -> dict[str, Array]:
    """Hybrid loss per row (``LossType.MSE`` with ``LEARNED_RANGE``): mse + vb (not rescaled)."""
    xt = q_sample(d, x0, t, noise)
    out = model_fn(xt, jnp.asarray(d.timestep_map)[t]).astype(jnp.float32)
    c = x0.shape[-1]
    eps, v = out[..., :c], out[..., c:]
    frozen = jnp.concatenate([jax.lax.stop_gradient(eps), v], axis=-1)
    vb = vb_terms_bpd(d, frozen, x0, xt, t)
    mse = jnp.mean((noise - eps) ** 2, axis=-1)
    return {"loss": mse + vb, "mse": mse, "vb": vb}


def loop_timesteps(d: Diffusion) -> np.ndarray:
    """The model timestep of each ``p_sample_loop`` iteration j (= ``timestep_map[n - 1 - j]``)."""
    return np.asarray(d.timestep_map)[::-1].copy()


def p_sample_loop(
    d: Diffusion,
    model_fn: ModelFn,
    noise: Array,
    key: Array,
    *,
    temperature: float | Array = 1.0,
    clip_denoised: bool = False,
    x0_clip: float = 0.0,
    unroll: int = 1,
    step_inputs: Any = None,
    inpaint: tuple[Array, Array] | None = None,
) -> Array:
    """Ancestral sampling from ``noise`` over all (respaced) steps in one ``fori_loop``.

    The initial noise is not scaled; the per-step noise is multiplied by ``temperature`` (official).
    ``unroll``: the loop's unroll factor (0 = all steps unrolled); the result does not depend on it.
    ``step_inputs``: optional pytree with a leading axis of ``num_steps``, one slice per loop step
    ``j`` (model step ``loop_timesteps(d)[j]``), computed before the loop; ``model_fn`` is then
    called as ``model_fn(x, t, step_inputs[j])``.
    ``inpaint``: ``(known, weight)``, known x0 values (rows, C) and per-row (or per-entry) weights
    in [0, 1] that broadcast against them: after every step the sample is replaced by
    ``weight * q(x_{t-1} | known) + (1 - weight) * x_{t-1}`` (RePaint's replacement with a soft
    mask; ``known`` itself after the last step), so weight-1 entries end exactly at ``known``
    and weight-0 entries are untouched: with all weights 0 the result equals the plain loop's.
    Its noise comes from keys folded off the loop's, so the plain stream is not shifted.
    """
    n = d.num_steps
    rows = noise.shape[:-1]
    if inpaint is not None:
        known = jnp.asarray(inpaint[0], jnp.float32)
        weight = jnp.broadcast_to(jnp.asarray(inpaint[1], jnp.float32), known.shape)
        if known.shape != noise.shape:
            raise ValueError(f"inpaint: known values {known.shape} do not match the sample {noise.shape}")

    def replace(x: Array, i: Array, key: Array) -> Array:
        if inpaint is None:
            return x
        prev = jnp.maximum(i - 1, 0)
        eps = jax.random.normal(jax.random.fold_in(key, 1), x.shape, x.dtype)
        noisy = q_sample(d, known, jnp.full(rows, prev, jnp.int32), eps)
        target = jnp.where(i > 0, noisy, known)
        return weight * target + (1.0 - weight) * x

    def body(j: int, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        x, k = carry
        k, sub = jax.random.split(k)
        i = n - 1 - j
        t = jnp.full(rows, i, jnp.int32)
        tm = jnp.asarray(d.timestep_map)[t]
        if step_inputs is None:
            out = model_fn(x, tm)
        else:
            out = model_fn(x, tm, jax.tree_util.tree_map(lambda a: a[j], step_inputs))
        out = out.astype(jnp.float32)
        p = p_mean_variance(d, out, x, t, clip_denoised, x0_clip)
        z = jax.random.normal(sub, x.shape, x.dtype)
        nonzero = (i != 0).astype(x.dtype)
        x = p["mean"] + nonzero * jnp.exp(0.5 * p["log_variance"]) * z * temperature
        return replace(x, i, sub), k

    u = n if unroll == 0 else max(1, min(int(unroll), n))
    x, _ = jax.lax.fori_loop(0, n, body, (noise.astype(jnp.float32), key), unroll=u)
    return x


def cfg_model_fn(model_fn_cond: ModelFn, model_fn_uncond: ModelFn, scale: float | Array, c: int) -> ModelFn:
    """Classifier-free guidance on eps (first C channels); the variance comes from the conditional branch.

    Mirrors ``SimpleMLPAdaLN.forward_with_cfg`` but with a real unconditional branch.
    """

    def fn(x: Array, t: Array) -> Array:
        oc = model_fn_cond(x, t)
        ou = model_fn_uncond(x, t)
        eps = ou[..., :c] + scale * (oc[..., :c] - ou[..., :c])
        return jnp.concatenate([eps, oc[..., c:]], axis=-1)

    return fn
