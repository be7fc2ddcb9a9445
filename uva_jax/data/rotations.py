"""Rotation representations for absolute robot actions (numpy, batched over leading axes).

The official robomimic / LIBERO datasets train on absolute actions ``[pos (3), rot6d (6),
gripper (1)]``: the axis-angle rotation of the raw 7-d action becomes the first two **rows** of its
rotation matrix (pytorch3d's ``matrix_to_rotation_6d`` convention, through which DP's and UVA's
``RotationTransformer`` go); a rot6d vector maps back by Gram-Schmidt on those rows. Dual-arm
actions (14-d) are two such 7-d blocks.
"""

from __future__ import annotations

import numpy as np


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis * angle -> (..., 3, 3) rotation matrices (Rodrigues; R @ x rotates x)."""
    v = np.asarray(v, np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    small = theta < 1e-8
    k = v / np.where(small, 1.0, theta)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    kmat = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*v.shape[:-1], 3, 3)
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), kmat.shape)
    r = eye + s * kmat + (1 - c) * (kmat @ kmat)
    # near zero: first order in v (exact to O(|v|^2))
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    first = eye + np.stack([zero, -vz, vy, vz, zero, -vx, -vy, vx, zero], -1).reshape(kmat.shape)
    return np.where(small[..., None], first, r)


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis * angle, angle in [0, pi]."""
    r = np.asarray(r, np.float64)
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(theta)
    out = np.where((sin > 1e-6)[..., None], w * (theta / (2 * np.where(sin > 1e-6, sin, 1.0)))[..., None], w / 2)
    # near pi the antisymmetric part vanishes: the axis from the symmetric part,
    # (R + R^T) / 2 - cos I = (1 - cos) k k^T, its sign from the antisymmetric part
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        b = (r + np.swapaxes(r, -1, -2)) / 2 - cos[..., None, None] * np.eye(3)
        i = np.argmax(np.diagonal(b, axis1=-2, axis2=-1), -1)
        col = np.take_along_axis(b, i[..., None, None].repeat(3, -1), -2)[..., 0, :]
        norm = np.linalg.norm(col, axis=-1, keepdims=True)
        axis = col / np.where(norm > 0, norm, 1.0)  # (rows away from pi are not used)
        sign = np.where(np.sum(axis * w, -1, keepdims=True) < 0, -1.0, 1.0)
        out = np.where(near_pi[..., None], sign * axis * theta[..., None], out)
    return out


def matrix_to_rot6d(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two rows."""
    r = np.asarray(r)
    return r[..., :2, :].reshape(*r.shape[:-2], 6)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two rows, the third their cross product."""
    d6 = np.asarray(d6, np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    # norms clamped at 1e-12 as pytorch3d's F.normalize: degenerate input gives zeros, never NaN
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-12)
    b2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = b2 / np.maximum(np.linalg.norm(b2, axis=-1, keepdims=True), 1e-12)
    return np.stack([b1, b2, np.cross(b1, b2)], -2)


def _per_arm(actions: np.ndarray, width: int, rot: slice, convert, name: str, layout: str) -> np.ndarray:
    """Apply ``convert`` to the rotation part ``rot`` of each ``width``-d arm block of ``actions``."""
    a = np.asarray(actions, np.float64)
    if a.shape[-1] not in (width, 2 * width):
        raise ValueError(f"{name} actions must be {width}-d (or {2 * width}-d dual arm) {layout}; got {a.shape}")
    arms = a.reshape(*a.shape[:-1], -1, width)
    out = np.concatenate([arms[..., : rot.start], convert(arms[..., rot]), arms[..., rot.stop :]], -1)
    return out.reshape(*a.shape[:-1], -1).astype(np.float32)


def abs_actions_to_rot6d(actions: np.ndarray) -> np.ndarray:
    """(T, 7) ``[pos, axis-angle, gripper]`` -> (T, 10) ``[pos, rot6d, gripper]``; (T, 14) dual arm
    -> (T, 20)."""
    to6 = lambda r: matrix_to_rot6d(axis_angle_to_matrix(r))  # noqa: E731
    return _per_arm(actions, 7, slice(3, 6), to6, "absolute", "[pos, axis-angle, gripper]")


def rot6d_actions_to_abs(actions: np.ndarray) -> np.ndarray:
    """The inverse for a robot or simulator: (T, 10) -> (T, 7), (T, 20) -> (T, 14)."""
    to_aa = lambda r: matrix_to_axis_angle(rot6d_to_matrix(r))  # noqa: E731
    return _per_arm(actions, 10, slice(3, 9), to_aa, "rot6d", "[pos, rot6d, gripper]")
