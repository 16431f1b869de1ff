"""Narrow-band grid in front of the BVH (numba, ``cache=True``): the nearest-primitive query of every
closest-point and signed-distance kernel near the surface.

Layout (built by :func:`build_counts` / :func:`build_fill`, held by ``MeshModel.grid``), one tuple ``grid``:
``(lo, inv_s, s, dims, offs, cand_k, cand_d, cell_r, guard_rel, guard_abs, margin)``

- cells of side ``s`` from ``lo`` (3,), ``dims`` (3,) int64 cells per axis, cell ``c = (ix ny + iy) nz + iz``;
- a cell whose centre ``c`` lies within ``band + h`` of the surface (``h`` the half-diagonal) lists, in
  ``cand_k[offs[c]:offs[c + 1]]`` (int32), every primitive within ``cell_r[c]`` of the centre, sorted by
  ``cand_d`` (float32), their distance from the centre. ``cell_r = min(D2 + 2h, D1 + 4h)`` with ``D1``,
  ``D2`` the centre's nearest and second-nearest distances: then the list holds the nearest primitive of
  every point of the cell, and usually the second-nearest too. ``cand_d`` and ``cell_r`` are stored
  rounded down by ``margin`` (covers their own rounding): they are only ever used as lower bounds.

Query (:func:`nearest`) of a point ``p`` at distance ``r`` from its cell's centre: test the listed
primitives in order and stop once ``cand_d - r`` (a lower bound of the distance of every later one) reaches
the bar; a primitive not listed is farther than ``cell_r - r``. The answer is taken from the grid only if
it is *clear*: the lower bound of every other primitive's squared distance exceeds the best one's by
``guard_rel d2 + guard_abs``. Then the BVH's traversal (``_kernels._nearest``) would return the same
primitive with the same ``(d2, v, w, region)`` bit for bit -- both evaluate the same
``point_triangle(p, k)``, and the BVH's pruning tests (box distance, plane distance) differ from the
triangle distance by rounding only (relative ~1e-14 for these coordinates), far below the guard (1e-9
relative, plus (1e-9 extent)^2 absolute). Otherwise -- shared edges and vertices (two primitives at the
same distance), split slivers (the same face twice), points outside the band or the grid -- the BVH
answers: exact results for every point, identical to the BVH's.

Second-nearest (``want_second``, the certificate of ``_kernels.signed_distance_point``): the smallest of
the other listed primitives' squared distances and ``(cell_r - r)^2``: a lower bound of the BVH's
``second2``, equal to it when the second-nearest is listed (most cells), so the certified radius is never
larger than the BVH's and usually the same.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._kernels import CHUNK, _box_d2, _nearest, _resolve, point_triangle

_JIT = dict(cache=True, error_model="numpy", fastmath=False)
CELL_BLOCK = 256  # cells per parallel work item of the build


# ----------------------------------------------------------------------------------------------------------
# build
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def _cell_centre(c, lo, s, dims):
    ny = dims[1]
    nz = dims[2]
    ix = c // (ny * nz)
    iy = (c // nz) % ny
    iz = c % nz
    return lo[0] + (ix + 0.5) * s, lo[1] + (iy + 0.5) * s, lo[2] + (iz + 0.5) * s


@njit(**_JIT)
def _within(px, py, pz, R2, box, child, count, tri, stack, out_k, out_d, n):
    """Write every primitive within squared distance ``R2`` of p (depth-first over the BVH) from index ``n``
    (``out_k`` None-like when of length 0: count only); returns the new end index."""
    sp = 0
    node = 0
    store = out_k.shape[0] > 0
    while True:
        cnt = count[node]
        if cnt > 0:
            s = child[node]
            for k in range(s, s + cnt):
                d2 = point_triangle(px, py, pz, tri, k)[0]
                if d2 <= R2:
                    if store:
                        out_k[n] = k
                        out_d[n] = math.sqrt(d2)
                    n += 1
        else:
            lft = node + 1
            rgt = child[node]
            if _box_d2(box, lft, px, py, pz) <= R2:
                if _box_d2(box, rgt, px, py, pz) <= R2:
                    stack[sp] = rgt
                    sp += 1
                node = lft
                continue
            if _box_d2(box, rgt, px, py, pz) <= R2:
                node = rgt
                continue
        if sp == 0:
            break
        sp -= 1
        node = stack[sp]
    return n


@njit(**_JIT)
def _counts_block(bi, lo, s, dims, band, box, child, count, tri, stack_size, cell_r, cnt):
    h = 0.5 * s * math.sqrt(3.0)
    n_cells = dims[0] * dims[1] * dims[2]
    st_node = np.empty(stack_size, np.int64)
    st_d = np.empty(stack_size)
    none_k = np.empty(0, np.int32)
    none_d = np.empty(0)
    for c in range(bi * CELL_BLOCK, min(n_cells, (bi + 1) * CELL_BLOCK)):
        px, py, pz = _cell_centre(c, lo, s, dims)
        r = _nearest(px, py, pz, box, child, count, tri, st_node, st_d, np.inf, True)
        d1 = math.sqrt(r[1])
        if d1 > band + h:
            cell_r[c] = -1.0
            cnt[c] = 0
            continue
        R = min(math.sqrt(r[5]) + 2.0 * h, d1 + 3.0 * h)  # r[5] = second2 (inf for a single primitive)
        cell_r[c] = R
        cnt[c] = _within(px, py, pz, R * R * (1.0 + 1e-12), box, child, count, tri, st_node, none_k, none_d, 0)


@njit(**_JIT, parallel=True)
def build_counts(lo, s, dims, band, box, child, count, tri, stack_size, cell_r, cnt):
    """Pass 1: per cell the list radius ``cell_r`` (-1 outside the band) and the list length ``cnt``."""
    for bi in prange((dims[0] * dims[1] * dims[2] + CELL_BLOCK - 1) // CELL_BLOCK):
        _counts_block(bi, lo, s, dims, band, box, child, count, tri, stack_size, cell_r, cnt)


@njit(**_JIT)
def build_counts_serial(lo, s, dims, band, box, child, count, tri, stack_size, cell_r, cnt):
    """Single-threaded twin of :func:`build_counts`."""
    for bi in range((dims[0] * dims[1] * dims[2] + CELL_BLOCK - 1) // CELL_BLOCK):
        _counts_block(bi, lo, s, dims, band, box, child, count, tri, stack_size, cell_r, cnt)


@njit(**_JIT)
def _fill_block(bi, lo, s, dims, box, child, count, tri, stack_size, cell_r, start, margin, cand):
    n_cells = dims[0] * dims[1] * dims[2]
    st = np.empty(stack_size, np.int64)
    kk = np.empty(tri.shape[0], np.int32)
    dd = np.empty(tri.shape[0])
    for c in range(bi * CELL_BLOCK, min(n_cells, (bi + 1) * CELL_BLOCK)):
        a = start[c]
        if a < 0:
            continue
        px, py, pz = _cell_centre(c, lo, s, dims)
        R = cell_r[c]
        n = _within(px, py, pz, R * R * (1.0 + 1e-12), box, child, count, tri, st, kk, dd, 0)
        order = np.argsort(dd[:n], kind="mergesort")  # stable: ties keep the tree order (deterministic)
        cand[a, 0] = _down32(R - margin)  # header: the list radius and the list length
        cand[a, 1] = np.float32(n)
        for i in range(n):
            cand[a + 1 + i, 0] = _down32(dd[order[i]] - margin)
            cand[a + 1 + i, 1] = np.float32(kk[order[i]])  # exact: primitive ids < 2^24 (checked by the caller)


@njit(**_JIT)
def _down32(x):
    """``x`` as float32, rounded towards -inf (a lower bound stays one)."""
    y = np.float32(x)
    if np.float64(y) > x:
        y = np.nextafter(y, np.float32(-np.inf))
    return y


@njit(**_JIT, parallel=True)
def build_fill(lo, s, dims, box, child, count, tri, stack_size, cell_r, start, margin, cand):
    """Pass 2: the sorted candidate lists, each behind its header row ``(cell_r, length)``."""
    for bi in prange((dims[0] * dims[1] * dims[2] + CELL_BLOCK - 1) // CELL_BLOCK):
        _fill_block(bi, lo, s, dims, box, child, count, tri, stack_size, cell_r, start, margin, cand)


@njit(**_JIT)
def build_fill_serial(lo, s, dims, box, child, count, tri, stack_size, cell_r, start, margin, cand):
    """Single-threaded twin of :func:`build_fill`."""
    for bi in range((dims[0] * dims[1] * dims[2] + CELL_BLOCK - 1) // CELL_BLOCK):
        _fill_block(bi, lo, s, dims, box, child, count, tri, stack_size, cell_r, start, margin, cand)


# ----------------------------------------------------------------------------------------------------------
# query
# ----------------------------------------------------------------------------------------------------------
@njit(**_JIT)
def nearest(px, py, pz, grid, box, child, count, tri, st_node, st_d, want_second):
    """``_kernels._nearest(p, ..., bound2=inf, want_second)`` with the same result (see the module
    docstring), answered from the narrow-band grid where the answer is clear, by the BVH otherwise.
    ``second2`` (``want_second``) is a lower bound of the BVH's, equal to it in most cells."""
    lo, inv_s, s, dims, start, cand, guard_rel, guard_abs, margin = grid
    fx = (px - lo[0]) * inv_s
    fy = (py - lo[1]) * inv_s
    fz = (pz - lo[2]) * inv_s
    if 0.0 <= fx < dims[0] and 0.0 <= fy < dims[1] and 0.0 <= fz < dims[2]:
        c = (int(fx) * dims[1] + int(fy)) * dims[2] + int(fz)
        a = start[c]
        if a >= 0:
            b = a + 1 + int(cand[a, 1])
            cx, cy, cz = _cell_centre(c, lo, s, dims)
            r = math.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2) + margin
            best = np.inf
            second = np.inf
            bk = -1
            bv = 0.0
            bw = 0.0
            breg = 0
            rest = np.inf  # lower bound of the squared distance of the listed primitives not tested
            for m in range(a + 1, b):
                lb = cand[m, 0] - r
                if lb > 0.0:
                    lb2 = lb * lb
                    if lb2 >= (second if want_second else best + guard_rel * best + guard_abs):
                        rest = lb2
                        break
                k = int(cand[m, 1])
                d2, v, w, reg = point_triangle(px, py, pz, tri, k)
                if d2 < best:
                    second = best
                    best = d2
                    bk = k
                    bv = v
                    bw = w
                    breg = reg
                elif d2 < second:
                    second = d2
            ex = cand[a, 0] - r
            excluded = ex * ex if ex > 0.0 else 0.0  # primitives not listed are at least this far (squared)
            other = min(second, rest, excluded)
            if other > best + guard_rel * best + guard_abs:
                return bk, best, bv, bw, breg, (min(second, excluded) if want_second else np.inf)
    return _nearest(px, py, pz, box, child, count, tri, st_node, st_d, np.inf, want_second)


@njit(**_JIT)
def signed_distance_point(
    px, py, pz, k_prev, qx, qy, qz, radius, box, child, count, tri, st_node, st_d, prim_topo, edge_normal,
    vert_normal, grid, feature_tol, normal_eps, probe_radius, certify=True,
):
    """``d = sd(p) - r`` and its gradient normal for one point, reusing a certified nearest primitive.

    A full search (``_nearest`` with ``want_second``) returns the nearest primitive ``k`` of a point
    ``q`` together with a radius within which ``k`` stays the unique nearest primitive (half the gap to
    the second-nearest, triangle inequality). If ``k_prev >= 0`` and ``p`` lies within ``radius`` of
    ``q``, the answer is ``k_prev`` with one point-triangle test and no traversal - exact, not an
    approximation; otherwise a new full search certifies ``p`` itself. This is what makes the iterated
    EKF's later passes and the re-linearization's re-queries cheap: those points move by a fraction of
    a triangle. Returns ``(d, nx, ny, nz, k, qx, qy, qz, radius)`` (the certificate to pass next time).
    ``certify=False``: a plain search (radius 0), for a caller that will not reuse the answer.
    """
    dx = px - qx
    dy = py - qy
    dz = pz - qz
    if k_prev >= 0 and dx * dx + dy * dy + dz * dz < radius * radius:
        k = k_prev
        d2, v, w, reg = point_triangle(px, py, pz, tri, k)
    else:
        k, d2, v, w, reg, second2 = nearest(px, py, pz, grid, box, child, count, tri, st_node, st_d, certify)
        radius = 0.5 * (np.sqrt(second2) - np.sqrt(d2)) if certify and second2 < np.inf else 0.0
        qx = px
        qy = py
        qz = pz
    sd, nx, ny, nz, cx, cy, cz, feat = _resolve(
        px, py, pz, k, v, w, reg, tri, prim_topo, edge_normal, vert_normal, feature_tol, normal_eps)
    return sd - probe_radius, nx, ny, nz, k, qx, qy, qz, radius


@njit(**_JIT)
def _closest_points_chunk(
    ci, pts, order, box, child, count, tri, stack_size, prim_face, prim_topo, edge_normal, vert_normal, grid,
    feature_tol, normal_eps, radius, out_dist, out_closest, out_normal, out_feature, out_face,
):
    """Queries ``ci * CHUNK`` up to ``(ci + 1) * CHUNK`` of :func:`closest_points`."""
    n = pts.shape[0]
    st_node = np.empty(stack_size, np.int64)
    st_d = np.empty(stack_size)
    for ii in range(ci * CHUNK, min(n, (ci + 1) * CHUNK)):
        i = order[ii]
        px = pts[i, 0]
        py = pts[i, 1]
        pz = pts[i, 2]
        k, d2, v, w, reg, _ = nearest(px, py, pz, grid, box, child, count, tri, st_node, st_d, False)
        sd, nx, ny, nz, cx, cy, cz, feat = _resolve(
            px, py, pz, k, v, w, reg, tri, prim_topo, edge_normal, vert_normal, feature_tol, normal_eps)
        out_dist[i] = sd - radius
        out_closest[i, 0] = cx
        out_closest[i, 1] = cy
        out_closest[i, 2] = cz
        out_normal[i, 0] = nx
        out_normal[i, 1] = ny
        out_normal[i, 2] = nz
        out_feature[i] = feat
        out_face[i] = prim_face[k]


@njit(**_JIT, parallel=True)
def closest_points(
    pts, order, box, child, count, tri, stack_size, prim_face, prim_topo, edge_normal, vert_normal, grid,
    feature_tol, normal_eps, radius, out_dist, out_closest, out_normal, out_feature, out_face,
):
    """Closest point, signed distance, gradient normal and feature for every row of ``pts``.

    Sign: ``sign((p - c) . n_c)`` with ``n_c`` the angle-weighted pseudonormal of the feature containing
    ``c`` (Baerentzen & Aanaes 2005): face normal, edge normal (sum of incident face normals), or the
    angle-weighted vertex normal. ``out_dist = sign |p - c| - radius``. ``out_normal`` is
    ``sign (p - c) / |p - c|`` (the gradient of the distance) unless ``|p - c| <= normal_eps``, where it is
    ``n_c``. Feature: number of barycentrics of ``c`` that are ``<= feature_tol`` (0 face, 1 edge, 2 vertex).
    Rows are processed in the sequence ``order`` (a permutation, e.g. by Morton code, for cache locality).
    """
    for ci in prange((pts.shape[0] + CHUNK - 1) // CHUNK):
        _closest_points_chunk(
            ci, pts, order, box, child, count, tri, stack_size, prim_face, prim_topo, edge_normal,
            vert_normal, grid, feature_tol, normal_eps, radius, out_dist, out_closest, out_normal, out_feature,
            out_face,
        )


@njit(**_JIT)
def closest_points_serial(
    pts, order, box, child, count, tri, stack_size, prim_face, prim_topo, edge_normal, vert_normal, grid,
    feature_tol, normal_eps, radius, out_dist, out_closest, out_normal, out_feature, out_face,
):
    """Single-threaded twin of :func:`closest_points`: never touches numba's threading layer."""
    for ci in range((pts.shape[0] + CHUNK - 1) // CHUNK):
        _closest_points_chunk(
            ci, pts, order, box, child, count, tri, stack_size, prim_face, prim_topo, edge_normal,
            vert_normal, grid, feature_tol, normal_eps, radius, out_dist, out_closest, out_normal, out_feature,
            out_face,
        )
