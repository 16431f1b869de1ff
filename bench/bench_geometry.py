"""Benchmark of the geometry kernel (core/geometry.py) against trimesh.proximity.

Meshes: heightfield solids (grid spacing 1, z ~ U[0, 10], vertical walls, base fan at z = -10), like the
project's object A but finer: 100 x 100 cells (21 200 faces) and 707 x 707 cells (~1 000 000 faces).
Query points: area-uniform surface samples plus N(0, 1) offsets along the face normal, i.e. the
near-surface points of a particle filter, in random order. Rays: vertical probes from above.

Usage: ``python bench/bench_geometry.py [--json FILE] [--points N] [--repeats R] [--skip-large]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numba
import numpy as np
import trimesh
from touchreg.core.geometry import MeshModel


def heightfield_solid(cells: int, spacing: float = 1.0, zmax: float = 10.0, base: float = -10.0,
                      seed: int = 0) -> trimesh.Trimesh:
    """Closed heightfield like object A (docs/design.md, "Simulation"): (cells+1)^2 top vertices with z ~ U[0, zmax],
    vertical walls down to ``base``, a flat base fanned around its centre (long thin triangles, as in CAD
    meshes and in core/objects.py)."""
    rng = np.random.default_rng(seed)
    m = cells + 1
    x = np.arange(m) * spacing
    X, Y = np.meshgrid(x, x, indexing="ij")
    top = np.stack([X.ravel(), Y.ravel(), rng.uniform(0.0, zmax, X.size)], 1)
    idx = np.arange(m * m).reshape(m, m)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f_top = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])  # CCW seen from above
    ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[::-1, -1][1:], idx[0, ::-1][1:-1]])  # CCW
    n_top, n_ring = m * m, len(ring)
    low = top[ring].copy()
    low[:, 2] = base
    centre = np.array([[x[-1] / 2, x[-1] / 2, base]])
    r0, r1 = ring, np.roll(ring, -1)
    l0 = n_top + np.arange(n_ring)
    l1 = np.roll(l0, -1)
    f_wall = np.concatenate([np.stack([r0, l1, r1], 1), np.stack([r0, l0, l1], 1)])
    f_base = np.stack([np.full(n_ring, n_top + n_ring), l1, l0], 1)  # faces down
    vertices = np.concatenate([top, low, centre])
    return trimesh.Trimesh(vertices, np.concatenate([f_top, f_wall, f_base]), process=False)


def near_surface_points(model: MeshModel, n: int, rng: np.random.Generator, sigma: float = 1.0) -> np.ndarray:
    p, f = model.sample_surface(n, rng)
    return p + rng.normal(0.0, sigma, (n, 1)) * model.face_normals[f]


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_mesh(name: str, mesh: trimesh.Trimesh, n_points: int, repeats: int, trimesh_subset: int | None,
               rng: np.random.Generator) -> dict:
    t0 = time.perf_counter()
    model = MeshModel(mesh)
    build = time.perf_counter() - t0
    pts = near_surface_points(model, n_points, rng)
    model.query(pts[:10])  # compile / load cache outside the timing
    row: dict = {"mesh": name, "faces": model.n_faces, "points": n_points, "build_s": build}
    max_threads = numba.config.NUMBA_NUM_THREADS
    for threads in sorted({1, min(2, max_threads)}):
        numba.set_num_threads(threads)
        t = median_time(lambda: model.query(pts), repeats)
        row[f"query_s_{threads}t"] = t
        row[f"qps_{threads}t"] = n_points / t
    numba.set_num_threads(max_threads)
    if trimesh_subset:
        sub = pts[:trimesh_subset]
        trimesh.proximity.closest_point(mesh, sub[:10])  # builds trimesh's rtree outside the timing
        t_tm = median_time(lambda: trimesh.proximity.closest_point(mesh, sub), max(1, repeats // 3))
        t_tm_full = t_tm * n_points / len(sub)
        c_tm, d_tm, _ = trimesh.proximity.closest_point(mesh, sub)
        q = model.query(sub)
        row.update(
            trimesh_s=t_tm_full,
            trimesh_points_timed=len(sub),
            speedup_1t=t_tm_full / row["query_s_1t"],
            speedup_best=t_tm_full / min(row[k] for k in row if k.startswith("query_s_")),
            max_abs_dist_diff=float(np.max(np.abs(np.abs(q.distance) - d_tm))),
        )
    # rays: vertical probes from above, as in the automatic mode (docs/design.md, "Selection")
    lo, hi = model.bounds
    o = np.column_stack([rng.uniform(lo[0], hi[0], n_points), rng.uniform(lo[1], hi[1], n_points),
                         np.full(n_points, hi[2] + 5.0)])
    d = np.tile([0.0, 0.0, -1.0], (n_points, 1))
    model.raycast(o[:10], d[:10])
    row["ray_s"] = median_time(lambda: model.raycast(o, d), repeats)
    ball = model.with_probe_radius(1.0)
    ball.raycast(o[:10], d[:10])
    row["ball_ray_s"] = median_time(lambda: ball.raycast(o, d), repeats)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--trimesh-points", type=int, default=20_000,
                    help="points timed for trimesh (scaled to --points)")
    ap.add_argument("--skip-large", action="store_true", help="skip the 1M-face mesh")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = [bench_mesh("heightfield 100x100", heightfield_solid(100), args.points, args.repeats,
                       min(args.trimesh_points, args.points), rng)]
    if not args.skip_large:
        rows.append(bench_mesh("heightfield 707x707", heightfield_solid(707), args.points, args.repeats,
                               None, rng))
    print(f"numba {numba.__version__}, threading layer {numba.threading_layer()}, "
          f"max threads {numba.config.NUMBA_NUM_THREADS}")
    hdr = (f"{'mesh':22s} {'faces':>9s} {'build s':>8s} {'query 1t ms':>11s} {'query 2t ms':>11s} "
           f"{'Mq/s 1t':>8s} {'Mq/s 2t':>8s} {'trimesh ms':>10s} {'x 1t':>6s} {'x best':>6s} "
           f"{'ray ms':>7s} {'ball ms':>7s}")
    print(hdr)
    for r in rows:
        tm = f"{1e3 * r['trimesh_s']:10.1f}" if "trimesh_s" in r else f"{'-':>10s}"
        x1 = f"{r['speedup_1t']:6.1f}" if "speedup_1t" in r else f"{'-':>6s}"
        xb = f"{r['speedup_best']:6.1f}" if "speedup_best" in r else f"{'-':>6s}"
        q2 = r.get("query_s_2t", float("nan"))
        print(f"{r['mesh']:22s} {r['faces']:9d} {r['build_s']:8.2f} {1e3 * r['query_s_1t']:11.2f} "
              f"{1e3 * q2:11.2f} {r['qps_1t'] / 1e6:8.2f} {r.get('qps_2t', float('nan')) / 1e6:8.2f} "
              f"{tm} {x1} {xb} {1e3 * r['ray_s']:7.2f} {1e3 * r['ball_ray_s']:7.2f}")
    for r in rows:
        if "max_abs_dist_diff" in r:
            print(f"{r['mesh']}: max |distance - trimesh distance| = {r['max_abs_dist_diff']:.2e} "
                  f"(trimesh timed on {r['trimesh_points_timed']} points)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
