"""The objects of the paper's simulations (Fig. 3: A, B, C) and its demo metal part (Fig. 1, Sec. V-B).

Every mesh is built directly with numpy (grids, extrusions, a conforming Delaunay triangulation of a
planar straight-line graph); trimesh is only the container. All builders are pure and deterministic
given their seed, and every solid they return is watertight with outward normals.

- A (Sec. V-A): vertices every 10 units on a 100 x 100 grid, z ~ U[0, 10], closed into a solid with
  vertical walls and a flat base at z = -10.
- B: the same footprint, "hierarchical": a coarse piecewise-planar surface (a few large facets) with
  fine random relief in only a few patches, so a few regions carry most of the information.
- C: a stamped sheet-metal part (the paper's mesh is not available): plate, embossed boss with sloped
  walls, dimples and a bent flange, as a thin closed shell.
- demo: the real metal object, in mm: a block with an arrangement of inclined planes at its centre
  (used for registration) and validation holes around it, with a feature dict listing the holes.

``accessible_faces`` gives the faces a probe can touch in the automatic mode (descending along -z) or
the human-guided mode (anything not facing down).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import Delaunay, HalfspaceIntersection, cKDTree

DEFAULT_SEEDS: dict[str, int] = {"A": 1, "B": 2, "C": 3, "demo": 0}

# ----------------------------------------------------------------------------------------------------
# Small mesh-building helpers
# ----------------------------------------------------------------------------------------------------


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    """Triangles of an nx x ny vertex grid (index ``i * ny + j``), diagonal (i,j)-(i+1,j+1), CCW in xy."""
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b = a + ny  # (i+1, j)
    c = b + 1  # (i+1, j+1)
    d = a + 1  # (i, j+1)
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Directed edges (as wound by their face) that belong to exactly one face."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return e[counts[inv.ravel()] == 1]


def _merge_soup(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces from a (T, 3, 3) triangle soup, merging exactly equal coordinates."""
    v, inv = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    return v, inv.reshape(-1, 3)


def _extrude_down(
    vertices: np.ndarray, edges: np.ndarray, bottom_z: float, centre_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Vertical walls under the directed boundary ``edges`` of an upward-facing surface, down to
    ``bottom_z``, closed by a fan around ``centre_xy`` (the region must be star-shaped about it).

    Works for an outer boundary (CCW seen from above: walls face out, the fan faces down) and for the
    rim of a hole (CW: walls face into the hole, the fan, i.e. the hole's floor, faces up) alike.
    Returns new vertices (appended after ``vertices``) and the new faces.
    """
    n = len(vertices)
    rim = np.unique(edges)
    low_index = np.full(n, -1)
    low_index[rim] = n + np.arange(len(rim))
    low = vertices[rim].copy()
    low[:, 2] = bottom_z
    centre = len(vertices) + len(rim)
    u, v = edges[:, 0], edges[:, 1]
    ul, vl = low_index[u], low_index[v]
    c = np.full(len(edges), centre)
    # (u, v', v) and (u, u', v') face to the right of u->v, i.e. away from the surface's material.
    faces = np.concatenate([np.stack([u, vl, v], 1), np.stack([u, ul, vl], 1), np.stack([c, vl, ul], 1)])
    new_v = np.concatenate([low, [[centre_xy[0], centre_xy[1], bottom_z]]])
    return new_v, faces


def _close_heightfield(
    vertices: np.ndarray,
    faces: np.ndarray,
    base_z: float,
    centre_xy: np.ndarray,
    holes: list[tuple[np.ndarray, float, float]] | None = None,
) -> trimesh.Trimesh:
    """Close an upward-facing height-field surface into a solid: vertical walls and a flat base at
    ``base_z``; rims of ``holes`` given as (centre_xy, radius, floor_z) become blind cylindrical holes."""
    edges = _boundary_edges(faces)
    v_all, f_all = [vertices], [faces]
    mid_xy = vertices[edges, :2].mean(axis=1)
    outer = np.ones(len(edges), dtype=bool)
    for c, r, floor_z in holes or []:
        on_rim = np.linalg.norm(mid_xy - c, axis=1) < 1.05 * r
        outer &= ~on_rim
        nv, nf = _extrude_down(np.concatenate(v_all), edges[on_rim], floor_z, c)
        v_all.append(nv)
        f_all.append(nf)
    nv, nf = _extrude_down(np.concatenate(v_all), edges[outer], base_z, centre_xy)
    v_all.append(nv)
    f_all.append(nf)
    mesh = trimesh.Trimesh(np.concatenate(v_all), np.concatenate(f_all), process=True)
    return _checked_solid(mesh)


def _checked_solid(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight or not mesh.is_winding_consistent:
        raise RuntimeError("object builder produced a non-watertight mesh")  # a bug, not user input
    if mesh.volume < 0:  # keep normals outward
        mesh.invert()
    return mesh


def _conforming_delaunay(
    points: np.ndarray, segments: np.ndarray, max_rounds: int = 30
) -> tuple[np.ndarray, np.ndarray]:
    """Delaunay triangulation of 2-D ``points`` in which every constraint segment (index pairs) is a
    union of triangle edges: a segment missing from the triangulation is split at its midpoint and the
    points re-triangulated, until all are present (conforming Delaunay). Triangles come out CCW."""
    pts = np.asarray(points, dtype=float)
    segs = np.unique(np.sort(np.asarray(segments, dtype=np.int64).reshape(-1, 2), axis=1), axis=0)
    for _ in range(max_rounds):
        tri = Delaunay(pts)
        if len(tri.coplanar):
            raise RuntimeError("duplicate points in triangulation input")
        s = tri.simplices
        e = np.sort(np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]]), axis=1)
        n = len(pts)
        have = np.isin(np.sort(segs, 1) @ [n, 1], e @ [n, 1])
        if have.all():
            a, b, c = (pts[s[:, k]] for k in range(3))
            cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
            s = np.where((cross < 0)[:, None], s[:, [0, 2, 1]], s)
            return pts, s
        miss = segs[~have]
        mids = n + np.arange(len(miss))
        pts = np.concatenate([pts, pts[miss].mean(axis=1)])
        segs = np.concatenate([segs[have], np.stack([miss[:, 0], mids], 1), np.stack([mids, miss[:, 1]], 1)])
    raise RuntimeError("conforming Delaunay did not converge")


def _polyline(points: np.ndarray, closed: bool, step: float) -> np.ndarray:
    """Points along a polyline, each leg subdivided so no piece is longer than ``step``."""
    p = np.asarray(points, dtype=float)
    legs = list(zip(p, np.roll(p, -1, 0), strict=True)) if closed else list(zip(p[:-1], p[1:], strict=True))
    out = []
    for a, b in legs:
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(k)[:, None] / k))
    if not closed:
        out.append(p[-1:])
    return np.concatenate(out)


class _PSLG:
    """A planar straight-line graph under construction: points plus constraint segments."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.segments: list[np.ndarray] = []
        self.n = 0

    def add_points(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        idx = self.n + np.arange(len(p))
        self.points.append(p)
        self.n += len(p)
        return idx

    def add_chain(self, p: np.ndarray, closed: bool, step: float) -> None:
        idx = self.add_points(_polyline(p, closed, step))
        nxt = np.roll(idx, -1) if closed else idx[1:]
        self.segments.append(np.stack([idx[: len(nxt)], nxt], 1))

    def add_fill(self, p: np.ndarray, min_gap: float) -> None:
        """Add filler points at least ``min_gap`` from every point and constraint segment present (a
        point on a segment would keep the segment from ever becoming an edge)."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        pts = np.concatenate(self.points)
        d, _ = cKDTree(pts).query(p)
        if self.segments:
            seg = pts[np.concatenate(self.segments)]  # (S, 2, 2)
            a, ab = seg[:, 0], seg[:, 1] - seg[:, 0]
            t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / (ab**2).sum(-1), 0.0, 1.0)
            d = np.minimum(d, np.linalg.norm(a[None] + t[..., None] * ab[None] - p[:, None], axis=-1).min(1))
        self.add_points(p[d >= min_gap])

    def triangulate(self) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate(self.points)
        # coincident points (shared corners and creases of chains) would be dropped by Qhull: merge them
        rep = np.array([min(nb) for nb in cKDTree(pts).query_ball_point(pts, 1e-6)])
        keep, inv = np.unique(rep, return_inverse=True)
        pts = pts[keep]
        segs = inv[np.concatenate(self.segments)] if self.segments else np.zeros((0, 2), np.int64)
        segs = segs[segs[:, 0] != segs[:, 1]]
        return _conforming_delaunay(pts, segs)


def _square_grid(x0: float, x1: float, y0: float, y1: float, step: float) -> np.ndarray:
    x = np.linspace(x0, x1, int(round((x1 - x0) / step)) + 1)
    y = np.linspace(y0, y1, int(round((y1 - y0) / step)) + 1)
    return np.stack(np.meshgrid(x, y, indexing="ij"), -1).reshape(-1, 2)


# ----------------------------------------------------------------------------------------------------
# Object A
# ----------------------------------------------------------------------------------------------------


def make_object_a(seed: int = DEFAULT_SEEDS["A"]) -> trimesh.Trimesh:
    """Object A (paper Sec. V-A): vertices every 10 units on a 100 x 100 (x, y) grid, z ~ U[0, 10],
    triangulated; closed with vertical walls and a flat base at z = -10 (320 faces)."""
    rng = np.random.default_rng(seed)
    g = np.arange(11) * 10.0
    x, y = np.meshgrid(g, g, indexing="ij")
    z = rng.uniform(0.0, 10.0, size=x.shape)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    return _close_heightfield(v, _grid_faces(11, 11), -10.0, np.array([50.0, 50.0]))


# ----------------------------------------------------------------------------------------------------
# Object B
# ----------------------------------------------------------------------------------------------------

_B_CELL = 20.0  # coarse facet size: a 5 x 5 grid of cells, two facets each
_B_FINE = 2.0  # grid spacing inside a detail patch
_B_COARSE_Z = (3.0, 5.0)  # coarse vertex heights: a smooth, weakly informative surface
_B_RELIEF = 1.5  # detail relief: z offset ~ U[-1.5, 1.5] inside a patch, 0 on its rim


def make_object_b(seed: int = DEFAULT_SEEDS["B"], n_patches: int = 3) -> trimesh.Trimesh:
    """Object B: the same 100 x 100 footprint as A, built hierarchically (paper Sec. V-A).

    Coarse level: a 6 x 6 vertex grid (20-unit cells) with z ~ U[3, 5] gives 50 large, nearly parallel
    planar facets (slopes of a few degrees): touches there pin height and tilt but say little about
    x, y and yaw, which is what makes B "hierarchical" - some regions are far more informative.
    Fine level: ``n_patches`` of the cells (not the central one, no two touching) are replaced by a
    20 x 20 patch on a 2-unit grid whose interior vertices get random relief U[-1.5, 1.5] on top of
    the coarse surface. Coarse facets bordering a patch are re-triangulated as coplanar fans so the
    mesh stays conforming; the facets themselves remain exactly planar. Walls and base at z = -10.
    """
    rng = np.random.default_rng(seed)
    n = 5  # cells per side
    corners = np.arange(n + 1) * _B_CELL
    zc = rng.uniform(_B_COARSE_Z[0], _B_COARSE_Z[1], size=(n + 1, n + 1))

    def coarse_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The coarse piecewise-linear surface (cell diagonal from (x0,y0) to (x1,y1), as _grid_faces)."""
        i = np.clip((x // _B_CELL).astype(int), 0, n - 1)
        j = np.clip((y // _B_CELL).astype(int), 0, n - 1)
        s, t = x / _B_CELL - i, y / _B_CELL - j
        z00, z10, z11, z01 = zc[i, j], zc[i + 1, j], zc[i + 1, j + 1], zc[i, j + 1]
        lower = s >= t  # triangle (00, 10, 11)
        return np.where(
            lower, z00 + s * (z10 - z00) + t * (z11 - z10), z00 + t * (z01 - z00) + s * (z11 - z01)
        )

    # choose the patch cells: not the centre (that is where the automatic prior starts), pairwise apart
    cand = [(i, j) for i in range(n) for j in range(n) if (i, j) != (n // 2, n // 2)]
    patches: list[tuple[int, int]] = []
    for k in rng.permutation(len(cand)):
        c = cand[k]
        if all(max(abs(c[0] - p[0]), abs(c[1] - p[1])) >= 2 for p in patches):
            patches.append(c)
        if len(patches) == n_patches:
            break
    patch_set = set(patches)

    tris: list[np.ndarray] = []
    m = int(round(_B_CELL / _B_FINE))  # fine cells per patch side
    for pi, pj in patches:
        g = np.arange(m + 1) * _B_FINE
        x, y = np.meshgrid(pi * _B_CELL + g, pj * _B_CELL + g, indexing="ij")
        z = coarse_z(x, y)
        relief = rng.uniform(-_B_RELIEF, _B_RELIEF, size=(m - 1, m - 1))
        z[1:-1, 1:-1] += relief
        v = np.stack([x, y, z], -1).reshape(-1, 3)
        tris.append(v[_grid_faces(m + 1, m + 1)])

    steps = np.arange(1, m)[:, None] * _B_FINE  # rim points of a patch, bit-identical to its grid's
    for i in range(n):
        for j in range(n):
            if (i, j) in patch_set:
                continue
            x0, y0 = corners[i], corners[j]
            p00, p10 = np.array([x0, y0]), np.array([x0 + _B_CELL, y0])
            p11, p01 = np.array([x0 + _B_CELL, y0 + _B_CELL]), np.array([x0, y0 + _B_CELL])
            # each coarse facet as CCW corners with, per edge, the neighbour cell across it (if any)
            for poly, nbrs in (
                ((p00, p10, p11), ((i, j - 1), (i + 1, j), None)),
                ((p00, p11, p01), (None, (i, j + 1), (i - 1, j))),
            ):
                ring = []
                for k in range(3):
                    a, b = poly[k], poly[(k + 1) % 3]
                    ring.append(a[None])
                    if nbrs[k] in patch_set:  # T-junctions otherwise: insert the patch's rim points
                        ring.append(a + (b - a) / _B_CELL * steps)  # (b - a) / cell is a unit axis
                ring = np.concatenate(ring)
                if len(ring) == 3:
                    xy = ring
                    f = np.array([[0, 1, 2]])
                else:  # coplanar fan around the facet's centroid, which is strictly inside it
                    xy = np.concatenate([ring, np.mean(poly, axis=0, keepdims=True)])
                    k_ = np.arange(len(ring))
                    f = np.stack([np.full_like(k_, len(ring)), k_, (k_ + 1) % len(ring)], 1)
                v = np.concatenate([xy, coarse_z(xy[:, 0], xy[:, 1])[:, None]], 1)
                tris.append(v[f])
    v, f = _merge_soup(np.concatenate(tris))
    return _close_heightfield(v, f, -10.0, np.array([50.0, 50.0]))


# ----------------------------------------------------------------------------------------------------
# Object C: a stamped sheet-metal part
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _StampedPart:
    """Design of object C: all lengths in the paper's units."""

    plate: tuple[float, float] = (96.0, 80.0)  # flat length (x) before the bend, width (y)
    boss: tuple[float, float, float, float] = (28.0, 68.0, 16.0, 60.0)  # base rectangle x0, x1, y0, y1
    boss_run: float = 6.0  # horizontal run of the boss's sloped walls
    boss_height: float = 8.0
    dimples: tuple[tuple[float, float], ...] = ((14.0, 8.0), (48.0, 38.0), (84.0, 70.0))
    dimple_radius: float = 6.0
    dimple_depth: tuple[float, ...] = (2.0, 2.0, 2.0)
    bend_radius: float = 3.0  # of the mid-surface
    flange: float = 12.0  # straight length of the flange below the bend
    thickness: float = 1.5

    @property
    def length(self) -> float:
        """Developed length of the mid-surface along x: plate + bend arc + flange."""
        return self.plate[0] + self.bend_radius * np.pi / 2 + self.flange

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Mid-surface height over the flat part: boss frustum minus smooth (cosine) dimples."""
        x0, x1, y0, y1 = self.boss
        d = np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))
        z = self.boss_height * np.clip(d / self.boss_run, 0.0, 1.0)
        for (cx, cy), depth in zip(self.dimples, self.dimple_depth, strict=True):
            rho = np.hypot(x - cx, y - cy) / self.dimple_radius
            z = z - depth * 0.5 * (1 + np.cos(np.pi * np.minimum(rho, 1.0)))
        return z

    def mid(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Mid-surface point at developed coordinates (u along x, v = y): plate, 90-degree bend, flange."""
        lp, r = self.plate[0], self.bend_radius
        arc = r * np.pi / 2
        phi = np.clip((u - lp) / r, 0.0, np.pi / 2)
        drop = np.clip(u - lp - arc, 0.0, None)
        flat = u <= lp
        x = np.where(flat, u, lp + r * np.sin(phi))
        z = np.where(flat, self.height(np.minimum(u, lp), v), -r * (1 - np.cos(phi)) - drop)
        return np.stack([x, v, z], -1)


def _stamped_design(seed: int) -> _StampedPart:
    """Seeded variation of the stamping design: dimple positions (+-1.5), depths and boss height."""
    rng = np.random.default_rng(seed)
    base = _StampedPart()
    dimples = tuple(
        (float(cx + rng.uniform(-1.5, 1.5)), float(cy + rng.uniform(-1.5, 1.5))) for cx, cy in base.dimples
    )
    depths = tuple(float(d) for d in rng.uniform(1.5, 2.5, size=len(dimples)))
    return _StampedPart(dimples=dimples, dimple_depth=depths, boss_height=float(rng.uniform(6.0, 9.0)))


def _offset_vectors(mid: trimesh.Trimesh, h: float) -> np.ndarray:
    """Per-vertex displacement ``d`` that moves every adjacent face plane by ``h`` along its normal.

    Least squares over the faces around a vertex, ``min sum_f A_f (d . n_f - h)^2`` (area weights),
    with a tiny pull towards ``h`` times the mean normal where the normals do not pin ``d`` down (a
    smooth region). At a crease or corner of planar faces this is the exact mitred offset, so the
    sheet keeps its thickness across the boss's edges; plain vertex normals would thin it there.
    """
    n, w = mid.face_normals, mid.area_faces
    nn = np.einsum("f,fi,fj->fij", w, n, n)
    a = np.zeros((len(mid.vertices), 3, 3))
    b = np.zeros((len(mid.vertices), 3))
    for k in range(3):  # accumulate each face into its three corners
        np.add.at(a, mid.faces[:, k], nn)
        np.add.at(b, mid.faces[:, k], h * w[:, None] * n)
    mean_n = b / np.linalg.norm(b, axis=1, keepdims=True)
    lam = 1e-6 * np.trace(a, axis1=1, axis2=2)
    a += lam[:, None, None] * np.eye(3)
    b += lam[:, None] * h * mean_n
    return np.linalg.solve(a, b[..., None])[..., 0]


def make_object_c(seed: int = DEFAULT_SEEDS["C"]) -> trimesh.Trimesh:
    """Object C: a stamped sheet-metal part about 100 x 80 units (stand-in for the paper's mesh).

    A plate with an embossed rectangular boss (sloped walls, flat top), three smooth dimples (one on
    the boss top) and a flange bent down 90 degrees along x = 96, as a closed shell of thickness 1.5:
    the mid-surface is triangulated in developed (u, v) coordinates (creases of the boss are
    constraint edges), mapped to 3-D and offset by +-thickness/2 (mitred at creases); the two sides
    are stitched along the rim.
    """
    d = _stamped_design(seed)
    L, W = d.length, d.plate[1]
    lp, r = d.plate[0], d.bend_radius
    u_bend = lp + r * np.linspace(0, np.pi / 2, 5)  # arc stations: rows of points, the bend is smooth
    g = _PSLG()
    rim_u = np.concatenate([[0.0], u_bend, [L]])
    rim = np.concatenate(
        [np.stack([rim_u, np.zeros_like(rim_u)], 1), np.stack([rim_u, np.full_like(rim_u, W)], 1)[::-1]]
    )
    g.add_chain(rim, closed=True, step=5.0)
    x0, x1, y0, y1 = d.boss
    b = d.boss_run
    base = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    top = base + np.array([[b, b], [-b, b], [-b, -b], [b, -b]])
    g.add_chain(base, closed=True, step=2.5)
    g.add_chain(top, closed=True, step=2.5)
    for p, q in zip(base, top, strict=True):
        g.add_chain(np.stack([p, q]), closed=False, step=2.5)
    g.add_points(np.stack(np.meshgrid(u_bend, np.linspace(0, W, 17)[1:-1], indexing="ij"), -1).reshape(-1, 2))
    for cx, cy in d.dimples:  # concentric rings resolve the smooth dimples
        g.add_points([[cx, cy]])
        for frac, k in ((0.3, 7), (0.6, 13), (1.0, 19)):
            a = np.linspace(0, 2 * np.pi, k, endpoint=False)
            g.add_points(
                np.stack(
                    [cx + frac * d.dimple_radius * np.cos(a), cy + frac * d.dimple_radius * np.sin(a)], 1
                )
            )
    g.add_fill(_square_grid(0, L, 0, W, 4.0), min_gap=2.4)
    uv, f = g.triangulate()
    mid = trimesh.Trimesh(d.mid(uv[:, 0], uv[:, 1]), f, process=False)
    h = d.thickness / 2
    offset = _offset_vectors(mid, h)  # CCW in (u, v) => outward is up on the plate, +x on the flange
    nv = len(uv)
    edges = _boundary_edges(f)
    u_, v_ = edges[:, 0], edges[:, 1]
    # sides: (u, v_b, v) and (u, u_b, v_b) face to the right of the rim edge u->v, i.e. outward
    sides = np.concatenate([np.stack([u_, v_ + nv, v_], 1), np.stack([u_, u_ + nv, v_ + nv], 1)])
    vertices = np.concatenate([mid.vertices + offset, mid.vertices - offset])
    faces = np.concatenate([f, f[:, ::-1] + nv, sides])
    return _checked_solid(trimesh.Trimesh(vertices, faces, process=True))


# ----------------------------------------------------------------------------------------------------
# The demo metal part (paper Fig. 1)
# ----------------------------------------------------------------------------------------------------

_DEMO_BLOCK = (160.0, 120.0, 30.0)  # mm
_DEMO_HOLE_DIAMETER = 6.0
_DEMO_HOLE_DEPTH = 10.0
_DEMO_HOLE_SEGMENTS = 24
_DEMO_HOLES = ((20, 20), (80, 14), (140, 20), (146, 60), (140, 100), (80, 106), (20, 100), (14, 60))
# raised convex caps at the centre: (centre xy, [(azimuth deg, slope deg, foot distance mm)], flat top mm)
_DEMO_CAPS: tuple[tuple[tuple[float, float], tuple[tuple[float, float, float], ...], float], ...] = (
    # an irregular five-sided truncated pyramid, 7 mm high: no symmetry, so even the +-180 deg yaw prior
    # of the human-guided mode has a single answer
    ((70.0, 60.0), ((10, 30, 19), (80, 40, 17), (150, 26, 20), (220, 35, 18), (295, 44, 16)), 7.0),
    # a roof-shaped wedge east of it, ridge along y, flanks and ends of different slopes
    ((103.0, 62.0), ((0, 35, 7), (180, 50, 5), (90, 45, 15), (270, 30, 14)), 20.0),
)


def _cap_planes(centre: tuple[float, float], planes: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """Rows (gx, gy, c): the sloped plane z = c - gx x - gy y above the block top, one per face."""
    az = np.radians([p[0] for p in planes])
    s = np.tan(np.radians([p[1] for p in planes]))
    d = np.array([p[2] for p in planes], dtype=float)
    u = np.stack([np.cos(az), np.sin(az)], 1)
    # z = s (d - (p - c).u)  =>  gradient s u, constant s (d + c.u)
    return np.concatenate([s[:, None] * u, (s * (d + u @ np.asarray(centre)))[:, None]], 1)


def _demo_relief(xy: np.ndarray) -> np.ndarray:
    """Height of the central plane arrangement above the block top: max(0, max_k min_i plane_ki)."""
    z = np.zeros(len(xy))
    for centre, planes, top in _DEMO_CAPS:
        pl = _cap_planes(centre, planes)
        cap = np.minimum((pl[:, 2][None] - xy @ pl[:, :2].T).min(axis=1), top)
        z = np.maximum(z, cap)
    return z


def _cap_faces(
    centre: tuple[float, float], planes: tuple[tuple[float, float, float], ...], top: float
) -> list:
    """Faces of one cap polytope {0 <= z <= plane_i, z <= top}: list of (normal, (k, 3) polygon)."""
    pl = _cap_planes(centre, planes)
    # halfspaces A x + b <= 0: sloped planes, flat top, block top
    hs = np.concatenate(
        [
            np.stack([pl[:, 0], pl[:, 1], np.ones(len(pl)), -pl[:, 2]], 1),
            [[0.0, 0.0, 1.0, -top], [0.0, 0.0, -1.0, 0.0]],
        ]
    )
    verts = HalfspaceIntersection(hs, np.array([centre[0], centre[1], 0.5])).intersections
    verts = np.unique(np.round(verts, 9), axis=0)
    faces = []
    for row in hs:
        on = np.abs(verts @ row[:3] + row[3]) < 1e-7
        if on.sum() < 3:
            continue  # this plane does not reach the cap's surface
        p = verts[on]
        ang = np.arctan2(*(p[:, :2] - p[:, :2].mean(0)).T[::-1])
        normal = row[:3] / np.linalg.norm(row[:3])
        faces.append((normal, p[np.argsort(ang)]))
    return faces


def make_demo_part(seed: int = DEFAULT_SEEDS["demo"]) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """The demo metal object of the paper's experiments (Fig. 1, Sec. V-B), in millimetres.

    A 160 x 120 x 30 mm block (top face at z = 30) carrying at its centre an arrangement of inclined
    planes used for registration -- an irregular truncated five-sided pyramid and a roof-shaped wedge
    with flanks of different slopes, about 60 x 40 mm together -- and eight blind validation holes
    (6 mm diameter, 10 mm deep, flat floor) around it. ``seed`` is accepted for a uniform interface;
    the part is a fixed design and does not depend on it.

    Returns the mesh and the feature dict ``{"units": "mm", "holes": [...], "registration_region":
    {...}}``; hole positions are the centres of the hole mouths on the top surface, object coordinates.
    """
    del seed  # a machined part: one design
    sx, sy, sz = _DEMO_BLOCK
    r = _DEMO_HOLE_DIAMETER / 2
    g = _PSLG()
    g.add_chain(np.array([[0, 0], [sx, 0], [sx, sy], [0, sy]]), closed=True, step=10.0)
    holes = np.array(_DEMO_HOLES, dtype=float)
    a = np.linspace(0, 2 * np.pi, _DEMO_HOLE_SEGMENTS, endpoint=False)
    for c in holes:
        g.add_chain(c + r * np.stack([np.cos(a), np.sin(a)], 1), closed=True, step=10.0)
        g.add_points(c[None])  # keeps the mouth triangulation non-degenerate; its fan is cut away
        b = np.linspace(0, 2 * np.pi, 16, endpoint=False) + np.pi / 16
        g.add_points(c + 2 * r * np.stack([np.cos(b), np.sin(b)], 1))  # a buffer ring grades the triangles
    plane_info, footprints = [], []
    for ci, (centre, planes, top) in enumerate(_DEMO_CAPS):
        k = 0
        for normal, poly in _cap_faces(centre, planes, top):
            g.add_chain(poly[:, :2], closed=True, step=4.0)  # every crease becomes an edge
            if normal[2] < 0:  # the cap's footprint on the block top
                footprints.append(poly[:, :2])
            else:
                k += 1
                plane_info.append(
                    {
                        "name": f"{'PW'[ci]}{k}",
                        "normal": [round(float(t), 6) + 0.0 for t in normal],  # + 0.0: no -0.0
                        "point": [round(float(t), 4) for t in poly.mean(0) + [0, 0, sz]],
                    }
                )
    g.add_fill(_square_grid(0, sx, 0, sy, 8.0), min_gap=4.0)
    xy, f = g.triangulate()
    # cut the hole mouths out of the top face
    cen = xy[f].mean(axis=1)
    inside = (np.linalg.norm(cen[:, None] - holes[None], axis=2) < r).any(axis=1)
    f = f[~inside]
    v = np.concatenate([xy, (sz + _demo_relief(xy))[:, None]], 1)
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    mesh = _close_heightfield(
        v, f, 0.0, np.array([sx / 2, sy / 2]), [(c, r, sz - _DEMO_HOLE_DEPTH) for c in holes]
    )
    foot = np.concatenate(footprints)
    features: dict[str, Any] = {
        "name": "demo",
        "units": "mm",
        "block_size": list(_DEMO_BLOCK),
        "holes": [
            {
                "name": f"H{k + 1}",
                "position": [float(c[0]), float(c[1]), sz],
                "axis": [0.0, 0.0, -1.0],
                "diameter": _DEMO_HOLE_DIAMETER,
                "depth": _DEMO_HOLE_DEPTH,
            }
            for k, c in enumerate(holes)
        ],
        "registration_region": {
            "description": "inclined planes at the block centre: truncated 5-sided pyramid (P*), wedge (W*)",
            "bbox_min": [round(float(t), 3) for t in (*foot.min(0), sz)],
            "bbox_max": [round(float(t), 3) for t in (*foot.max(0), sz + float(_demo_relief(xy).max()))],
            "planes": plane_info,
        },
    }
    return mesh, features


# ----------------------------------------------------------------------------------------------------
# Probe accessibility
# ----------------------------------------------------------------------------------------------------


def _covered_from_above(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """For each point, whether a vertical ray going up from it hits the mesh.

    A vertical ray meets a triangle iff the point's xy is inside the triangle's xy projection and the
    triangle's height there is above the point: 2-D barycentric coordinates, no ray library needed.
    Candidate (point, triangle) pairs come from a uniform xy grid of triangle bounding boxes, so the
    cost grows with the mesh size, not its square. Vertical (edge-on) triangles cannot stop a
    vertical ray and are skipped.
    """
    tri = mesh.triangles
    a = tri[:, 0]
    e1, e2 = tri[:, 1] - a, tri[:, 2] - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.abs(det) > 1e-12 * mesh.scale**2
    a, e1, e2, det, tri = a[keep], e1[keep], e2[keep], det[keep], tri[keep]
    if len(a) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    # bin the triangles' xy bounding boxes into a g x g grid (CSR: cell -> triangles)
    g = int(np.clip(np.sqrt(len(a)), 1, 512))
    origin = mesh.bounds[0, :2]
    cell = np.maximum(np.ptp(mesh.bounds[:, :2], axis=0), 1e-12) / g
    i0 = np.clip(((tri[:, :, :2].min(1) - origin) // cell).astype(np.int64), 0, g - 1)
    i1 = np.clip(((tri[:, :, :2].max(1) - origin) // cell).astype(np.int64), 0, g - 1)
    ny = i1[:, 1] - i0[:, 1] + 1
    count = (i1[:, 0] - i0[:, 0] + 1) * ny
    owner = np.repeat(np.arange(len(a)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cell_id = (i0[owner, 0] + k // ny[owner]) * g + i0[owner, 1] + k % ny[owner]
    order = np.argsort(cell_id, kind="stable")
    by_cell = owner[order]
    indptr = np.searchsorted(cell_id[order], np.arange(g * g + 1))
    # candidate pairs: each point with the triangles binned in its cell
    pc = np.clip(((points[:, :2] - origin) // cell).astype(np.int64), 0, g - 1)
    pcell = pc[:, 0] * g + pc[:, 1]
    n_cand = indptr[pcell + 1] - indptr[pcell]
    ip = np.repeat(np.arange(len(points)), n_cand)
    it = by_cell[
        np.repeat(indptr[pcell], n_cand)
        + np.arange(n_cand.sum())
        - np.repeat(np.cumsum(n_cand) - n_cand, n_cand)
    ]
    w = points[ip, :2] - a[it, :2]
    bu = (w[:, 0] * e2[it, 1] - w[:, 1] * e2[it, 0]) / det[it]
    bv = (e1[it, 0] * w[:, 1] - e1[it, 1] * w[:, 0]) / det[it]
    tol = 1e-9
    inside = (bu >= -tol) & (bv >= -tol) & (bu + bv <= 1 + tol)
    above = a[it, 2] + bu * e1[it, 2] + bv * e2[it, 2] > points[ip, 2] + 1e-7 * mesh.scale
    out = np.zeros(len(points), dtype=bool)
    out[ip[inside & above]] = True
    return out


def accessible_faces(
    mesh: trimesh.Trimesh, mode: str, min_up: float = 0.2, max_down: float = -0.3
) -> np.ndarray:
    """Boolean mask of the faces a probe can touch.

    ``mode="automatic"``: the probe descends along -z (paper Sec. IV-A), so a face is touchable if it
    faces up (normal z > ``min_up``) and nothing lies above its centre. ``mode="human"``: the operator
    can approach from any side except from below, so every face except those facing down (normal
    z < ``max_down``, e.g. the base) is touchable.
    """
    nz = mesh.face_normals[:, 2]
    if mode == "human":
        return nz >= max_down
    if mode != "automatic":
        raise ValueError(f"mode must be 'automatic' or 'human', got {mode!r}")
    up = nz > min_up
    mask = np.zeros(len(mesh.faces), dtype=bool)
    mask[up] = ~_covered_from_above(mesh, mesh.triangles_center[up])
    return mask


# ----------------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectSpec:
    """One known object: how to build it, and where the automatic-mode prior is centred."""

    name: str
    description: str
    units: str
    builder: Callable[[int], trimesh.Trimesh]
    default_seed: int
    prior_centre: tuple[float, float]  # x, y of the object centre: the +-15 automatic prior square's centre
    probe_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # automatic mode: descend along -z
    # Human-guided touches reach faces whose normal z is at least this. The paper's A and B are height
    # fields (no walls, no base), so their touchable surface is the top: 0.2 there; real parts: -0.3.
    human_min_normal_z: float = -0.3

    def accessible(self, mesh: trimesh.Trimesh, mode: str) -> np.ndarray:
        if mode == "human":
            return accessible_faces(mesh, "human", max_down=self.human_min_normal_z)
        return accessible_faces(mesh, "automatic")

    def make(self, seed: int | None = None) -> trimesh.Trimesh:
        return self.builder(self.default_seed if seed is None else seed)


OBJECTS: dict[str, ObjectSpec] = {
    "A": ObjectSpec(
        "A",
        "random height field on a 10-unit grid, 100 x 100, z in [0, 10], base at -10",
        "units",
        make_object_a,
        DEFAULT_SEEDS["A"],
        (50.0, 50.0),
        human_min_normal_z=0.2,
    ),
    "B": ObjectSpec(
        "B",
        "hierarchical: 20-unit planar facets with 3 random fine-relief patches, base at -10",
        "units",
        make_object_b,
        DEFAULT_SEEDS["B"],
        (50.0, 50.0),
        human_min_normal_z=0.2,
    ),
    "C": ObjectSpec(
        "C",
        "stamped sheet-metal part: plate, sloped boss, 3 dimples, bent flange; 1.5 thick",
        "units",
        make_object_c,
        DEFAULT_SEEDS["C"],
        (50.0, 40.0),
    ),
    "demo": ObjectSpec(
        "demo",
        "metal block 160 x 120 x 30 mm, inclined planes at the centre, 8 validation holes",
        "mm",
        lambda seed: make_demo_part(seed)[0],
        DEFAULT_SEEDS["demo"],
        (80.0, 60.0),
    ),
}


def make_object(name: str, seed: int | None = None) -> trimesh.Trimesh:
    """Build a registered object by name (``A``, ``B``, ``C``, ``demo``), with its default seed if None."""
    return OBJECTS[name].make(seed)
