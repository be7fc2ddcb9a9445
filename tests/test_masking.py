"""Mask-ratio distribution, tube masks and the iterative unmasking schedule."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from uva_jax.models import masking


def test_mask_ratio_is_the_official_truncated_normal():
    r = masking.sample_mask_ratio(jax.random.key(0), 0.7, 0.25, (40000,))
    assert float(r.min()) >= 0.7 and float(r.max()) <= 1.0
    ref = scipy.stats.truncnorm((0.7 - 1.0) / 0.25, 0, loc=1.0, scale=0.25)
    assert abs(float(r.mean()) - ref.mean()) < 3e-3
    assert abs(float(r.std()) - ref.std()) < 3e-3


def test_tube_mask_counts_and_per_batch_ratio():
    b, s = 6, 256
    for seed in range(5):
        m = masking.random_tube_mask(jax.random.key(seed), b, s, 0.7)
        counts = np.asarray(m.sum(-1))
        assert len(set(counts.tolist())) == 1  # one ratio per batch (official)
        assert math.ceil(0.7 * s) <= counts[0] <= s
        assert len({tuple(np.flatnonzero(row)) for row in np.asarray(m)}) > 1  # per-example orders
    m = masking.random_tube_mask(jax.random.key(9), 64, s, 0.7, per_example=True)
    assert len(set(np.asarray(m.sum(-1)).tolist())) > 1


def test_mask_from_orders_masks_the_first_positions_of_each_order():
    orders = masking.sample_orders(jax.random.key(3), 4, 10)
    m = masking.mask_from_orders(orders, jnp.array([0, 3, 7, 10]))
    for i, n in enumerate([0, 3, 7, 10]):
        assert set(np.flatnonzero(m[i])) == set(np.asarray(orders[i, :n]).tolist())


def test_unmask_schedule_matches_official_formula():
    assert masking.unmask_schedule(256, 1).tolist() == [256, 0]
    c = masking.unmask_schedule(256, 8)
    official = [math.floor(256 * math.cos(math.pi / 2 * (k + 1) / 8)) for k in range(7)]
    expect = [256] + [max(1, min(255, ml)) for ml in official] + [0]
    assert c.tolist() == expect
    assert np.all(np.diff(c) < 0)  # every iteration reveals at least one position
    assert masking.unmask_schedule(4, 4).tolist() == [4, 3, 2, 1, 0]
    with pytest.raises(ValueError):
        masking.unmask_schedule(4, 5)
