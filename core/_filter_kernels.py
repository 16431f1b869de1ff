"""Compiled kernels behind :mod:`touchreg.core.filter` (numba, ``cache=True``): the per-row iterated EKF of
one contact (with its facing term), the per-particle batch Gauss-Newton over all contacts, each fused with
its mesh queries, and the resample-move step built on the latter (roughening of the anchors, then
re-solve, Metropolis-Hastings and write-back per particle).

Why compiled: both are 3x3 algebra repeated over 10^3-10^5 rows. As numpy they were ~40 small array
operations per pass, each allocating an (N, 3) or (N, 3, 3) temporary, so half the time went to numpy's
per-call overhead and memory traffic rather than to arithmetic or to the geometry kernel. Here each row
stays in registers, and a pass whose point moved less than the previous pass's certified radius reuses
its nearest primitive without a traversal (exact, see :func:`touchreg.core._kernels.signed_distance_point`).

The equations are those of the numpy reference (``tests/core/reference_filter.py``, which the tests
compare against to round-off) and of the docstrings of :func:`touchreg.core.filter.contact_update`,
:func:`touchreg.core.filter.refine_rotations`, :func:`~touchreg.core.filter.roughen` and
:func:`~touchreg.core.filter.move_anchors`. Geometry arguments ``geo`` are
``MeshModel.kernel_args()``: ``(box, child, count, tri, stack_size, prim_topo, edge_normal,
vert_normal, grid, feature_tol, normal_eps, radius)``.

Every kernel comes as a ``parallel=True`` driver over chunks and a ``*_serial`` twin (see
:mod:`touchreg.core._kernels` for why).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._grid_kernels import signed_distance_point
from ._kernels import morton_code

_JIT = dict(cache=True, error_model="numpy", fastmath=False)
LOG_2PI = math.log(2.0 * math.pi)
CHUNK = 64


# ----------------------------------------------------------------------------------------------------------
# SO(3) and 3x3 helpers (scalars and small arrays; no allocation in the hot loops)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def exp_so3_into(dx, dy, dz, out):
    """``out = Exp([delta]x)`` (Rodrigues). Below 0.1 rad -- every IEKF and Gauss-Newton step -- the
    coefficients ``sin(t)/t`` and ``(1 - cos t)/t^2`` are their Taylor series to ``t^8`` (truncation
    < 3e-18, below round-off; no sin/cos calls, and no cancellation in ``1 - cos t``)."""
    th2 = dx * dx + dy * dy + dz * dz
    if th2 < 0.01:
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0 * (1.0 - th2 / 42.0 * (1.0 - th2 / 72.0)))
        b = 0.5 * (1.0 - th2 / 12.0 * (1.0 - th2 / 30.0 * (1.0 - th2 / 56.0 * (1.0 - th2 / 90.0))))
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    out[0, 0] = 1.0 - b * (dy * dy + dz * dz)
    out[1, 1] = 1.0 - b * (dx * dx + dz * dz)
    out[2, 2] = 1.0 - b * (dx * dx + dy * dy)
    out[0, 1] = -a * dz + b * dx * dy
    out[1, 0] = a * dz + b * dx * dy
    out[0, 2] = a * dy + b * dx * dz
    out[2, 0] = -a * dy + b * dx * dz
    out[1, 2] = -a * dx + b * dy * dz
    out[2, 1] = a * dx + b * dy * dz


@njit(**_JIT)
def log_so3(R):
    """Rotation vector of a rotation matrix, via the unit quaternion (Shepperd's method: stable at any
    angle, including near pi where the skew part vanishes)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vn = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(vn, w)
    if angle < 1e-3:  # angle / sin(angle / 2) by its series (as scipy does)
        scale = 2.0 + angle * angle / 12.0 + 7.0 * angle**4 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    return scale * x, scale * y, scale * z


@njit(**_JIT)
def _matmul3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(**_JIT)
def _cholesky3(A, L):
    """Lower Cholesky factor of a symmetric positive-definite 3x3 matrix; False if it is not SPD."""
    a = A[0, 0]
    if not a > 0.0:
        return False
    L[0, 0] = math.sqrt(a)
    L[1, 0] = A[1, 0] / L[0, 0]
    L[2, 0] = A[2, 0] / L[0, 0]
    b = A[1, 1] - L[1, 0] * L[1, 0]
    if not b > 0.0:
        return False
    L[1, 1] = math.sqrt(b)
    L[2, 1] = (A[2, 1] - L[2, 0] * L[1, 0]) / L[1, 1]
    c = A[2, 2] - L[2, 0] * L[2, 0] - L[2, 1] * L[2, 1]
    if not c > 0.0:
        return False
    L[2, 2] = math.sqrt(c)
    L[0, 1] = L[0, 2] = L[1, 2] = 0.0
    return True


@njit(**_JIT)
def _chol_solve3(L, b0, b1, b2):
    """Solve ``L L^T x = b``."""
    y0 = b0 / L[0, 0]
    y1 = (b1 - L[1, 0] * y0) / L[1, 1]
    y2 = (b2 - L[2, 0] * y0 - L[2, 1] * y1) / L[2, 2]
    x2 = y2 / L[2, 2]
    x1 = (y1 - L[2, 1] * x2) / L[1, 1]
    x0 = (y0 - L[1, 0] * x1 - L[2, 0] * x2) / L[0, 0]
    return x0, x1, x2


@njit(**_JIT)
def log_facing(c, floor, width):
    """Facing term of ``MeasurementModel.log_facing`` for one finite ``cos = n . a``."""
    return math.log(floor + (1.0 - floor) * 0.5 * (1.0 + math.tanh(-0.5 * c / width)))


@njit(**_JIT)
def _logaddexp(a, b):
    """``log(e^a + e^b)`` with one exp and one log1p."""
    if a > b:
        return a + math.log1p(math.exp(b - a))
    return b + math.log1p(math.exp(a - b))


@njit(**_JIT)
def _inlier_responsibility(log_in, log_out):
    """``e^log_in / (e^log_in + e^log_out)`` as a logistic: one exp (an overflow gives exactly 0)."""
    return 1.0 / (1.0 + math.exp(min(log_out - log_in, 700.0)))


@njit(**_JIT)
def _mixture(log_in, log_out):
    """``(_logaddexp(log_in, log_out), _inlier_responsibility(log_in, log_out))`` sharing one exp when the
    inlier term dominates (the same values, bit for bit)."""
    if log_in >= log_out:
        e = math.exp(log_out - log_in)
        return log_in + math.log1p(e), 1.0 / (1.0 + e)
    return _logaddexp(log_in, log_out), _inlier_responsibility(log_in, log_out)


# ----------------------------------------------------------------------------------------------------------
# one contact, N rows: iterated EKF (contact_update)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def first_pass_codes(anchor, rotation, state_index, disp, disp_index, lo, inv_cell):
    """Morton codes (:func:`touchreg.core._kernels.morton_codes`) of the rows' first-pass points
    ``anchor[j] + rotation[j] disp[b]``, without gathering per-row copies of the states."""
    n = state_index.shape[0]
    out = np.empty(n, np.int64)
    for i in range(n):
        j = state_index[i]
        b = disp_index[i]
        ux = disp[b, 0]
        uy = disp[b, 1]
        uz = disp[b, 2]
        out[i] = morton_code(
            anchor[j, 0] + rotation[j, 0, 0] * ux + rotation[j, 0, 1] * uy + rotation[j, 0, 2] * uz,
            anchor[j, 1] + rotation[j, 1, 0] * ux + rotation[j, 1, 1] * uy + rotation[j, 1, 2] * uz,
            anchor[j, 2] + rotation[j, 2, 0] * ux + rotation[j, 2, 1] * uy + rotation[j, 2, 2] * uz,
            lo, inv_cell)
    return out


@njit(**_JIT)
def _iekf_chunk(ci, n_rows, order, anchor, rotation, cov, state_index, disp, disp_index, approach, approach_index,
                passes, R_noise, log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size,
                prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, out_rot, out_cov, out_ll,
                out_r, out_d0, out_grad, out_noise, out_off, out_m, out_pos):
    st_node = np.empty(stack_size, np.int64)
    st_d = np.empty(stack_size)
    Ri = np.empty((3, 3))
    E = np.empty((3, 3))
    P = np.empty((3, 3))
    A = np.empty((3, 3))
    AP = np.empty((3, 3))
    for ii in range(ci * CHUNK, min(n_rows, (ci + 1) * CHUNK)):
        row = order[ii]
        j = state_index[row]
        b = disp_index[row]
        ux = disp[b, 0]
        uy = disp[b, 1]
        uz = disp[b, 2]
        for a_ in range(3):
            for c_ in range(3):
                Ri[a_, c_] = rotation[j, a_, c_]
                P[a_, c_] = cov[j, a_, c_]
        dlx = dly = dlz = 0.0
        k = -1  # certified nearest primitive of the previous pass (signed_distance_point)
        qx = qy = qz = 0.0
        rad = 0.0
        d = nx = ny = nz = 0.0
        hx = hy = hz = kx = ky = kz = y = noise = log_lik = r = 0.0
        mx = my = mz = 0.0
        last = max(1, passes) - 1
        for it in range(last + 1):
            vx = Ri[0, 0] * ux + Ri[0, 1] * uy + Ri[0, 2] * uz
            vy = Ri[1, 0] * ux + Ri[1, 1] * uy + Ri[1, 2] * uz
            vz = Ri[2, 0] * ux + Ri[2, 1] * uy + Ri[2, 2] * uz
            mx = anchor[j, 0] + vx
            my = anchor[j, 1] + vy
            mz = anchor[j, 2] + vz
            # (the last pass's certificate would never be used: a plain search, the same answer)
            d, nx, ny, nz, k, qx, qy, qz, rad = signed_distance_point(
                mx, my, mz, k, qx, qy, qz, rad, box, child, count, tri, st_node, st_d, prim_topo, edge_normal,
                vert_normal, grid, feature_tol, normal_eps, radius, it < last)
            if it == 0:
                out_d0[row] = d
            # H = n^T (-[v]x) = (v x n)^T
            hx = vy * nz - vz * ny
            hy = vz * nx - vx * nz
            hz = vx * ny - vy * nx
            px_ = P[0, 0] * hx + P[0, 1] * hy + P[0, 2] * hz
            py_ = P[1, 0] * hx + P[1, 1] * hy + P[1, 2] * hz
            pz_ = P[2, 0] * hx + P[2, 1] * hy + P[2, 2] * hz
            HPHt = hx * px_ + hy * py_ + hz * pz_
            S = HPHt + R_noise
            y = -d + hx * dlx + hy * dly + hz * dlz  # IEKF innovation at the current linearization point
            log_in = log_eps_in - 0.5 * (LOG_2PI + math.log(S) + y * y / S)
            if it == last:  # the weight is that of the final linearization; earlier passes need only r
                log_lik, r = _mixture(log_in, log_out)
            else:
                r = _inlier_responsibility(log_in, log_out)
            noise = R_noise / max(r, 1e-12)
            g = 1.0 / (HPHt + noise)
            kx = px_ * g
            ky = py_ * g
            kz = pz_ * g
            dlx = kx * y
            dly = ky * y
            dlz = kz * y
            if it < passes - 1:
                exp_so3_into(dlx, dly, dlz, E)
                for a_ in range(3):
                    for c_ in range(3):
                        Ri[a_, c_] = (E[a_, 0] * rotation[j, 0, c_] + E[a_, 1] * rotation[j, 1, c_]
                                      + E[a_, 2] * rotation[j, 2, c_])
        # Joseph form: (I - K H) P (I - K H)^T + noise K K^T, symmetrized
        Kv = (kx, ky, kz)
        Hv = (hx, hy, hz)
        for a_ in range(3):
            for c_ in range(3):
                A[a_, c_] = (1.0 if a_ == c_ else 0.0) - Kv[a_] * Hv[c_]
        _matmul3(A, P, AP)
        for a_ in range(3):
            for c_ in range(a_, 3):
                v = (AP[a_, 0] * A[c_, 0] + AP[a_, 1] * A[c_, 1] + AP[a_, 2] * A[c_, 2]
                     + noise * Kv[a_] * Kv[c_])
                w = (AP[c_, 0] * A[a_, 0] + AP[c_, 1] * A[a_, 1] + AP[c_, 2] * A[a_, 2]
                     + noise * Kv[c_] * Kv[a_])
                out_cov[row, a_, c_] = 0.5 * (v + w)
                out_cov[row, c_, a_] = 0.5 * (v + w)
        exp_so3_into(dlx, dly, dlz, E)
        for a_ in range(3):
            for c_ in range(3):
                out_rot[row, a_, c_] = (E[a_, 0] * rotation[j, 0, c_] + E[a_, 1] * rotation[j, 1, c_]
                                        + E[a_, 2] * rotation[j, 2, c_])
        for a_ in range(3):  # the probe position under the posterior rotation, p0 + R' u
            out_pos[row, a_] = anchor[j, a_] + (out_rot[row, a_, 0] * ux + out_rot[row, a_, 1] * uy
                                                + out_rot[row, a_, 2] * uz)
        if approach_index.shape[0] > 0:  # facing term: n . (R' a), the approach in object coordinates
            ai = approach_index[row]
            ax = approach[ai, 0]
            ay = approach[ai, 1]
            az = approach[ai, 2]
            if math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az):
                cos = 0.0
                nv = (nx, ny, nz)
                for a_ in range(3):
                    cos += nv[a_] * (out_rot[row, a_, 0] * ax + out_rot[row, a_, 1] * ay + out_rot[row, a_, 2] * az)
                log_lik += log_facing(cos, facing_floor, facing_width)
        out_ll[row] = log_lik
        out_r[row] = r
        out_noise[row] = noise
        out_grad[row, 0] = nx
        out_grad[row, 1] = ny
        out_grad[row, 2] = nz
        out_grad[row, 3] = hx
        out_grad[row, 4] = hy
        out_grad[row, 5] = hz
        out_off[row] = nx * mx + ny * my + nz * mz - d
        out_m[row, 0] = mx
        out_m[row, 1] = my
        out_m[row, 2] = mz


@njit(**_JIT, parallel=True)
def iekf_rows(order, anchor, rotation, cov, state_index, disp, disp_index, approach, approach_index, passes, R_noise,
              log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo,
              edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, out_rot, out_cov, out_ll, out_r, out_d0,
              out_grad, out_noise, out_off, out_m, out_pos):
    """Iterated EKF of one contact for every row: state ``state_index[row]`` of (anchor, rotation, cov),
    displacement ``disp[disp_index[row]]``, approach direction ``approach[approach_index[row]]`` (no facing
    term for a row whose approach is not finite, none at all when ``approach_index`` is empty); rows
    processed in the sequence ``order`` (Morton order of the first-pass points, so consecutive traversals
    share cache lines)."""
    n_rows = state_index.shape[0]
    for ci in prange((n_rows + CHUNK - 1) // CHUNK):
        _iekf_chunk(ci, n_rows, order, anchor, rotation, cov, state_index, disp, disp_index, approach,
                    approach_index, passes, R_noise, log_eps_in, log_out, facing_floor, facing_width, box, child,
                    count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius,
                    out_rot, out_cov, out_ll, out_r, out_d0, out_grad, out_noise, out_off, out_m, out_pos)


@njit(**_JIT)
def iekf_rows_serial(order, anchor, rotation, cov, state_index, disp, disp_index, approach, approach_index, passes,
                     R_noise, log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size,
                     prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, out_rot, out_cov,
                     out_ll, out_r, out_d0, out_grad, out_noise, out_off, out_m, out_pos):
    """Single-threaded twin of :func:`iekf_rows`."""
    n_rows = state_index.shape[0]
    for ci in range((n_rows + CHUNK - 1) // CHUNK):
        _iekf_chunk(ci, n_rows, order, anchor, rotation, cov, state_index, disp, disp_index, approach,
                    approach_index, passes, R_noise, log_eps_in, log_out, facing_floor, facing_width, box, child,
                    count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius,
                    out_rot, out_cov, out_ll, out_r, out_d0, out_grad, out_noise, out_off, out_m, out_pos)


# ----------------------------------------------------------------------------------------------------------
# all contacts, J particles: batch Gauss-Newton re-linearization (refine_rotations)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def _refine_particle(anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o, lin_point, P0,
                     P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out, facing_floor,
                     facing_width,
                     box, child, count, tri, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius,
                     evidence, out_cov, out_noise, out_info, st_node, st_d, R, E, tmp, A, L, H, res, W):
    """Batch Gauss-Newton of one particle: ``anchor`` (3,), ``rotation`` (3, 3) and its contact planes
    ``plane_n`` (T, 3), ``plane_o`` (T,), ``lin_point`` (T, 3) are updated in place; ``out_cov`` (3, 3),
    ``out_noise`` (T,), ``out_info`` (6, 6) written. The rest are scratch. Returns
    ``(Laplace log-evidence, number of re-queried planes)``. Without ``evidence`` the evidence (NaN) and
    ``out_info`` (left as it is) are not computed: only the move step reads them."""
    T = U.shape[0]
    log_in0 = log_eps_in - 0.5 * (LOG_2PI + math.log(R_noise))  # inlier log-density at zero residual
    requeried = 0
    for a_ in range(3):
        for c_ in range(3):
            R[a_, c_] = rotation[a_, c_]
    ex = ey = ez = 0.0
    dlx = dly = dlz = 0.0
    for _ in range(max(1, iterations)):
        # A = P0 + sum_t W_t H_t^T H_t in scalars (the same sums in the same order as A[a, c] += W H_a H_c)
        a00, a01, a02 = P0[0, 0], P0[0, 1], P0[0, 2]
        a10, a11, a12 = P0[1, 0], P0[1, 1], P0[1, 2]
        a20, a21, a22 = P0[2, 0], P0[2, 1], P0[2, 2]
        g0 = g1 = g2 = 0.0
        for t in range(T):
            vx = R[0, 0] * U[t, 0] + R[0, 1] * U[t, 1] + R[0, 2] * U[t, 2]
            vy = R[1, 0] * U[t, 0] + R[1, 1] * U[t, 1] + R[1, 2] * U[t, 2]
            vz = R[2, 0] * U[t, 0] + R[2, 1] * U[t, 1] + R[2, 2] * U[t, 2]
            x0 = anchor[0] + vx
            x1 = anchor[1] + vy
            x2 = anchor[2] + vz
            q0 = x0 - lin_point[t, 0]
            q1 = x1 - lin_point[t, 1]
            q2 = x2 - lin_point[t, 2]
            if q0 * q0 + q1 * q1 + q2 * q2 > tol2:  # moved: re-query this contact's plane
                d, nx, ny, nz, k, _, _, _, _ = signed_distance_point(
                    x0, x1, x2, -1, 0.0, 0.0, 0.0, 0.0, box, child, count, tri, st_node, st_d, prim_topo,
                    edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, False)
                plane_n[t, 0] = nx
                plane_n[t, 1] = ny
                plane_n[t, 2] = nz
                plane_o[t] = nx * x0 + ny * x1 + nz * x2 - d
                lin_point[t, 0] = x0
                lin_point[t, 1] = x1
                lin_point[t, 2] = x2
                requeried += 1
            nx = plane_n[t, 0]
            ny = plane_n[t, 1]
            nz = plane_n[t, 2]
            r = nx * x0 + ny * x1 + nz * x2 - plane_o[t]
            h0 = vy * nz - vz * ny  # d r / d delta = (R u x n)^T
            h1 = vz * nx - vx * nz
            h2 = vx * ny - vy * nx
            H[t, 0] = h0
            H[t, 1] = h1
            H[t, 2] = h2
            # IRLS weight 1 / (R / inlier responsibility)
            log_in = log_in0 - 0.5 * r * r / R_noise
            rr = _inlier_responsibility(log_in, log_out)
            wt = 1.0 / (R_noise / max(rr, 1e-12))
            W[t] = wt
            res[t] = r
            a00 += wt * h0 * h0
            a01 += wt * h0 * h1
            a02 += wt * h0 * h2
            a10 += wt * h1 * h0
            a11 += wt * h1 * h1
            a12 += wt * h1 * h2
            a20 += wt * h2 * h0
            a21 += wt * h2 * h1
            a22 += wt * h2 * h2
            g0 += wt * h0 * r
            g1 += wt * h1 * r
            g2 += wt * h2 * r
        A[0, 0], A[0, 1], A[0, 2] = a00, a01, a02
        A[1, 0], A[1, 1], A[1, 2] = a10, a11, a12
        A[2, 0], A[2, 1], A[2, 2] = a20, a21, a22
        # prior error e = Log(R R0^T)
        for a_ in range(3):
            for c_ in range(3):
                tmp[a_, c_] = (R[a_, 0] * prior_rotation[c_, 0] + R[a_, 1] * prior_rotation[c_, 1]
                               + R[a_, 2] * prior_rotation[c_, 2])
        ex, ey, ez = log_so3(tmp)
        g0 += P0[0, 0] * ex + P0[0, 1] * ey + P0[0, 2] * ez
        g1 += P0[1, 0] * ex + P0[1, 1] * ey + P0[1, 2] * ez
        g2 += P0[2, 0] * ex + P0[2, 1] * ey + P0[2, 2] * ez
        _cholesky3(A, L)
        s0, s1, s2 = _chol_solve3(L, g0, g1, g2)
        dlx, dly, dlz = -s0, -s1, -s2
        exp_so3_into(dlx, dly, dlz, E)
        _matmul3(E, R, tmp)
        for a_ in range(3):
            for c_ in range(3):
                R[a_, c_] = tmp[a_, c_]
        # converged: a further iteration would re-linearize within |delta| of here and move R by less still
        # (what follows uses this iteration's linearization, as after the last one)
        if dlx * dlx + dly * dly + dlz * dlz < step_tol2:
            break
    for a_ in range(3):
        for c_ in range(3):
            rotation[a_, c_] = R[a_, c_]
    # covariance = A^-1 (columns by Cholesky solves), symmetrized
    for c_ in range(3):
        e0 = 1.0 if c_ == 0 else 0.0
        e1 = 1.0 if c_ == 1 else 0.0
        e2 = 1.0 if c_ == 2 else 0.0
        s0, s1, s2 = _chol_solve3(L, e0, e1, e2)
        tmp[0, c_] = s0
        tmp[1, c_] = s1
        tmp[2, c_] = s2
    for a_ in range(3):
        for c_ in range(3):
            out_cov[a_, c_] = 0.5 * (tmp[a_, c_] + tmp[c_, a_])
    if not evidence:
        for t in range(T):
            out_noise[t] = 1.0 / W[t]
        return math.nan, requeried
    # joint information of (p0, delta); residuals and prior error predicted linearly at the solution
    # the (p0, p0) block P0_anchor + sum W n n^T and the (p0, delta) block sum W n H, in scalars (the same sums in
    # the same order as accumulating into out_info)
    p00, p01, p02 = P0_anchor[0, 0], P0_anchor[0, 1], P0_anchor[0, 2]
    p10, p11, p12 = P0_anchor[1, 0], P0_anchor[1, 1], P0_anchor[1, 2]
    p20, p21, p22 = P0_anchor[2, 0], P0_anchor[2, 1], P0_anchor[2, 2]
    x00 = x01 = x02 = x10 = x11 = x12 = x20 = x21 = x22 = 0.0
    log_lik = 0.0
    for t in range(T):
        wt = W[t]
        out_noise[t] = 1.0 / wt
        n0 = plane_n[t, 0]
        n1 = plane_n[t, 1]
        n2 = plane_n[t, 2]
        h0 = H[t, 0]
        h1 = H[t, 1]
        h2 = H[t, 2]
        p00 += wt * n0 * n0
        p01 += wt * n0 * n1
        p02 += wt * n0 * n2
        p10 += wt * n1 * n0
        p11 += wt * n1 * n1
        p12 += wt * n1 * n2
        p20 += wt * n2 * n0
        p21 += wt * n2 * n1
        p22 += wt * n2 * n2
        x00 += wt * n0 * h0
        x01 += wt * n0 * h1
        x02 += wt * n0 * h2
        x10 += wt * n1 * h0
        x11 += wt * n1 * h1
        x12 += wt * n1 * h2
        x20 += wt * n2 * h0
        x21 += wt * n2 * h1
        x22 += wt * n2 * h2
        r = res[t] + h0 * dlx + h1 * dly + h2 * dlz
        log_in = log_in0 - 0.5 * r * r / R_noise
        log_lik += _logaddexp(log_in, log_out)
        if has_approach[t]:  # facing term under the final rotation: n . (R a)
            ax = R[0, 0] * approaches[t, 0] + R[0, 1] * approaches[t, 1] + R[0, 2] * approaches[t, 2]
            ay = R[1, 0] * approaches[t, 0] + R[1, 1] * approaches[t, 1] + R[1, 2] * approaches[t, 2]
            az = R[2, 0] * approaches[t, 0] + R[2, 1] * approaches[t, 1] + R[2, 2] * approaches[t, 2]
            log_lik += log_facing(n0 * ax + n1 * ay + n2 * az, facing_floor, facing_width)
    out_info[0, 0], out_info[0, 1], out_info[0, 2] = p00, p01, p02
    out_info[1, 0], out_info[1, 1], out_info[1, 2] = p10, p11, p12
    out_info[2, 0], out_info[2, 1], out_info[2, 2] = p20, p21, p22
    out_info[0, 3], out_info[0, 4], out_info[0, 5] = x00, x01, x02
    out_info[1, 3], out_info[1, 4], out_info[1, 5] = x10, x11, x12
    out_info[2, 3], out_info[2, 4], out_info[2, 5] = x20, x21, x22
    for a_ in range(3):
        for c_ in range(3):
            out_info[3 + a_, 3 + c_] = A[a_, c_]
            out_info[3 + c_, a_] = out_info[a_, 3 + c_]
    ex += dlx
    ey += dly
    ez += dlz
    quad = (ex * (P0[0, 0] * ex + P0[0, 1] * ey + P0[0, 2] * ez)
            + ey * (P0[1, 0] * ex + P0[1, 1] * ey + P0[1, 2] * ez)
            + ez * (P0[2, 0] * ex + P0[2, 1] * ey + P0[2, 2] * ez))
    logdet_A = 2.0 * (math.log(L[0, 0]) + math.log(L[1, 1]) + math.log(L[2, 2]))
    return log_lik - 0.5 * quad - 0.5 * (logdet_A - logdet_P0), requeried


@njit(**_JIT)
def _gn_scratch(T, stack_size):
    """Per-chunk scratch of :func:`_refine_particle`: traversal stack, 3x3 work matrices, per-contact rows."""
    return (np.empty(stack_size, np.int64), np.empty(stack_size), np.empty((3, 3)), np.empty((3, 3)),
            np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((T, 3)), np.empty(T), np.empty(T))


@njit(**_JIT)
def _refine_chunk(ci, anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o, lin_point,
                  P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out, facing_floor,
                  facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
                  feature_tol, normal_eps, radius, out_cov, out_noise, out_info, out_log_ev, out_requeried, evidence):
    J = anchor.shape[0]
    T = U.shape[0]
    scratch = _gn_scratch(T, stack_size)
    for j in range(ci * CHUNK, min(J, (ci + 1) * CHUNK)):
        out_log_ev[j], out_requeried[j] = _refine_particle(
            anchor[j], rotation[j], prior_rotation[j], U, approaches, has_approach, plane_n[j], plane_o[j],
            lin_point[j], P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out,
            facing_floor,
            facing_width, box, child, count, tri, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps,
            radius, evidence, out_cov[j], out_noise[j], out_info[j], *scratch)


@njit(**_JIT, parallel=True)
def refine(anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o, lin_point, P0,
           P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out, facing_floor,
           facing_width, box,
           child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius,
           out_cov, out_noise, out_info, out_log_ev, out_requeried, evidence):
    """Batch Gauss-Newton over every particle's contacts; ``rotation`` and the planes are updated in place."""
    for ci in prange((anchor.shape[0] + CHUNK - 1) // CHUNK):
        _refine_chunk(ci, anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o,
                      lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out,
                      facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal,
                      vert_normal, grid, feature_tol, normal_eps, radius, out_cov, out_noise, out_info, out_log_ev,
                      out_requeried, evidence)


@njit(**_JIT)
def refine_serial(anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o, lin_point, P0,
                  P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out, facing_floor,
                  facing_width,
                  box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid, feature_tol,
                  normal_eps, radius, out_cov, out_noise, out_info, out_log_ev, out_requeried, evidence):
    """Single-threaded twin of :func:`refine`."""
    for ci in range((anchor.shape[0] + CHUNK - 1) // CHUNK):
        _refine_chunk(ci, anchor, rotation, prior_rotation, U, approaches, has_approach, plane_n, plane_o,
                      lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out,
                      facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal,
                      vert_normal, grid, feature_tol, normal_eps, radius, out_cov, out_noise, out_info, out_log_ev,
                      out_requeried, evidence)


@njit(**_JIT)
def _move_chunk(ci, prop_anchor, prop_rotation, allowed, log_u, anchor, rotation, prior_rotation, U, approaches,
                has_approach, plane_n, plane_o, lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2,
                R_noise,
                log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo,
                edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, cov, noise, info, log_ev, accepted):
    J = anchor.shape[0]
    T = U.shape[0]
    scratch = _gn_scratch(T, stack_size)
    rot = np.empty((3, 3))
    pn = np.empty((T, 3))
    po = np.empty(T)
    lp = np.empty((T, 3))
    c3 = np.empty((3, 3))
    nz = np.empty(T)
    i6 = np.empty((6, 6))
    for j in range(ci * CHUNK, min(J, (ci + 1) * CHUNK)):
        accepted[j] = False
        if not allowed[j]:  # outside the anchor prior's support: rejected whatever its evidence
            continue
        rot[:, :] = prop_rotation[j]
        pn[:, :] = plane_n[j]
        po[:] = plane_o[j]
        lp[:, :] = lin_point[j]
        ev, _ = _refine_particle(
            prop_anchor[j], rot, prior_rotation[j], U, approaches, has_approach, pn, po, lp, P0, P0_anchor,
            logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in, log_out, facing_floor, facing_width, box,
            child, count,
            tri, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, True, c3, nz, i6, *scratch)
        if log_u[j] < ev - log_ev[j]:  # Metropolis-Hastings with the Laplace evidences
            accepted[j] = True
            anchor[j, :] = prop_anchor[j]
            rotation[j, :, :] = rot
            plane_n[j, :, :] = pn
            plane_o[j, :] = po
            lin_point[j, :, :] = lp
            cov[j, :, :] = c3
            noise[j, :] = nz
            info[j, :, :] = i6
            log_ev[j] = ev


@njit(**_JIT, parallel=True)
def move(prop_anchor, prop_rotation, allowed, log_u, anchor, rotation, prior_rotation, U, approaches, has_approach,
         plane_n, plane_o, lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2, R_noise, log_eps_in,
         log_out,
         facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
         feature_tol, normal_eps, radius, cov, noise, info, log_ev, accepted):
    """One resample-move step for every particle: the batch Gauss-Newton of the proposal ``(prop_anchor,
    prop_rotation)`` on a copy of the particle's contact planes, then Metropolis-Hastings on the Laplace
    evidences (``log_u`` = log of uniform draws; ``allowed``: the proposal is inside the anchor prior's
    support). An accepted proposal overwrites the particle's state, planes, covariance, noise,
    information and evidence in place; ``accepted`` says which."""
    for ci in prange((anchor.shape[0] + CHUNK - 1) // CHUNK):
        _move_chunk(ci, prop_anchor, prop_rotation, allowed, log_u, anchor, rotation, prior_rotation, U, approaches,
                    has_approach, plane_n, plane_o, lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2,
                    R_noise,
                    log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo,
                    edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, cov, noise, info, log_ev, accepted)


@njit(**_JIT)
def move_serial(prop_anchor, prop_rotation, allowed, log_u, anchor, rotation, prior_rotation, U, approaches,
                has_approach, plane_n, plane_o, lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2,
                R_noise,
                log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo,
                edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, cov, noise, info, log_ev, accepted):
    """Single-threaded twin of :func:`move`."""
    for ci in range((anchor.shape[0] + CHUNK - 1) // CHUNK):
        _move_chunk(ci, prop_anchor, prop_rotation, allowed, log_u, anchor, rotation, prior_rotation, U, approaches,
                    has_approach, plane_n, plane_o, lin_point, P0, P0_anchor, logdet_P0, iterations, tol2, step_tol2,
                    R_noise,
                    log_eps_in, log_out, facing_floor, facing_width, box, child, count, tri, stack_size, prim_topo,
                    edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, cov, noise, info, log_ev, accepted)


# ----------------------------------------------------------------------------------------------------------
# resample-move proposal: roughen the anchors by the local marginal posterior (roughen)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def roughen_rows(rows, info, z, h, anchor, rotation):
    """For each ``j`` in ``rows``: ``dp = h L^-T z_j`` with ``L L^T = L_pp - L_pr L_rr^-1 L_rp + 1e-9 I`` (the
    marginal information of p0; ``info[j]`` is the joint one of (p0, delta)), ``anchor[j] += dp`` and
    ``rotation[j] = Exp(-L_rr^-1 L_rp dp) rotation[j]`` (the conditional mean of delta). In place; ``z``
    (len(rows), 3) standard normal. Returns the number of rows whose information was not positive
    definite (left unchanged; the caller raises)."""
    Lrr = np.empty((3, 3))
    Crr = np.empty((3, 3))
    X = np.empty((3, 3))  # L_rr^-1 L_rp
    marg = np.empty((3, 3))
    C = np.empty((3, 3))
    E = np.empty((3, 3))
    Rn = np.empty((3, 3))
    bad = 0
    for n in range(rows.shape[0]):
        j = rows[n]
        for a_ in range(3):
            for c_ in range(3):
                Lrr[a_, c_] = info[j, 3 + a_, 3 + c_]
        if not _cholesky3(Lrr, Crr):
            bad += 1
            continue
        for c_ in range(3):  # column c_ of L_rp is row c_ of L_pr
            x0, x1, x2 = _chol_solve3(Crr, info[j, 3, c_], info[j, 4, c_], info[j, 5, c_])
            X[0, c_] = x0
            X[1, c_] = x1
            X[2, c_] = x2
        for a_ in range(3):
            for c_ in range(3):
                marg[a_, c_] = info[j, a_, c_] - (info[j, a_, 3] * X[0, c_] + info[j, a_, 4] * X[1, c_]
                                                  + info[j, a_, 5] * X[2, c_])
        for a_ in range(3):
            for c_ in range(a_, 3):
                s = 0.5 * (marg[a_, c_] + marg[c_, a_]) + (1e-9 if a_ == c_ else 0.0)
                marg[a_, c_] = s
                marg[c_, a_] = s
        if not _cholesky3(marg, C):
            bad += 1
            continue
        # dp = h C^-T z (back substitution on the upper-triangular C^T)
        p2 = z[n, 2] / C[2, 2]
        p1 = (z[n, 1] - C[2, 1] * p2) / C[1, 1]
        p0 = (z[n, 0] - C[1, 0] * p1 - C[2, 0] * p2) / C[0, 0]
        p0 *= h
        p1 *= h
        p2 *= h
        anchor[j, 0] += p0
        anchor[j, 1] += p1
        anchor[j, 2] += p2
        exp_so3_into(-(X[0, 0] * p0 + X[0, 1] * p1 + X[0, 2] * p2), -(X[1, 0] * p0 + X[1, 1] * p1 + X[1, 2] * p2),
                     -(X[2, 0] * p0 + X[2, 1] * p1 + X[2, 2] * p2), E)
        for a_ in range(3):
            for c_ in range(3):
                Rn[a_, c_] = (E[a_, 0] * rotation[j, 0, c_] + E[a_, 1] * rotation[j, 1, c_]
                              + E[a_, 2] * rotation[j, 2, c_])
        for a_ in range(3):
            for c_ in range(3):
                rotation[j, a_, c_] = Rn[a_, c_]
    return bad


# ----------------------------------------------------------------------------------------------------------
# one contact, no update: the selection's prescreen (EntropySelector.information_gain)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def _prescreen_block(b, anchor, rotation, cov, disp, approach, R_noise, log_eps_in, log_out, facing_floor,
                     facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
                     feature_tol, normal_eps, radius, out_d, out_hsh, out_ll, st_node, st_d):
    """Row block ``b`` of :func:`prescreen_rows`: displacement ``disp[b]`` under each of the L states."""
    ux = disp[b, 0]
    uy = disp[b, 1]
    uz = disp[b, 2]
    facing = approach.shape[0] > 0
    for k in range(anchor.shape[0]):
        vx = rotation[k, 0, 0] * ux + rotation[k, 0, 1] * uy + rotation[k, 0, 2] * uz
        vy = rotation[k, 1, 0] * ux + rotation[k, 1, 1] * uy + rotation[k, 1, 2] * uz
        vz = rotation[k, 2, 0] * ux + rotation[k, 2, 1] * uy + rotation[k, 2, 2] * uz
        d, nx, ny, nz, _, _, _, _, _ = signed_distance_point(
            anchor[k, 0] + vx, anchor[k, 1] + vy, anchor[k, 2] + vz, -1, 0.0, 0.0, 0.0, 0.0, box, child, count, tri,
            st_node, st_d, prim_topo, edge_normal, vert_normal, grid, feature_tol, normal_eps, radius, False)
        # H = (v x n)^T, the predictive variance H Sigma H^T + R and the robust marginal likelihood of d
        hx = vy * nz - vz * ny
        hy = vz * nx - vx * nz
        hz = vx * ny - vy * nx
        hsh = (hx * (cov[k, 0, 0] * hx + cov[k, 0, 1] * hy + cov[k, 0, 2] * hz)
               + hy * (cov[k, 1, 0] * hx + cov[k, 1, 1] * hy + cov[k, 1, 2] * hz)
               + hz * (cov[k, 2, 0] * hx + cov[k, 2, 1] * hy + cov[k, 2, 2] * hz))
        S = hsh + R_noise
        log_in = log_eps_in - 0.5 * (math.log(2.0 * math.pi * S) + d * d / S)
        ll = _logaddexp(log_in, log_out)
        if facing:  # n . (R a), the approach in object coordinates
            ax = approach[b, 0]
            ay = approach[b, 1]
            az = approach[b, 2]
            c = (nx * (rotation[k, 0, 0] * ax + rotation[k, 0, 1] * ay + rotation[k, 0, 2] * az)
                 + ny * (rotation[k, 1, 0] * ax + rotation[k, 1, 1] * ay + rotation[k, 1, 2] * az)
                 + nz * (rotation[k, 2, 0] * ax + rotation[k, 2, 1] * ay + rotation[k, 2, 2] * az))
            ll += log_facing(c, facing_floor, facing_width) if math.isfinite(c) else math.log(facing_floor + (
                1.0 - facing_floor))
        out_d[b, k] = d
        out_hsh[b, k] = hsh
        out_ll[b, k] = ll


@njit(**_JIT, parallel=True)
def prescreen_rows(anchor, rotation, cov, disp, approach, R_noise, log_eps_in, log_out, facing_floor, facing_width,
                   box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid, feature_tol,
                   normal_eps, radius, out_d, out_hsh, out_ll):
    """For every displacement ``disp[b]`` (B, 3) and state ``k`` of (anchor, rotation, cov) (L states), with no
    update: the signed distance ``d`` of ``p0_k + R_k u_b``, ``H Sigma_k H^T`` with ``H = (R_k u_b) x n``, and the
    robust log-likelihood ``log[(1-eps) N(d; 0, H Sigma H^T + R) + eps/V]`` plus the facing term of
    ``approach[b]`` (none when ``approach`` is empty), into (B, L) arrays."""
    for b in prange(disp.shape[0]):
        st_node = np.empty(stack_size, np.int64)
        st_d = np.empty(stack_size)
        _prescreen_block(b, anchor, rotation, cov, disp, approach, R_noise, log_eps_in, log_out, facing_floor,
                         facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
                         feature_tol, normal_eps, radius, out_d, out_hsh, out_ll, st_node, st_d)


@njit(**_JIT)
def prescreen_rows_serial(anchor, rotation, cov, disp, approach, R_noise, log_eps_in, log_out, facing_floor,
                          facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
                          feature_tol, normal_eps, radius, out_d, out_hsh, out_ll):
    """Single-threaded twin of :func:`prescreen_rows`."""
    st_node = np.empty(stack_size, np.int64)
    st_d = np.empty(stack_size)
    for b in range(disp.shape[0]):
        _prescreen_block(b, anchor, rotation, cov, disp, approach, R_noise, log_eps_in, log_out, facing_floor,
                         facing_width, box, child, count, tri, stack_size, prim_topo, edge_normal, vert_normal, grid,
                         feature_tol, normal_eps, radius, out_d, out_hsh, out_ll, st_node, st_d)


# ----------------------------------------------------------------------------------------------------------
# leave-one-out inlier responsibilities of every stored contact (RBPF.outlier_probabilities)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def _loo_inlier_chunk(ci, anchor, rotation, cov, U, plane_n, plane_o, noise, weight, R_noise, log_eps_in, log_out,
                      out):
    """Particles of chunk ``ci``: ``out[t] += w_j r_jt`` (``out`` is this chunk's own row of sums)."""
    T = U.shape[0]
    for j in range(ci * CHUNK, min(anchor.shape[0], (ci + 1) * CHUNK)):
        Rj = rotation[j]
        Cj = cov[j]
        wj = weight[j]
        for t in range(T):
            vx = Rj[0, 0] * U[t, 0] + Rj[0, 1] * U[t, 1] + Rj[0, 2] * U[t, 2]
            vy = Rj[1, 0] * U[t, 0] + Rj[1, 1] * U[t, 1] + Rj[1, 2] * U[t, 2]
            vz = Rj[2, 0] * U[t, 0] + Rj[2, 1] * U[t, 1] + Rj[2, 2] * U[t, 2]
            nx = plane_n[j, t, 0]
            ny = plane_n[j, t, 1]
            nz = plane_n[j, t, 2]
            r = nx * (vx + anchor[j, 0]) + ny * (vy + anchor[j, 1]) + nz * (vz + anchor[j, 2]) - plane_o[j, t]
            hx = vy * nz - vz * ny  # h = R_bar u x n
            hy = vz * nx - vx * nz
            hz = vx * ny - vy * nx
            q = (hx * (Cj[0, 0] * hx + Cj[0, 1] * hy + Cj[0, 2] * hz)
                 + hy * (Cj[1, 0] * hx + Cj[1, 1] * hy + Cj[1, 2] * hz)
                 + hz * (Cj[2, 0] * hx + Cj[2, 1] * hy + Cj[2, 2] * hz))
            N = noise[j, t]
            gain = N / max(N - q, 1e-12 * N)  # N / (N - q): the rank-one downdate of contact t
            r_loo = r * gain
            S = R_noise + q * gain
            log_in = log_eps_in - 0.5 * (LOG_2PI + math.log(S) + r_loo * r_loo / S)
            out[t] += wj * _inlier_responsibility(log_in, log_out)


@njit(**_JIT, parallel=True)
def loo_inlier(anchor, rotation, cov, U, plane_n, plane_o, noise, weight, R_noise, log_eps_in, log_out):
    """``sum_j w_j r_jt`` (T,): each stored contact's inlier responsibility under every particle's leave-one-out
    predictive, weighted (:meth:`touchreg.core.filter.RBPF.outlier_probabilities` has the equations)."""
    n_chunks = (anchor.shape[0] + CHUNK - 1) // CHUNK
    part = np.zeros((n_chunks, U.shape[0]))
    for ci in prange(n_chunks):
        _loo_inlier_chunk(ci, anchor, rotation, cov, U, plane_n, plane_o, noise, weight, R_noise, log_eps_in,
                          log_out, part[ci])
    return part.sum(axis=0)


@njit(**_JIT)
def loo_inlier_serial(anchor, rotation, cov, U, plane_n, plane_o, noise, weight, R_noise, log_eps_in, log_out):
    """Single-threaded twin of :func:`loo_inlier` (the same chunked sums, so the same numbers)."""
    n_chunks = (anchor.shape[0] + CHUNK - 1) // CHUNK
    part = np.zeros((n_chunks, U.shape[0]))
    for ci in range(n_chunks):
        _loo_inlier_chunk(ci, anchor, rotation, cov, U, plane_n, plane_o, noise, weight, R_noise, log_eps_in,
                          log_out, part[ci])
    return part.sum(axis=0)


# ----------------------------------------------------------------------------------------------------------
# the pose estimate's mode search (touchreg.core.estimate.estimate_pose)
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def mode_kernel(sq, top, dot_t, dot_q, bt2, br2):
    """``exp(max(-0.5 d2 / bt2 - 0.5 a2 / br2, -60))`` (len(top), J) with ``d2 = max(sq_c + sq_j - 2 dot_t, 0)`` and
    ``a2 = 4 max(1 - dot_q^2, 0)``: estimate_pose's kernel between its candidate centres and every particle, the
    same operations in the same order as its numpy form (one pass instead of a dozen (len(top), J) temporaries)."""
    n, J = dot_t.shape
    out = np.empty((n, J))
    for i in range(n):
        s = sq[top[i]]
        for j in range(J):
            d2 = max(s + sq[j] - 2.0 * dot_t[i, j], 0.0)
            q = dot_q[i, j]
            a2 = 4.0 * max(1.0 - q * q, 0.0)
            out[i, j] = math.exp(max(-0.5 * d2 / bt2 - 0.5 * a2 / br2, -60.0))
    return out
