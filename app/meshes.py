"""Loading object meshes (shipped or user-supplied) and (re)generating the shipped ones.

``load_mesh`` accepts an object name (``A``, ``B``, ``C``, ``demo``; case-insensitive) resolved to
``static/<name>.stl``, or a path to an STL/OBJ/PLY/GLB/OFF file. Any problem with the input raises
``MeshLoadError`` with a one-line message that names the file. A mesh that loads but is not
watertight is still valid (the estimator only needs the surface); such conditions are listed in
``mesh.metadata["warnings"]``.

Units.  STL (and most exports) do not say their unit; touchreg works in mm.  ``units="mm" | "cm" | "m" |
"in"`` converts to mm at load; a mesh whose largest bounding-box side is then outside 5 mm .. 5 m is
refused with a message naming the units under which it would be plausible (a part exported in metres,
0.11 across, would otherwise give registrations that all fail).  ``units=None`` (the default, for meshes
whose unit nobody stated) keeps the numbers as they are (mm assumed) and only adds that hint to
``metadata["warnings"]``.  ``metadata["units"]`` and ``metadata["scale_to_mm"]`` record what was done.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import touchreg.static
import trimesh
from touchreg.core import objects

STATIC_DIR = Path(touchreg.static.__file__).resolve().parent
SUPPORTED_SUFFIXES = (".stl", ".obj", ".ply", ".glb", ".off")
_NAMES = {name.lower(): name for name in objects.OBJECTS}  # "a" -> "A", "demo" -> "demo"
FEATURES_FILE = "demo_features.json"
MESH_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}  # mm per unit
PLAUSIBLE_SIZE_MM = (5.0, 5000.0)  # largest bounding-box side of a part that can be probed


class MeshLoadError(ValueError):
    """A mesh (or feature) file could not be used. The message is one line and names the file."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = str(path)
        self.problem = " ".join(str(problem).split())  # one line, whatever the underlying error said
        super().__init__(f"{self.path}: {self.problem}")


def resolve_mesh_path(spec: str | Path, static_dir: Path = STATIC_DIR) -> Path:
    """An object name (case-insensitive) -> ``static_dir/<name>.stl``; anything else is a path."""
    name = _NAMES.get(str(spec).strip().lower())
    return static_dir / f"{name}.stl" if name is not None else Path(spec).expanduser()


def load_mesh(spec: str | Path, units: str | None = None) -> trimesh.Trimesh:
    """Load a triangle mesh by object name or path, validated, in mm; see the module docstring."""
    if units is not None and str(units).strip().lower() not in MESH_UNITS:
        raise MeshLoadError(spec, f"unknown units {units!r}; use one of {', '.join(MESH_UNITS)}")
    path = resolve_mesh_path(spec)
    if not path.exists():
        raise MeshLoadError(path, "no such file")
    if path.is_dir():
        raise MeshLoadError(path, "is a directory, not a mesh file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshLoadError(
            path,
            f"unsupported format {suffix or '(no extension)'!r}; use one of {', '.join(SUPPORTED_SUFFIXES)}",
        )
    if path.stat().st_size == 0:
        raise MeshLoadError(path, "empty file")
    try:
        loaded = trimesh.load(path, file_type=suffix[1:], process=False)
    except Exception as exc:  # trimesh raises many types for malformed input
        raise MeshLoadError(
            path, f"not a readable {suffix[1:].upper()} mesh ({type(exc).__name__}: {exc})"
        ) from exc
    return _in_mm(path, _validated(path, _as_trimesh(path, loaded)), units)


def _in_mm(path: Path, mesh: trimesh.Trimesh, units: str | None) -> trimesh.Trimesh:
    """Scale to mm and check that the size is plausible for a part (see the module docstring)."""
    unit = None if units is None else str(units).strip().lower()
    size = float(np.ptp(mesh.vertices, axis=0).max())  # in the file's own numbers
    lo, hi = PLAUSIBLE_SIZE_MM
    plausible = [f"units='{u}' ({size * k:g} mm)" for u, k in MESH_UNITS.items() if lo <= size * k <= hi]
    hint = f"if it is {' or '.join(plausible)}, load it so" if plausible else "no unit makes it plausible"
    factor = MESH_UNITS[unit or "mm"]
    if not lo <= size * factor <= hi:
        what = (f"{size:g} {unit} across ({size * factor:g} mm)" if unit else
                f"{size:g} across: as mm that is implausible for a part")
        if unit is not None:
            raise MeshLoadError(path, f"{what}, outside {lo:g} mm .. {hi / 1000:g} m; {hint}")
        mesh.metadata["warnings"].append(f"{what} ({lo:g} mm .. {hi / 1000:g} m expected); {hint}")
    if factor != 1.0:
        mesh.apply_scale(factor)
    mesh.metadata["units"] = unit or "mm (assumed)"
    mesh.metadata["scale_to_mm"] = factor
    return mesh


def _as_trimesh(path: Path, loaded: Any) -> trimesh.Trimesh:
    """A single Trimesh from what trimesh.load returned; scenes are flattened with their transforms."""
    fmt = path.suffix[1:].upper()
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:  # what trimesh returns for unparseable STL/OBJ text or bytes
            raise MeshLoadError(path, f"no triangles found: not a valid {fmt} file, or an empty mesh")
        geoms = loaded.dump()  # every instance, with its scene-graph transform applied
        parts = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not parts:
            kinds = sorted({type(g).__name__ for g in geoms})
            raise MeshLoadError(path, f"scene contains no triangles (only {', '.join(kinds) or 'nothing'})")
        return parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshLoadError(path, f"contains no triangles (a {type(loaded).__name__})")
    return loaded


def _validated(path: Path, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if len(mesh.faces) == 0:
        raise MeshLoadError(path, "contains no triangles")
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshLoadError(path, "face indices out of range")
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True  # (a mask, not np.unique: linear time on million-face meshes)
    if not np.isfinite(v[used]).all():
        raise MeshLoadError(path, "NaN or infinite vertex coordinates")
    area = mesh.area_faces
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise MeshLoadError(path, "zero surface area (all faces degenerate)")
    warnings: list[str] = []
    nondegenerate = area > 1e-12 * max(1.0, float(np.ptp(v[used], axis=0).max())) ** 2
    if not nondegenerate.all():
        warnings.append(f"removed {int((~nondegenerate).sum())} degenerate faces")
    out = trimesh.Trimesh(v, f[nondegenerate], process=True)  # merges duplicate vertices
    out.remove_unreferenced_vertices()
    if not out.is_watertight:
        warnings.append("mesh is not watertight (open boundary or non-manifold edges)")
    elif out.volume < 0:
        out.invert()  # inward-facing solid: make normals point out
        warnings.append("normals pointed inward; inverted")
    out.metadata["source"] = str(path)
    out.metadata["warnings"] = warnings
    return out


def load_features(spec: str | Path = "demo", static_dir: Path = STATIC_DIR) -> dict[str, Any]:
    """The feature file of an object: ``demo`` -> ``static/demo_features.json``, or a JSON path."""
    path = static_dir / FEATURES_FILE if str(spec).strip().lower() == "demo" else Path(spec).expanduser()
    if not path.is_file():
        raise MeshLoadError(path, "no such feature file" if not path.exists() else "not a file")
    try:
        features = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MeshLoadError(path, f"not a readable feature file ({exc})") from exc
    if not isinstance(features, dict) or not isinstance(features.get("holes"), list):
        raise MeshLoadError(path, "feature file has no 'holes' list")
    return features


def _describe(name: str, mesh: trimesh.Trimesh, seed: int) -> str:
    spec = objects.OBJECTS[name]
    lo, hi = mesh.bounds
    size = hi - lo
    return (
        f"| {name} | {spec.description} | {spec.units} | {size[0]:.1f} x {size[1]:.1f} x {size[2]:.2f} | "
        f"[{lo[0]:.2f}, {lo[1]:.2f}, {lo[2]:.2f}] .. [{hi[0]:.2f}, {hi[1]:.2f}, {hi[2]:.2f}] | "
        f"{len(mesh.faces)} | {mesh.is_watertight} | {seed} | "
        f"({spec.prior_centre[0]:g}, {spec.prior_centre[1]:g}) |"
    )


def write_static(directory: Path | str = STATIC_DIR) -> dict[str, Path]:
    """(Re)generate the shipped assets from ``core.objects`` with the default seeds: ``A.stl``,
    ``B.stl``, ``C.stl``, ``demo.stl`` (binary STL), ``demo_features.json`` and ``OBJECTS.md``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    rows = []
    for name, spec in objects.OBJECTS.items():
        if name == "demo":
            mesh, features = objects.make_demo_part(spec.default_seed)
            written["demo_features"] = out / FEATURES_FILE
            written["demo_features"].write_text(json.dumps(features, indent=2) + "\n")
        else:
            mesh = spec.make()
        written[name] = out / f"{name}.stl"
        mesh.export(written[name], file_type="stl")
        rows.append(_describe(name, mesh, spec.default_seed))
    written["OBJECTS.md"] = out / "OBJECTS.md"
    written["OBJECTS.md"].write_text(
        "# Shipped object meshes\n\n"
        "Generated by `touchreg objects --write DIR` (app/meshes.py `write_static`) from core/objects.py;\n"
        "do not edit by hand. Binary STL; the demo part is in millimetres, A, B, C in the paper's units.\n"
        "The prior centre is the (x, y) about which the automatic mode's +-15 initial square is placed\n"
        "(probe descending along -z).\n\n"
        "| name | description | units | size (x y z) | bounds | faces | watertight | seed | prior centre |\n"
        "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
        "- A: paper Sec. V-A: vertices every 10 units on a 100 x 100 grid, z ~ U[0, 10], base at z = -10.\n"
        "- B: hierarchical: 50 nearly parallel 20-unit facets (z ~ U[3, 5]); 3 patches (20 x 20, 2-unit grid,\n"
        "  relief +-1.5) carry the detail, so a few regions are far more informative than the rest.\n"
        "- C: stand-in for the paper's stamped part: 96 x 80 plate, rectangular boss with sloped walls,\n"
        "  3 dimples (one on the boss), a flange bent 90 degrees down; closed shell 1.5 thick.\n"
        "- demo: the real metal object (paper Fig. 1): 160 x 120 x 30 mm block; an irregular truncated\n"
        "  pyramid and a wedge at the centre for registration; 8 validation holes (6 mm, 10 deep)\n"
        f"  listed in {FEATURES_FILE}.\n"
    )
    return written


def render_png(
    path: Path | str,
    meshes: dict[str, trimesh.Trimesh] | None = None,
    elev: float = 35.0,
    azim: float = -60.0,
) -> Path:
    """A quick look at the objects: one 3-D matplotlib panel each, faces shaded by a fixed light.

    Faces turned away from the camera are culled, which avoids most of matplotlib's painter's-order
    artefacts (it has no depth buffer)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    meshes = meshes or {name: load_mesh(name) for name in objects.OBJECTS}
    cols = min(2, len(meshes))
    rows = -(-len(meshes) // cols)
    fig = plt.figure(figsize=(7 * cols, 5.5 * rows))
    light = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
    e, a = np.radians(elev), np.radians(azim)
    to_camera = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    for k, (name, mesh) in enumerate(meshes.items()):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        lo, hi = mesh.bounds
        # equal axis scales (box aspect = data ranges); undersides (a sheet's back) would show through
        front = (mesh.face_normals @ to_camera > 0) & (mesh.face_normals[:, 2] > -0.5)
        shade = 0.35 + 0.65 * np.clip(mesh.face_normals[front] @ light, 0, 1)
        colours = plt.cm.copper(0.25 + 0.7 * shade)
        ax.add_collection3d(
            Poly3DCollection(mesh.triangles[front], facecolors=colours, edgecolor=(0, 0, 0, 0.12), lw=0.2)
        )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.view_init(elev=elev, azim=azim)
        units = objects.OBJECTS[name].units if name in objects.OBJECTS else ""
        ax.set_title(f"{name}: {len(mesh.faces)} faces, {' x '.join(f'{s:.0f}' for s in hi - lo)} {units}")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _cmd_objects(args: argparse.Namespace) -> int:
    directory = Path(args.write) if args.write else STATIC_DIR
    if args.write:
        write_static(directory)
        print(f"wrote {', '.join(objects.OBJECTS)} to {directory}")
    meshes = {}
    print(f"{'name':6} {'faces':>6}  {'watertight':10}  bounds")
    for name in objects.OBJECTS:
        try:
            mesh = load_mesh(directory / f"{name}.stl", units=args.units)
        except MeshLoadError as exc:
            print(f"{name:6} {'-':>6}  {'-':10}  {exc} (run: touchreg objects --write DIR)")
            continue
        meshes[name] = mesh
        lo, hi = mesh.bounds
        print(
            f"{name:6} {len(mesh.faces):6d}  {mesh.is_watertight!s:10}  "
            f"[{lo[0]:.2f}, {lo[1]:.2f}, {lo[2]:.2f}] .. [{hi[0]:.2f}, {hi[1]:.2f}, {hi[2]:.2f}]"
        )
    if args.png and meshes:
        print(f"rendered {render_png(args.png, meshes)}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``touchreg objects [--write DIR] [--png FILE]``."""
    p = subparsers.add_parser("objects", help="list the known object meshes; optionally (re)generate them")
    p.add_argument("--write", metavar="DIR", help="generate A, B, C, demo (+ features, OBJECTS.md) into DIR")
    p.add_argument("--png", metavar="FILE", help="also render the listed objects to a PNG")
    p.add_argument("--units", choices=tuple(MESH_UNITS), default=None,
                   help="read the meshes in DIR as this unit (converted to mm; an implausible size is refused)")
    p.set_defaults(func=_cmd_objects)
    return p
