"""The catalogue: one meaning for every object and method name across the commands."""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.app import catalogue
from touchreg.app.meshes import MeshLoadError
from touchreg.core import selection
from touchreg.core.simulation import RandomSelector


def test_methods_are_random_and_every_entropy_method():
    assert catalogue.METHODS == ("random", *selection.METHODS)
    assert selection.DEFAULT_METHOD in catalogue.METHODS


@pytest.mark.parametrize("method", catalogue.METHODS)
def test_every_method_builds_its_selector(method):
    sel = catalogue.make_selector(method)
    assert sel.name == method
    if method == "random":
        assert isinstance(sel, RandomSelector)


def test_selector_options_override_the_preset():
    sel = catalogue.make_selector("kde", {"M": 4, "C": 2})
    assert (sel.M, sel.C, sel.estimator) == (4, 2, "kde")
    with pytest.raises(ValueError, match="unknown selection method"):
        catalogue.make_selector("telepathy")


def test_models_and_scenarios_are_built_once_per_name(tmp_path):
    a = catalogue.get_model("A")
    assert catalogue.get_model("A") is a
    assert catalogue.get_model("A", 1.0) is not a and catalogue.get_model("A", 1.0).probe_radius == 1.0
    sc = catalogue.get_scenario("a", a, "auto")  # names are case-insensitive
    assert catalogue.get_scenario("a", a, "auto") is sc
    assert catalogue.object_name("a") == "A" and catalogue.object_name(str(tmp_path / "x.stl")) is None
    assert sc.mode == "auto" and sc.auto_faces.shape == (a.n_faces,) and sc.auto_faces.any()
    np.testing.assert_allclose(sc.center_xy, catalogue.objects.OBJECTS["A"].prior_centre)
    with pytest.raises(MeshLoadError):
        catalogue.get_model(str(tmp_path / "missing.stl"))
