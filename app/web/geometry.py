"""Geometry for drawing (pure numpy, no server): rotations for viser, the suggestion patch, feature edges,
residual colours, and whether a surface point is hidden from a camera (the pointer layer)."""

from __future__ import annotations

import numpy as np
import trimesh
import viser.transforms as vtf


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """wxyz quaternion(s) of rotation matrices (...,3,3), as viser's ``wxyz`` takes them."""
    return vtf.SO3.from_matrix(np.asarray(R, float)).wxyz


def wxyz_z_to(d: np.ndarray) -> np.ndarray:
    """(N,4) wxyz quaternions rotating +Z onto the directions ``d`` (N,3): ``Exp(theta * axis)`` with
    ``axis = z x d / |z x d|`` and ``theta`` the angle between them; for ``d = -z`` any horizontal axis."""
    d = np.asarray(d, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    cross = np.stack([-d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)  # z x d
    s = np.linalg.norm(cross, axis=1)
    theta = np.arctan2(s, d[:, 2])
    axis = np.where(s[:, None] > 1e-12, cross / np.maximum(s, 1e-300)[:, None], [1.0, 0.0, 0.0])
    return vtf.SO3.exp(theta[:, None] * axis).wxyz


def surface_patch(model, point, normal, radius: float, lift: float, rings: int = 7, sectors: int = 32):
    """A disc of ``radius`` about ``point`` draped on the surface: a polar grid in the tangent plane cast
    onto the mesh along ``-normal``, lifted by ``lift`` to avoid z-fighting. Returns (vertices relative
    to ``point``, faces); grid points whose ray misses the part are dropped with their triangles."""
    p, n = np.asarray(point, float), np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    rho = np.linspace(0.0, radius, rings + 1)[1:]
    phi = np.linspace(0.0, 2 * np.pi, sectors, endpoint=False)
    grid = (rho[:, None, None] * (np.cos(phi)[None, :, None] * a + np.sin(phi)[None, :, None] * b)).reshape(-1, 3)
    local = np.vstack([np.zeros(3), grid])
    origins = p + local + radius * n
    hits = model.raycast(origins, np.broadcast_to(-n, origins.shape), max_distance=3.0 * radius)
    verts = np.where(hits.hit[:, None], hits.points + lift * n - p, np.nan)
    if not hits.hit[0]:
        verts[0] = lift * n
    faces = []
    ring = lambda r, s: 1 + r * sectors + (s % sectors)  # noqa: E731
    for s in range(sectors):
        faces.append((0, ring(0, s), ring(0, s + 1)))
    for r in range(rings - 1):
        for s in range(sectors):
            faces.append((ring(r, s), ring(r + 1, s), ring(r + 1, s + 1)))
            faces.append((ring(r, s), ring(r + 1, s + 1), ring(r, s + 1)))
    faces = np.asarray(faces)
    ok = np.all(np.isfinite(verts[faces]).all(axis=2), axis=1)
    faces = faces[ok]
    used = np.unique(faces)
    remap = np.full(len(verts), -1)
    remap[used] = np.arange(len(used))
    return verts[used], remap[faces]


def feature_edges(model, angle_deg: float = 20.0) -> np.ndarray:
    """(E,2,3) mesh edges where the surface bends by more than ``angle_deg`` (the part's outline and the
    facets' borders: they make the shape readable in a flat-shaded view), plus open boundary edges."""
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(angle_deg)]
    edges = mesh.edges_sorted
    boundary = edges[trimesh.grouping.group_rows(edges, require_count=1)]
    return model.vertices[np.vstack([sharp, boundary.reshape(-1, 2)])]


def residual_colors(normalized: np.ndarray) -> np.ndarray:
    """Green (|r| = 0) -> yellow (2 sigma) -> red (>= 4 sigma: an outlier)."""
    x = np.clip(np.abs(np.asarray(normalized, float)) / 4.0, 0.0, 1.0)[:, None]
    green, yellow, red = np.array([40, 180, 80.0]), np.array([240, 200, 40.0]), np.array([220, 40, 40.0])
    lo = green + (yellow - green) * np.clip(2 * x, 0, 1)
    return np.where(x < 0.5, lo, yellow + (red - yellow) * np.clip(2 * x - 1, 0, 1)).astype(np.uint8)


def hidden_from(model, eye, point, normal, margin: float) -> bool:
    """Whether the surface ``point`` (outward ``normal``) cannot be seen from the camera at ``eye``: it faces
    away, or the part is in the way (a ray from the eye hits the surface more than ``margin`` before it)."""
    eye, p = np.asarray(eye, float), np.asarray(point, float)
    to_eye = eye - p
    dist = float(np.linalg.norm(to_eye))
    if dist <= margin or float(np.dot(normal, to_eye)) <= 0.0:
        return True
    hit = model.raycast(eye[None], (-to_eye / dist)[None], max_distance=dist)
    return bool(hit.hit[0] and np.linalg.norm(hit.points[0] - eye) < dist - margin)


def pointer_segment(eye, look_at, centre, radius: float, point) -> np.ndarray:
    """(2,3) an arrow from outside the part's silhouette toward a hidden ``point``: it starts at the rim of
    the part's bounding sphere (``centre``, ``radius``) on the side where ``point`` lies as seen from
    ``eye`` (straight up on the screen when it lies right behind the centre), 1.5 radii out, and ends at
    the rim, aimed at ``point``."""
    eye, c, p = (np.asarray(a, float) for a in (eye, centre, point))
    view = np.asarray(look_at, float) - eye
    view /= np.linalg.norm(view)
    side = (p - c) - np.dot(p - c, view) * view  # the point's offset from the centre across the view
    if np.linalg.norm(side) < 1e-6 * radius:
        side = np.array([0.0, 0.0, 1.0]) - view[2] * view
        if np.linalg.norm(side) < 1e-6:
            side = np.array([1.0, 0.0, 0.0]) - view[0] * view
    side /= np.linalg.norm(side)
    start = c + 1.5 * radius * side
    aim = (p - start) / np.linalg.norm(p - start)
    return np.array([start, start + 0.5 * radius * aim])
