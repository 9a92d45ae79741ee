"""Rigid-body helpers on plain numpy arrays.

Conventions: `aTb` is the 4x4 pose of frame b in frame a (maps points from b to a);
`aRb` its rotation. Batched functions take arrays of shape (..., 4, 4) or (..., 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def rot_x(angle: ArrayLike) -> Array:
    """Rotation matrices about x by `angle` rad, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(a.shape + (3, 3))


def rot_y(angle: ArrayLike) -> Array:
    """Rotation matrices about y by `angle` rad, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def rot_z(angle: ArrayLike) -> Array:
    """Rotation matrices about z by `angle` rad, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(a.shape + (3, 3))


def rpy_to_matrix(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """aRb from intrinsic Z-Y-X Euler angles (yaw, then pitch, then roll), as MAVLink uses."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(R: ArrayLike) -> Array:
    """Inverse of `rpy_to_matrix`: (..., 3) roll, pitch, yaw in rad."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def make_pose(R: ArrayLike, t: ArrayLike) -> Array:
    """Stack rotations (..., 3, 3) and translations (..., 3) into poses (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(aTb: ArrayLike) -> Array:
    """bTa from aTb, batched."""
    aTb = np.asarray(aTb, dtype=float)
    R = aTb[..., :3, :3]
    t = aTb[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(aTb: ArrayLike, b_pts: ArrayLike) -> Array:
    """Map points (..., N, 3) in frame b to frame a with poses (..., 4, 4)."""
    aTb = np.asarray(aTb, dtype=float)
    b_pts = np.asarray(b_pts, dtype=float)
    return np.einsum("...ij,...nj->...ni", aTb[..., :3, :3], b_pts) + aTb[..., None, :3, 3]


def skew(v: ArrayLike) -> Array:
    """Skew-symmetric matrices (..., 3, 3) with skew(v) @ w == cross(v, w)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape(v.shape[:-1] + (3, 3))


def exp_so3(omega: ArrayLike) -> Array:
    """Rodrigues' formula: rotation matrices (..., 3, 3) from rotation vectors (..., 3) in rad."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: ArrayLike) -> Array:
    """Rotation vectors (..., 3) from rotation matrices (angles below pi)."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = np.sin(theta)
    small = s < 1e-8
    factor = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, s)))
    return factor[..., None] * v


def exp_se3(xi: ArrayLike) -> Array:
    """GTSAM's Pose3 Expmap of tangent vectors (..., 6) = (omega, v): poses (..., 4, 4) with
    rotation Exp(omega) and translation J(omega) v, J the left Jacobian of SO(3)."""
    xi = np.asarray(xi, dtype=float)
    w, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    K2 = K @ K
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = np.eye(3) + a * K + b * K2
    T[..., :3, 3] = v + np.einsum("...ij,...j->...i", b * K + c * K2, v)
    T[..., 3, 3] = 1.0
    return T


def log_se3(T: ArrayLike) -> Array:
    """GTSAM's Pose3 Logmap of poses (..., 4, 4): tangent vectors (..., 6) = (omega, u), the
    rotation vector and the translation through the inverse left Jacobian (rotation angles
    below pi)."""
    T = np.asarray(T, dtype=float)
    w = log_so3(T[..., :3, :3])
    t = T[..., :3, 3]
    theta = np.linalg.norm(w, axis=-1)
    small = theta < 1e-10
    safe = np.where(small, 1.0, theta)
    W = skew(w / safe[..., None])
    Wt = np.einsum("...ij,...j->...i", W, t)
    WWt = np.einsum("...ij,...j->...i", W, Wt)
    c = 1.0 - safe / (2.0 * np.tan(0.5 * safe))
    u = t - (0.5 * safe)[..., None] * Wt + c[..., None] * WWt
    return np.concatenate([w, np.where(small[..., None], t, u)], axis=-1)


def adjoint_se3(T: ArrayLike) -> Array:
    """GTSAM's Pose3 AdjointMap (..., 6, 6) of poses (..., 4, 4), [rotation, translation]
    tangents: [[R, 0], [skew(t) R, R]]."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = skew(t) @ R
    return out


def ad_se3(xi: ArrayLike) -> Array:
    """GTSAM's Pose3 adjointMap (..., 6, 6) of tangent vectors (..., 6) = (omega, v):
    [[skew(omega), 0], [skew(v), skew(omega)]]."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    W = skew(xi[..., :3])
    out[..., :3, :3] = W
    out[..., 3:, :3] = skew(xi[..., 3:])
    out[..., 3:, 3:] = W
    return out


def rotation_angle(R: ArrayLike) -> Array:
    """Angle (rad) of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))
