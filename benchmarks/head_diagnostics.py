"""How a trained UVA checkpoint's diffusion heads use their condition Z (docs/RESULTS.md, "A 4x
longer CPU run"):

    python benchmarks/head_diagnostics.py --checkpoint RUN/uva/checkpoints --data RUN/data [--windows 64]
    python benchmarks/head_diagnostics.py --checkpoint RUN/uva/checkpoints       # no data: 6. only

Prints, on held-out (video) and training (actions) windows:
1. the video head's eps / x0 relative errors per diffusion step t (all future tokens masked);
2. video x0 errors with each window's own Z and with another window's Z;
3. the action head's x0 RMS error with own / other Z, and the policy loss with the true history
   and with another window's;
4. how much the history tokens, Z and the action aggregator's output vary across windows
   (std over windows / mean magnitude), at random init and trained;
5. the gradient norms of the policy loss per parameter group;
6. the action aggregator's liveness: how many ``conv_0`` units fire (pre-activation > 0) for some
   token of some window, and the fraction of its pre-activations that are positive (with the
   official ReLU, 0 units = a dead action path: docs/FIDELITY.md "Dead aggregator"). Without
   ``--data`` it runs alone, on random latent windows of the model's input spec;
7. the policy's sampled action chunks (the config's sampler, teacher-forced on recorded history
   frames) against the recorded actions, in env units, beside holding the agent still (the
   current agent position as every target), on train and held-out windows. A policy whose chunks
   miss by more than holding still does not fit its own demonstrations, whatever its loss says.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from uva_jax.evaluation.heldout import heldout_windows, history_obs, load_checkpoint  # noqa: E402
from uva_jax.models import diffusion as gd  # noqa: E402
from uva_jax.training import diagnostics  # noqa: E402


def rel(a, b) -> float:
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", default=None, help="the run's dataset (without it: the liveness probe only)")
    p.add_argument("--windows", type=int, default=64)
    args = p.parse_args()
    ld = load_checkpoint(args.checkpoint)
    m, params, cfg = ld.model, ld.params, ld.model.config
    if args.data is None:
        from uva_jax.models.spec import fake_batch

        liveness(
            m, params, fake_batch(cfg, args.windows, seed=0, moments=True), f"{args.windows} random latent windows"
        )
        return 0
    net = m._net(params)
    d = gd.make_diffusion(cfg.video_head.train_steps, "", cfg.video_head.noise_schedule)
    n = args.windows
    full_mask = jnp.ones((n, cfg.tokens_per_frame), bool)
    other = jnp.roll(jnp.arange(n), 7)

    def batch_of(split: str) -> dict:
        w, _ = heldout_windows(args.data, split, ld.spec, n, 0)
        acts = ld.action_normalizer.normalize(w["actions"]) if ld.action_normalizer else w["actions"]
        out = {
            **{k: jnp.asarray(v) for k, v in history_obs(ld, w).items()},
            "future_frames": jnp.asarray(w["future_frames"]),
            "actions": jnp.asarray(acts, jnp.float32),
        }
        raw[split] = w
        return out

    raw: dict[str, dict] = {}

    cfg_split = "val"
    val = batch_of(cfg_split)
    z = m.features(params, val, jax.random.key(0), mode="video", mask=full_mask)
    x0 = m._tokens(params, val, "future", jax.random.key(1))
    x0, zz = x0.reshape(-1, x0.shape[-1]), z.reshape(-1, z.shape[-1])
    zo = z[other].reshape(-1, z.shape[-1])
    print(f"video head, {n} {cfg_split} windows (future token std {float(x0.std()):.3f})")
    print(f"{'t':>5} {'eps err':>8} {'x0 err':>9} {'x0 err, other Z':>16}")
    for t in (999, 990, 950, 800, 500, 200, 50, 5):
        eps = jax.random.normal(jax.random.key(t), x0.shape)
        tt = jnp.full((x0.shape[0],), t)
        xt = gd.q_sample(d, x0, tt, eps)
        out = net.video_head(xt, tt, zz)[:, : x0.shape[1]]
        out_o = net.video_head(xt, tt, zo)[:, : x0.shape[1]]
        e_own = rel(gd.predict_xstart_from_eps(d, xt, tt, out), x0)
        e_oth = rel(gd.predict_xstart_from_eps(d, xt, tt, out_o), x0)
        print(f"{t:>5} {rel(out, eps):>8.3f} {e_own:>9.3f} {e_oth:>16.3f}")

    tr = batch_of("train")
    z = m.features(params, tr, jax.random.key(0), mode="policy", mask=full_mask)
    a0 = tr["actions"].reshape(-1, cfg.act_dim)
    print(f"action head, {n} train windows (normalised action std {float(a0.std()):.3f})")
    for name, zc in (("own Z", z), ("other Z", z[other])):
        cond = net.action_head.agg(zc).reshape(a0.shape[0], -1)
        errs = []
        for t in (900, 500, 100):
            eps = jax.random.normal(jax.random.key(t), a0.shape)
            tt = jnp.full((a0.shape[0],), t)
            xt = gd.q_sample(d, a0, tt, eps)
            x0p = gd.predict_xstart_from_eps(d, xt, tt, net.action_head.net(xt, tt, cond)[:, : cfg.act_dim])
            errs.append(f"t={t} {float(jnp.sqrt(jnp.mean((x0p - a0) ** 2))):.3f}")
        print(f"  x0 RMS error, {name}: " + ", ".join(errs))

    def loss(p_, b_):
        return m.compute_loss(p_, b_, jax.random.key(0), mode="policy", train=False)[0]

    # 8 (t, noise) draws of the same windows, true vs another window's history
    gap = diagnostics.conditioning_gap(m, params, [tr] * 8)
    t, o, d = gap["true"], gap["shuffled"], gap["gap"]
    print(f"  policy loss: true history {t:.5f}, another window's {o:.5f} (gap {d:+.5f})")
    g = jax.grad(loss)(params, tr)
    norms = {k: float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(v)))) for k, v in g.items() if k != "vae"}
    print("  policy-loss gradient norms: " + ", ".join(f"{k} {v:.3g}" for k, v in norms.items()))

    init = m.init(jax.random.key(0))
    init["vae"] = params["vae"]
    print("variation across windows (std over windows / mean magnitude)")
    for name, p_ in (("init", init), ("trained", params)):
        sp = diagnostics.aggregator_spread(m, p_, tr)
        print(f"  {name:>7}: history tokens {sp['history']:.3f}, Z {sp['z']:.3f}, aggregator {sp['aggregator']:.3f}")
    liveness(m, params, tr, f"{n} train windows")
    chunk_errors(m, params, ld.action_normalizer, {"train": tr, cfg_split: val}, raw)
    return 0


def chunk_errors(m, params, normalizer, batches: dict, raw: dict) -> None:
    """7.: sampled chunks vs the recorded actions and vs holding still, env units, per chunk index."""
    sample = jax.jit(m.sample_actions)
    print("sampled chunks vs the recorded actions (RMS over windows, env units; per action of the chunk)")
    for split, b in batches.items():
        a = sample(params, {k: b[k] for k in ("history_frames", "agent_pos") if k in b}, jax.random.key(2))
        a = normalizer.unnormalize(np.asarray(a)) if normalizer else np.asarray(a)
        truth = np.asarray(raw[split]["actions"], np.float64)
        err = np.sqrt(np.mean(np.sum((a - truth) ** 2, -1), 0))
        row = f"  {split:>5}: policy " + " ".join(f"{e:6.1f}" for e in err)
        if raw[split].get("agent_pos") is not None:
            hold = np.asarray(raw[split]["agent_pos"], np.float64)[:, -1:, :]
            row += " | holding still " + " ".join(
                f"{e:6.1f}" for e in np.sqrt(np.mean(np.sum((hold - truth) ** 2, -1), 0))
            )
        print(row)


def liveness(m, params, batch, what: str) -> None:
    cfg = m.config
    b = next(iter(batch.values())).shape[0]
    z = m.features(params, batch, jax.random.key(0), mode="policy", mask=jnp.ones((b, cfg.tokens_per_frame), bool))
    agg = m._net(params).action_head.agg
    pre = agg.conv_0(z.reshape(b * cfg.n_future, cfg.grid, cfg.grid, -1))
    alive = diagnostics.conv_alive_units(m, params, batch)
    print(
        f"action aggregator ({cfg.action_agg_act}), {what}: conv_0 units alive {int(alive.sum())} / {alive.size}, "
        f"pre-activations > 0: {float((pre > 0).mean()):.1%}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
