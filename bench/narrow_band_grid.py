"""Prototype, not used by touchreg: a narrow-band grid for nearest-primitive queries near the surface, against
the BVH (``MeshModel``'s kernel) on the same points.

Run: .venv/bin/python bench/narrow_band_grid.py [--objects A,C] [--cells 1,2] [--threads 1]

Every grid cell whose centre lies within ``band + h`` of the surface (``h`` the cell's half-diagonal) keeps
every primitive that can be the nearest one for some point in the cell -- those within ``D(c) + 2h`` of the
centre ``c``, ``D(c)`` the centre's nearest distance (triangle inequality) -- sorted by their distance from the
centre. A query in such a cell tests them in that order and stops once ``dist(c, prim) - |p - c|`` (a lower
bound) reaches the best so far; a point outside the band falls back to the BVH. Exact: the printed
``max|dd2|`` compares the squared distances with the BVH's (``same k`` differs only where the closest point is
shared by several triangles).

Measured 2026-12-14 (one thread, 16 000 points at N(0, 0.5) off the surface): A 83-110 ns vs 257 ns per query
(BVH), C 173-190 ns vs 402 ns, build 0.06-0.26 s at cell sizes 1-2 units. Why it is not in the product yet: see
issue 6 (it would cut the update and the table runs, and move the issue's overhead ratio the wrong way).
"""

from __future__ import annotations

import argparse
import math
import time

import numba
import numpy as np
from numba import njit, prange
from touchreg.app.catalogue import get_model
from touchreg.core import _kernels as _kern

_J = dict(cache=False, error_model="numpy")


@njit(**_J)
def _within(px, py, pz, R2, box, child, count, tri, stack, out_k, out_d, n):
    """Append every primitive within squared distance ``R2`` of p (depth-first over the BVH) from index n."""
    sp = 0
    node = 0
    while True:
        cnt = count[node]
        if cnt > 0:
            s = child[node]
            for k in range(s, s + cnt):
                d2 = _kern.point_triangle(px, py, pz, tri, k)[0]
                if d2 <= R2:
                    out_k[n] = k
                    out_d[n] = math.sqrt(d2)
                    n += 1
        else:
            lft = node + 1
            rgt = child[node]
            if _kern._box_d2(box, lft, px, py, pz) <= R2:
                if _kern._box_d2(box, rgt, px, py, pz) <= R2:
                    stack[sp] = rgt
                    sp += 1
                node = lft
                continue
            if _kern._box_d2(box, rgt, px, py, pz) <= R2:
                node = rgt
                continue
        if sp == 0:
            break
        sp -= 1
        node = stack[sp]
    return n


@njit(**_J)
def _centre(c, lo, s, ny, nz):
    ix = c // (ny * nz)
    iy = (c // nz) % ny
    iz = c % nz
    return lo[0] + (ix + 0.5) * s, lo[1] + (iy + 0.5) * s, lo[2] + (iz + 0.5) * s


@njit(**_J, parallel=True)
def build_counts(lo, s, dims, band, box, child, count, tri, stack_size, P, Dc, cnt):
    nx, ny, nz = dims
    h = 0.5 * s * math.sqrt(3.0)
    n_cells = nx * ny * nz
    for ci in prange((n_cells + 255) // 256):
        st_node = np.empty(stack_size, np.int64)
        st_d = np.empty(stack_size)
        tk = np.empty(P, np.int64)
        td = np.empty(P)
        for c in range(ci * 256, min(n_cells, (ci + 1) * 256)):
            px, py, pz = _centre(c, lo, s, ny, nz)
            d2 = _kern._nearest(px, py, pz, box, child, count, tri, st_node, st_d, np.inf, False)[1]
            Dc[c] = math.sqrt(d2)
            if Dc[c] > band + h:
                cnt[c] = 0
                continue
            R = Dc[c] + 2 * h
            cnt[c] = _within(px, py, pz, R * R * (1 + 1e-12), box, child, count, tri, st_node, tk, td, 0)


@njit(**_J, parallel=True)
def build_fill(lo, s, dims, box, child, count, tri, stack_size, Dc, offs, cand_k, cand_d):
    nx, ny, nz = dims
    h = 0.5 * s * math.sqrt(3.0)
    n_cells = nx * ny * nz
    for ci in prange((n_cells + 255) // 256):
        st = np.empty(stack_size, np.int64)
        for c in range(ci * 256, min(n_cells, (ci + 1) * 256)):
            a = offs[c]
            b = offs[c + 1]
            if b == a:
                continue
            px, py, pz = _centre(c, lo, s, ny, nz)
            R = Dc[c] + 2 * h
            _within(px, py, pz, R * R * (1 + 1e-12), box, child, count, tri, st, cand_k, cand_d, a)
            for i in range(a + 1, b):  # insertion sort by distance from the centre (short lists)
                kk = cand_k[i]
                dd = cand_d[i]
                j = i - 1
                while j >= a and cand_d[j] > dd:
                    cand_k[j + 1] = cand_k[j]
                    cand_d[j + 1] = cand_d[j]
                    j -= 1
                cand_k[j + 1] = kk
                cand_d[j + 1] = dd


@njit(**_J, parallel=True)
def grid_query(pts, lo, s, dims, offs, cand_k, cand_d, tri, box, child, count, stack_size, out_k, out_d2):
    nx, ny, nz = dims
    n = pts.shape[0]
    for ci in prange((n + 63) // 64):
        st_node = np.empty(stack_size, np.int64)
        st_d = np.empty(stack_size)
        for i in range(ci * 64, min(n, (ci + 1) * 64)):
            px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
            fx = (px - lo[0]) / s
            fy = (py - lo[1]) / s
            fz = (pz - lo[2]) / s
            done = False
            if 0 <= fx < nx and 0 <= fy < ny and 0 <= fz < nz:
                c = (int(fx) * ny + int(fy)) * nz + int(fz)
                a = offs[c]
                b = offs[c + 1]
                if b > a:
                    done = True
                    cx, cy, cz = _centre(c, lo, s, ny, nz)
                    r = math.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
                    best = np.inf
                    bk = -1
                    for m in range(a, b):
                        lb = cand_d[m] - r
                        if lb > 0 and lb * lb >= best:
                            break
                        d2 = _kern.point_triangle(px, py, pz, tri, cand_k[m])[0]
                        if d2 < best:
                            best = d2
                            bk = cand_k[m]
                    out_k[i] = bk
                    out_d2[i] = best
            if not done:
                r = _kern._nearest(px, py, pz, box, child, count, tri, st_node, st_d, np.inf, False)
                out_k[i] = r[0]
                out_d2[i] = r[1]


@njit(**_J, parallel=True)
def bvh_query(pts, tri, box, child, count, stack_size, out_k, out_d2):
    n = pts.shape[0]
    for ci in prange((n + 63) // 64):
        st_node = np.empty(stack_size, np.int64)
        st_d = np.empty(stack_size)
        for i in range(ci * 64, min(n, (ci + 1) * 64)):
            r = _kern._nearest(pts[i, 0], pts[i, 1], pts[i, 2], box, child, count, tri, st_node, st_d, np.inf, False)
            out_k[i] = r[0]
            out_d2[i] = r[1]


def _median_ns(f, args: tuple, n: int, repeats: int = 30) -> float:
    f(*args)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(*args)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) / n * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="A,C")
    ap.add_argument("--cells", default="1,2", help="cell sizes (mesh units)")
    ap.add_argument("--band", type=float, default=3.0, help="half-width of the band around the surface")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    numba.set_num_threads(args.threads)
    for obj in args.objects.split(","):
        m = get_model(obj)
        tri, box, child, count, ss = m._tri, m._box, m._child, m._count, m._stack_size
        rng = np.random.default_rng(0)
        q = m.query(rng.uniform(m.bounds[0], m.bounds[1], (16000, 3)))
        pts = np.ascontiguousarray(q.closest + (m.probe_radius + rng.normal(0, 0.5, 16000))[:, None] * q.normal)
        for s in (float(x) for x in args.cells.split(",")):
            lo = m.bounds[0] - args.band - s
            dims = tuple(int(x) for x in np.ceil((m.bounds[1] + args.band + s - lo) / s))
            nc = dims[0] * dims[1] * dims[2]
            t0 = time.perf_counter()
            Dc, cnt = np.empty(nc), np.zeros(nc, np.int64)
            build_counts(lo, s, dims, args.band, box, child, count, tri, ss, len(tri), Dc, cnt)
            offs = np.zeros(nc + 1, np.int64)
            offs[1:] = np.cumsum(cnt)
            ck, cd = np.empty(offs[-1], np.int64), np.empty(offs[-1])
            build_fill(lo, s, dims, box, child, count, tri, ss, Dc, offs, ck, cd)
            build = time.perf_counter() - t0
            gk, gd = np.empty(len(pts), np.int64), np.empty(len(pts))
            bk, bd = np.empty(len(pts), np.int64), np.empty(len(pts))
            tg = _median_ns(grid_query, (pts, lo, s, dims, offs, ck, cd, tri, box, child, count, ss, gk, gd), len(pts))
            tb = _median_ns(bvh_query, (pts, tri, box, child, count, ss, bk, bd), len(pts))
            print(f"{obj} ({m.n_faces} faces) cell {s}: {nc} cells, {int((cnt > 0).sum())} in the band, "
                  f"{cnt[cnt > 0].mean():.1f} candidates each, built in {build:.2f} s (incl. compile on the first) | "
                  f"grid {tg:.0f} ns, BVH {tb:.0f} ns per query | max|dd2| {np.abs(gd - bd).max():.1e}, "
                  f"same k {np.mean(gk == bk):.3f}")


if __name__ == "__main__":
    main()
