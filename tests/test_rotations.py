"""Absolute-action rotation layouts (``uva_jax.data.rotations``) against scipy's rotations and the
pytorch3d conventions the official datasets use (rot6d = the first two rows of the matrix)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uva_jax.data import rotations as rot


def _rotvecs(n: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, n - 4), [0.0, 1e-9, np.pi - 1e-7, np.pi]])
    return axes * angles[:, None]


def test_axis_angle_matrix_round_trip_matches_scipy():
    v = _rotvecs()
    m = rot.axis_angle_to_matrix(v)
    np.testing.assert_allclose(m, Rotation.from_rotvec(v).as_matrix(), atol=1e-9)
    back = rot.matrix_to_axis_angle(m)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(back), m, atol=1e-6)  # same rotation (at pi: +-axis)
    ok = np.linalg.norm(v, axis=-1) < np.pi - 1e-3
    np.testing.assert_allclose(back[ok], v[ok], atol=1e-8)


def test_rot6d_is_the_first_two_rows():
    m = rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))  # 90 degrees about z
    np.testing.assert_allclose(rot.matrix_to_rot6d(m), [0, -1, 0, 1, 0, 0], atol=1e-12)
    v = _rotvecs(seed=1)
    m = rot.axis_angle_to_matrix(v)
    np.testing.assert_allclose(rot.rot6d_to_matrix(rot.matrix_to_rot6d(m)), m, atol=1e-12)
    noisy = rot.matrix_to_rot6d(m) * 1.7 + 1e-3  # Gram-Schmidt projects back to a rotation
    r = rot.rot6d_to_matrix(noisy)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def test_abs_actions_to_rot6d_and_back():
    rng = np.random.default_rng(2)
    v = _rotvecs(50, seed=3)
    a7 = np.concatenate([rng.uniform(-1, 1, (50, 3)), v, rng.uniform(-1, 1, (50, 1))], -1)
    a10 = rot.abs_actions_to_rot6d(a7)
    assert a10.shape == (50, 10) and a10.dtype == np.float32
    np.testing.assert_allclose(a10[:, :3], a7[:, :3], rtol=1e-6)
    np.testing.assert_allclose(a10[:, 9], a7[:, 6], rtol=1e-6)
    np.testing.assert_allclose(a10[:, 3:9], Rotation.from_rotvec(v).as_matrix()[:, :2, :].reshape(50, 6), atol=1e-6)
    back = rot.rot6d_actions_to_abs(a10)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(back[:, 3:6]), rot.axis_angle_to_matrix(v), atol=1e-5)
    dual = rot.abs_actions_to_rot6d(np.concatenate([a7, a7[::-1]], -1))  # 14-d: two arms
    np.testing.assert_allclose(dual, np.concatenate([a10, a10[::-1]], -1))
    with pytest.raises(ValueError, match="7-d"):
        rot.abs_actions_to_rot6d(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="10-d"):
        rot.rot6d_actions_to_abs(np.zeros((3, 7)))


def test_degenerate_rot6d_gives_no_nan():
    """As pytorch3d's normalize (norms clamped at 1e-12): zeros in, finite out, never NaN."""
    r = rot.rot6d_to_matrix(np.zeros((2, 6)))
    assert np.isfinite(r).all()
    assert np.isfinite(rot.rot6d_actions_to_abs(np.zeros((1, 10)))).all()
