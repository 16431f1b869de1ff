"""Small SO(3) helpers on top of :mod:`scipy.spatial.transform.Rotation`.

All functions are vectorized over leading dimensions. Rotations are 3x3 matrices; perturbations are
left-multiplied rotation vectors, ``R = Exp([delta]x) R_bar`` (docs/design.md, "Estimator": error-state EKF).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v]x`` with ``[v]x w = v x w``; ``v`` (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def exp_so3(delta: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Exp([delta]x)`` for rotation vectors ``delta`` (..., 3)."""
    delta = np.asarray(delta, dtype=float)
    flat = np.ascontiguousarray(delta.reshape(-1, 3))
    return Rotation.from_rotvec(flat).as_matrix().reshape(delta.shape[:-1] + (3, 3))


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices ``R`` (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    flat = np.ascontiguousarray(R.reshape(-1, 3, 3))
    return Rotation.from_matrix(flat).as_rotvec().reshape(R.shape[:-2] + (3,))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices (..., 3, 3), robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    # arccos is ill-conditioned near 0; use the sine from the skew part as well.
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = 0.5 * np.linalg.norm(skew, axis=-1)
    c = 0.5 * (tr - 1.0)
    return np.arctan2(s, c)


def relative_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of ``Ra Rb^T`` (rad), broadcasting over leading dimensions."""
    return rotation_angle(np.asarray(Ra) @ np.swapaxes(np.asarray(Rb), -1, -2))


def euler_zyx_matrix(angles: np.ndarray) -> np.ndarray:
    """Rotation ``Rz(gamma) Ry(beta) Rx(alpha)`` from angles (..., 3) = (alpha, beta, gamma) in radians.

    This is how the paper's priors are stated: small tilts (alpha, beta) about x and y and a yaw gamma
    about z that may span +-180 deg in the human-guided mode.
    """
    angles = np.asarray(angles, dtype=float)
    flat = angles.reshape(-1, 3)
    R = Rotation.from_euler("ZYX", np.ascontiguousarray(flat[:, ::-1])).as_matrix()
    return R.reshape(angles.shape[:-1] + (3, 3))


def weighted_chordal_mean(R: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted chordal L2 mean of rotation matrices (J, 3, 3): the projection of ``sum w R`` onto SO(3)."""
    w = np.asarray(w, dtype=float)
    M = np.einsum("j,jab->ab", w / w.sum(), R)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
