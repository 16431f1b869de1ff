"""Tests of mesh loading (names, user files, every bad-input case) and of the shipped assets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from touchreg.app import meshes
from touchreg.app.meshes import MeshLoadError, load_features, load_mesh, write_static
from touchreg.core import objects


def assert_same_triangles(a: trimesh.Trimesh, b: trimesh.Trimesh, atol: float = 2e-4) -> None:
    """Same set of triangles, winding included, independent of vertex and face order: every triangle
    of each mesh has one in the other within ``atol`` (per coordinate, compared as 9-vectors over the
    three cyclic rotations of its corners)."""
    assert len(a.faces) == len(b.faces)
    for p, q in ((a, b), (b, a)):
        tq = np.asarray(q.triangles, dtype=float)
        rotations = np.concatenate([np.roll(tq, k, axis=1) for k in range(3)]).reshape(-1, 9)
        d, _ = cKDTree(rotations).query(np.asarray(p.triangles, dtype=float).reshape(-1, 9), p=np.inf)
        assert d.max() <= atol, d.max()


@pytest.fixture(scope="module")
def object_a() -> trimesh.Trimesh:
    return objects.make_object_a()


# ------------------------------------------------------------------ bad inputs


def _write(path: Path, data: bytes | str) -> Path:
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


BAD_CASES = {
    "missing": (lambda d: d / "nope.stl", "no such file"),
    "directory": (lambda d: (d / "adir.stl").mkdir() or d / "adir.stl", "directory"),
    "empty": (lambda d: _write(d / "empty.stl", b""), "empty file"),
    "unsupported": (lambda d: _write(d / "mesh.txt", "v 0 0 0\n"), "unsupported format"),
    "garbage_stl": (lambda d: _write(d / "junk.stl", bytes(range(256)) * 3), "no triangles found"),
    "stl_no_triangles": (lambda d: _write(d / "zero.stl", b"\0" * 80 + b"\0\0\0\0"), "no triangles"),
    "ascii_stl_empty": (lambda d: _write(d / "solid.stl", "solid x\nendsolid x\n"), "no triangles"),
    "text_obj": (lambda d: _write(d / "words.obj", "hello\nthis is not a mesh\n"), "no triangles"),
    "points_obj": (lambda d: _write(d / "verts.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), "no triangles"),
    "garbage_ply": (lambda d: _write(d / "junk.ply", b"\x00\x01garbage" * 20), "not a readable PLY"),
    "garbage_glb": (lambda d: _write(d / "junk.glb", b"glTF\x07" + b"\xff" * 60), "not a readable GLB"),
    "garbage_off": (lambda d: _write(d / "junk.off", "OFF\nnonsense here\n"), "not a readable OFF"),
    "nan_obj": (lambda d: _write(d / "nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), "NaN"),
    "inf_obj": (lambda d: _write(d / "inf.obj", "v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), "infinite"),
    "degenerate_obj": (
        lambda d: _write(d / "flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"),
        "zero surface",
    ),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_raises_one_line_error_naming_the_file(case: str, tmp_path: Path) -> None:
    make, problem = BAD_CASES[case]
    path = make(tmp_path)
    with pytest.raises(MeshLoadError) as info:
        load_mesh(str(path))
    msg = str(info.value)
    assert path.name in msg and problem.lower() in msg.lower(), msg
    assert "\n" not in msg
    assert isinstance(info.value, ValueError)


def test_nan_stl_and_point_cloud_ply_and_pathonly_glb(tmp_path: Path) -> None:
    box = trimesh.creation.box()
    v = box.vertices.copy()
    v[3] = np.nan
    trimesh.Trimesh(v, box.faces, process=False).export(tmp_path / "nan.stl")
    trimesh.PointCloud(np.random.default_rng(0).random((20, 3))).export(tmp_path / "cloud.ply")
    scene = trimesh.Scene(trimesh.load_path(np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])))
    scene.export(tmp_path / "path.glb")
    for name, problem in (("nan.stl", "NaN"), ("cloud.ply", "no triangles"), ("path.glb", "no triangles")):
        with pytest.raises(MeshLoadError, match=problem) as info:
            load_mesh(tmp_path / name)
        assert name in str(info.value)


# ------------------------------------------------------------------ good inputs


@pytest.mark.parametrize("spec", ["A", "a", " b ", "C", "demo", "DEMO"])
def test_names_resolve_to_the_shipped_stl(spec: str) -> None:
    name = {"a": "A", "b": "B", "c": "C", "demo": "demo"}[spec.strip().lower()]
    assert meshes.resolve_mesh_path(spec) == meshes.STATIC_DIR / f"{name}.stl"
    mesh = load_mesh(spec)
    assert mesh.is_watertight and mesh.metadata["warnings"] == []
    assert len(mesh.faces) == len(objects.OBJECTS[name].make().faces)


def test_shipped_static_files_equal_a_fresh_generation(tmp_path: Path) -> None:
    written = write_static(tmp_path)
    assert set(written) == {"A", "B", "C", "demo", "demo_features", "OBJECTS.md"}
    for name in objects.OBJECTS:
        fresh, shipped = load_mesh(tmp_path / f"{name}.stl"), load_mesh(name)
        assert len(fresh.faces) == len(shipped.faces)
        assert_same_triangles(shipped, fresh)
        # and the STL is the generator's mesh, to float32 precision
        direct = objects.OBJECTS[name].make()
        assert_same_triangles(shipped, direct)
    assert load_features() == json.loads((tmp_path / "demo_features.json").read_text())
    assert load_features() == objects.make_demo_part()[1]
    assert (meshes.STATIC_DIR / "OBJECTS.md").read_text() == (tmp_path / "OBJECTS.md").read_text()


def test_non_watertight_obj_loads_with_a_warning(tmp_path: Path) -> None:
    # an open box: five faces of a cube
    box = trimesh.creation.box()
    keep = box.face_normals[:, 2] < 0.5
    path = tmp_path / "open.obj"
    trimesh.Trimesh(box.vertices, box.faces[keep]).export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 10 and not mesh.is_watertight
    assert any("watertight" in w for w in mesh.metadata["warnings"])


def test_some_degenerate_faces_are_dropped_with_a_warning(tmp_path: Path) -> None:
    path = _write(tmp_path / "mixed.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\n")
    mesh = load_mesh(path)
    assert len(mesh.faces) == 1 and mesh.area == pytest.approx(0.5)
    assert any("degenerate" in w for w in mesh.metadata["warnings"])


@pytest.mark.parametrize("suffix", [".glb", ".ply", ".off", ".obj", ".stl"])
def test_round_trip_formats(suffix: str, tmp_path: Path, object_a: trimesh.Trimesh) -> None:
    path = tmp_path / f"a{suffix}"
    object_a.export(path)
    mesh = load_mesh(path)
    assert mesh.is_watertight
    assert_same_triangles(mesh, object_a)
    assert mesh.volume == pytest.approx(object_a.volume, rel=1e-6)


def test_glb_scene_with_several_geometries_is_concatenated_with_transforms(tmp_path: Path) -> None:
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box([1, 1, 1]), node_name="a", geom_name="cube")
    # the same geometry instanced twice more, moved and turned by the scene graph
    shift = trimesh.transformations.translation_matrix([10, 0, 0])
    turn = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    scene.add_geometry(trimesh.creation.box([1, 2, 1]), node_name="b", geom_name="slab", transform=shift)
    scene.add_geometry(trimesh.creation.box([1, 2, 1]), node_name="c", geom_name="slab2", transform=turn)
    path = tmp_path / "scene.glb"
    scene.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 36
    # x from -1: only if the turned slab was rotated; x to 10.5: only if the other was shifted
    np.testing.assert_allclose(mesh.bounds, [[-1, -1, -0.5], [10.5, 1, 0.5]], atol=1e-6)
    assert mesh.volume == pytest.approx(1 + 2 + 2)


# ------------------------------------------------------------------ features and CLI


def test_load_features_demo_and_errors(tmp_path: Path) -> None:
    feat = load_features("demo")
    assert feat["units"] == "mm" and len(feat["holes"]) == 8
    bad = _write(tmp_path / "broken.json", "{not json")
    with pytest.raises(MeshLoadError, match="broken.json"):
        load_features(bad)
    with pytest.raises(MeshLoadError, match="holes"):
        load_features(_write(tmp_path / "noholes.json", '{"units": "mm"}'))
    with pytest.raises(MeshLoadError, match="missing.json"):
        load_features(tmp_path / "missing.json")


def test_objects_subcommand_lists_and_writes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    parser = argparse.ArgumentParser()
    meshes.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["objects"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    for name in objects.OBJECTS:
        assert f"\n{name} " in out
    assert "320" in out and "True" in out
    args = parser.parse_args(["objects", "--write", str(tmp_path / "out")])
    assert args.func(args) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        ["A.stl", "B.stl", "C.stl", "demo.stl", "demo_features.json", "OBJECTS.md"]
    )
    assert "demo" in capsys.readouterr().out
