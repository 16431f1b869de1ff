"""Force-normal evidence: the direction of the contact force the F/T sensor measures says which way the touched
surface faces (docs/design.md, Estimator: force normal).

Pure: arrays in, arrays out. A contact is a robot-frame ball centre ``c_k`` with a measured unit force direction
``f_k`` (the force of the part on the ball tip, robot frame). Under particle ``j`` (anchor ``p0``, nominal rotation
``R_bar``, first contact ``c_0``) the ball centre is at ``x_jk = p0_j + R_bar_j (c_k - c_0)`` in the object frame; the
surface it touches is its closest point (:meth:`MeshModel.query`) with outward normal ``n_jk`` (the gradient of the
distance at ``x_jk``: the face normal on a face, the direction from the edge or vertex to the centre at one). The
force lies within the friction cone around that normal, so the angle

    theta_jk = angle(R_bar_j f_k, n_jk)

is at most ``atan(mu)`` under the true pose, plus the sensor's noise. Its likelihood is shaped as the free-space
term's, flat inside the cone and falling off past its edge:

    g(theta) = rho + (1 - rho) Q((theta - theta_c) / w),   theta_c = atan(mu) + margin,   Q the standard normal tail,

with the floor ``rho`` the chance that a force is not a contact normal at all (a slipping tip, an edge the model
rounds differently, a snag) and ``w`` the sensor's angular noise (``MeasurementModel.force_normal_*``).
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr


def contact_angles(model, anchor: np.ndarray, rotation: np.ndarray, c0: np.ndarray, contact: np.ndarray,
                   force: np.ndarray) -> np.ndarray:
    """(J,K) angle (rad) between each measured force direction in the object frame, ``R_bar_j f_k``, and the outward
    normal ``n_jk`` of the surface closest to the ball centre ``p0_j + R_bar_j (c_k - c_0)`` (module docstring).
    ``contact`` (K,3) robot frame, ``force`` (K,3) unit robot frame; J particles (``anchor`` (J,3), ``rotation``
    (J,3,3))."""
    u = np.asarray(contact, float).reshape(-1, 3) - np.asarray(c0, float)
    f = np.asarray(force, float).reshape(-1, 3)
    K = len(u)
    # (J,3,3) x (3,2K) as one matrix product, as in free_space.path_rays
    rv = np.matmul(rotation, np.concatenate([u, f]).T).transpose(0, 2, 1)
    x = anchor[:, None, :] + rv[:, :K]
    n = model.query(x.reshape(-1, 3)).normal.reshape(x.shape)
    cos = np.einsum("jka,jka->jk", n, rv[:, K:])
    return np.arccos(np.clip(cos, -1.0, 1.0))


def log_force_normal(theta: np.ndarray, measurement) -> np.ndarray:
    """``log g(theta) = log[rho + (1 - rho) Q((theta - theta_c) / w)]`` (module docstring)."""
    m = measurement
    theta_c = np.arctan(m.force_normal_friction) + m.force_normal_margin
    log_q = log_ndtr(-(np.asarray(theta, float) - theta_c) / m.force_normal_width)
    return np.logaddexp(np.log(m.force_normal_floor), np.log1p(-m.force_normal_floor) + log_q)


def force_normal_log_likelihood(model, anchor: np.ndarray, rotation: np.ndarray, c0: np.ndarray, contact: np.ndarray,
                                force: np.ndarray, measurement) -> np.ndarray:
    """(J,) ``sum_k log g(theta_jk)`` over the K contacts whose force direction is known (rows of ``force`` with a
    NaN are skipped: no direction measured)."""
    contact = np.asarray(contact, float).reshape(-1, 3)
    force = np.asarray(force, float).reshape(-1, 3)
    known = ~np.isnan(force).any(axis=1)
    if not known.any() or len(anchor) == 0:
        return np.zeros(len(anchor))
    theta = contact_angles(model, anchor, rotation, c0, contact[known], force[known])
    return log_force_normal(theta, measurement).sum(axis=1)
