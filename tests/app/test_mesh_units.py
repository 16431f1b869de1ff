"""Mesh units: converted to mm at load; an implausible size for the stated unit is refused, for an unstated
unit it is a warning naming the unit that fits."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from touchreg.app.meshes import MeshLoadError, load_mesh


@pytest.fixture()
def part_files(tmp_path):
    """A 110 x 60 x 20 mm part exported three ways (STL carries no unit)."""
    box = trimesh.creation.box(extents=(110.0, 60.0, 20.0))
    paths = {}
    for unit, per_mm in (("mm", 1.0), ("m", 1e-3), ("in", 1 / 25.4)):
        m = box.copy()
        m.apply_scale(per_mm)
        paths[unit] = tmp_path / f"part_{unit}.stl"
        m.export(paths[unit])
    return paths


@pytest.mark.parametrize("unit", ["mm", "m", "in"])
def test_each_export_loads_to_the_same_millimetres(part_files, unit) -> None:
    mesh = load_mesh(part_files[unit], units=unit)
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), [110.0, 60.0, 20.0], rtol=1e-6)
    assert mesh.metadata["units"] == unit and not mesh.metadata["warnings"]
    assert mesh.metadata["scale_to_mm"] == {"mm": 1.0, "m": 1000.0, "in": 25.4}[unit]


def test_a_metre_export_read_as_mm_is_refused_with_the_unit_that_fits(part_files) -> None:
    with pytest.raises(MeshLoadError, match=r"0\.11 mm across .*units='m' \(110 mm\)"):
        load_mesh(part_files["m"], units="mm")
    with pytest.raises(MeshLoadError, match=r"110 m across \(110000 mm\).*units='mm' \(110 mm\)"):
        load_mesh(part_files["mm"], units="m")


def test_an_unstated_unit_keeps_the_numbers_and_warns(part_files) -> None:
    mesh = load_mesh(part_files["m"])
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0).max(), 0.11, rtol=1e-6)  # not scaled
    assert mesh.metadata["units"] == "mm (assumed)"
    assert any("units='m' (110 mm)" in w for w in mesh.metadata["warnings"])
    assert not load_mesh(part_files["mm"]).metadata["warnings"]


def test_shipped_objects_are_plausible_in_mm_and_bad_units_are_refused() -> None:
    for name in ("A", "B", "C", "demo"):
        assert not load_mesh(name, units="mm").metadata["warnings"]
    with pytest.raises(MeshLoadError, match="unknown units 'furlong'"):
        load_mesh("A", units="furlong")
