"""Free-space evidence: the stretch of an approach before its contact, and a guarded move that found nothing, say
the part is not there (docs/design.md, Estimator: free space).

Pure: arrays in, arrays out. An approach (a *free path*) is a robot-frame start ``s``, a unit direction ``u`` and
the length ``L`` the probe's ball centre travelled without a contact (to the contact, or the whole move for a miss).
Under particle ``j`` (anchor ``p0``, nominal rotation ``R_bar``, first contact ``c_0``) it is the object-frame ray

    o_j = p0_j + R_bar_j (s - c_0),   u_j = R_bar_j u

whose swept probe ball first touches the part at ``tau_j`` (:meth:`MeshModel.raycast`, exact), with outward normal
``n_j`` there. Had the probe gone on to ``L`` it would have pushed

    eta_j = (L - tau_j) max(0, -n_j . u_j)

into the surface it touched first (its depth below that surface's tangent plane; inf when the probe ball overlaps
the part at the start, 0 without a touch before ``L``). The free-space likelihood of the path is

    f(eta) = rho + (1 - rho) Q((eta - g) / w),   Q the standard normal tail,

with ``g`` the guard and ``w`` its width in noise std ``sigma`` (``MeasurementModel.free_space_*``).
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr


def path_rays(anchor: np.ndarray, rotation: np.ndarray, c0: np.ndarray, start: np.ndarray,
              direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame rays of K robot-frame paths under J particles: ``o_jk = p0_j + R_bar_j (s_k - c_0)`` and
    ``u_jk = R_bar_j u_k``, each (J,K,3)."""
    s = np.asarray(start, float).reshape(-1, 3) - np.asarray(c0, float)
    u = np.asarray(direction, float).reshape(-1, 3)
    # (as matrix products, (J,3,3) x (3,2K): einsum was a fifth of the term's time)
    ru = np.matmul(rotation, np.concatenate([s, u]).T).transpose(0, 2, 1)
    K = len(s)
    return anchor[:, None, :] + ru[:, :K], np.ascontiguousarray(ru[:, K:])


def penetration(model, anchor: np.ndarray, rotation: np.ndarray, c0: np.ndarray, start: np.ndarray,
                direction: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(tau, eta)``, each (J,K): the first touch of the probe ball along each path under each particle (inf
    where none within ``L_k``) and the depth ``eta`` the probe would have pushed into that first surface had it
    gone on to ``L_k`` (module docstring). A path whose probe ball overlaps the part at its start (a touch at
    ``t = 0``, or a first touch that leaves the part, ``n . u > 0``, from a start inside it) gets ``eta = inf``."""
    J = len(anchor)
    L = np.broadcast_to(np.asarray(length, float).reshape(-1), (J, len(np.atleast_2d(start)))).ravel()
    origin, u = path_rays(anchor, rotation, c0, start, direction)
    origin, u = origin.reshape(-1, 3), u.reshape(-1, 3)
    hits = model.raycast(origin, u, L)
    tau = np.where(hits.hit, hits.t, np.inf)
    eta = np.zeros(len(L))
    h = hits.hit
    cos_in = -np.einsum("ia,ia->i", hits.normal[h], u[h])  # -n . u at the touch, > 0 entering
    eta[h] = (L[h] - tau[h]) * np.maximum(cos_in, 0.0)
    # the ball overlaps the part at the start (a touch at t = 0), or the first touch leaves the part and the start
    # is inside it: the start itself was impossible under this particle
    leaving = np.flatnonzero(h)[cos_in < 0.0]
    if len(leaving):  # (or a graze from outside: eta stays 0)
        leaving = leaving[model.signed_distance(origin[leaving]) < 0.0]
    eta[leaving] = np.inf
    eta[h & (tau == 0.0)] = np.inf
    return tau.reshape(J, -1), eta.reshape(J, -1)


def log_free_space(eta: np.ndarray, measurement) -> np.ndarray:
    """``log f(eta) = log[rho + (1 - rho) Q((eta - g) / w)]`` (module docstring), ``g, w`` in noise std."""
    sigma = float(np.sqrt(measurement.variance))
    g = measurement.free_space_guard * sigma
    w = measurement.free_space_width * sigma
    rho = measurement.free_space_floor
    log_q = log_ndtr(-(np.asarray(eta, float) - g) / w)  # (eta = inf: Q = 0, f = rho)
    return np.logaddexp(np.log(rho), np.log1p(-rho) + log_q)


def free_space_log_likelihood(model, anchor: np.ndarray, rotation: np.ndarray, c0: np.ndarray, start: np.ndarray,
                              direction: np.ndarray, length: np.ndarray, measurement) -> np.ndarray:
    """(J,) ``sum_k log f(eta_jk)`` over K free paths (robot frame: ``start`` (K,3), unit ``direction`` (K,3),
    ``length`` (K,)) under J particles (``anchor`` (J,3), ``rotation`` (J,3,3), first contact ``c0``)."""
    start = np.atleast_2d(np.asarray(start, float))
    if len(start) == 0 or len(anchor) == 0:
        return np.zeros(len(anchor))
    _, eta = penetration(model, anchor, rotation, c0, start, direction, length)
    return log_free_space(eta, measurement).sum(axis=1)
