"""The committed CPU-trained policy (``checkpoints/pusht_uva_tiny_cpu``: the ``uva-demo --preset
cpu-hour`` recipe -- 192 top-1 expert episodes, VAE 800 steps, UVA ``tiny`` 10,000 steps -- on the
2-core CPU, 2026-12-21) loads after a clone, answers a policy call, and beats holding the agent
still on the demo's fixed seeds, through the demo's own evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

CKPT = Path(__file__).resolve().parent.parent / "checkpoints" / "pusht_uva_tiny_cpu"


def test_one_policy_call():
    from uva_jax.serving.policy import Policy

    pol = Policy.from_checkpoint(CKPT / "checkpoints")
    s = pol.layout.image_size
    px = np.full((pol.n_obs_steps, s, s, 3), 255, np.uint8)
    a = pol.infer({"pixels": px}, key=0)["actions"]
    assert a.ndim == 2 and a.shape[1] == 2 and a.shape[0] >= pol.n_action_steps
    assert np.isfinite(a).all() and (a >= -10).all() and (a <= 522).all()  # env pixels (0..512)


def test_beats_holding_still_on_the_demo_seeds(tmp_path):
    from uva_jax.cli.demo import evaluate_policy

    r = evaluate_policy(CKPT / "checkpoints", tmp_path, episodes=16, max_steps=300, seed_start=100000)
    hold = r["hold_still"]["mean_score"]
    # measured 2026-12-21: 0.212 against 0.098 for holding still on seeds 100000-100015
    assert r["mean_score"] > hold + 0.05, (r["mean_score"], hold)
