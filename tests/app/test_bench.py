"""``touchreg bench`` on one small case: the JSON it writes, the kernel check, the error exits.

No timing thresholds: timings depend on the machine and its load; only that they are positive and finite.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.app.cli import main
from touchreg.app.experiments import bench
from touchreg.core.filter import FilterConfig, ParticleSchedule
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import initialize
from touchreg.core.selection import make_selector
from touchreg.core.simulation import draw_world


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def doc(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    rc = main(["bench", "--objects", "A", "--methods", "kde", "--touches", "3", "--particles", "400",
               "--scale-particles", "400", "--scale-faces", "1000", "--trimesh-points", "300", "--json", str(out)])
    assert rc == 0
    return json.loads(out.read_text())


def test_json_has_the_required_figures(doc):
    assert _positive(doc["objects"]["A"]["total_ms_p50"])
    assert _positive(doc["kernel_vs_trimesh_ratio"])
    m = doc["machine"]
    assert m["cpu_count"] >= 1 and m["numba_threads"] == 1 and m["platform"]
    assert doc["date"][:2] == "20"
    s = doc["settings"]
    assert (s["particles"], s["M"], s["C"], s["K"], s["touches"]) == (400, 10, 5, 40, 3)
    (row,) = doc["rows"]
    assert (row["object"], row["mode"], row["method"], row["J"], row["touches"]) == ("A", "auto", "kde", 400, 3)
    for key in ("update_ms_p50", "update_ms_p90", "select_ms_p50", "select_ms_p90", "total_ms_p50",
                "total_ms_p90", "kernel_ms_p50", "overhead_ratio", "query_ms_p50"):
        assert _positive(row[key]), key
    assert row["update_ms_p50"] <= row["update_ms_p90"] and row["total_ms_p50"] <= row["total_ms_p90"]
    # x the selection's IEKF passes, + rays in the auto mode
    assert row["passes"] == 1 and row["kernel_ms_p50"] >= row["passes"] * row["query_ms_p50"]
    # hypothetical rows: K = 40 particles per hit draw, at most M * C = 50 draws
    assert row["rows_p50"] % 40 == 0 and 0 < row["rows_p50"] <= 50 * 40
    assert doc["objects"]["A"]["modes"]["auto"]["kde"]["total_ms_p50"] == row["total_ms_p50"]


def test_kernel_agrees_with_trimesh(doc):
    k = doc["kernel"]["A"]
    assert k["points"] > 0 and k["trimesh_points"] == min(300, k["points"])
    assert _positive(k["kernel_queries_per_s"]) and _positive(k["trimesh_queries_per_s"])
    assert k["ratio"] == pytest.approx(k["kernel_queries_per_s"] / k["trimesh_queries_per_s"])
    assert k["max_abs_distance_diff"] < 1e-9 * get_model("A").scale


def test_scaling_rows(doc):
    (j,) = doc["scaling"]["particles"]
    assert j["J"] == 400 and _positive(j["total_ms_p50"])
    (f,) = doc["scaling"]["faces"]
    assert f["target_faces"] == 1000 and f["faces"] == 1040
    assert _positive(f["total_ms_p50"]) and _positive(f["kernel_queries_per_s"])


def test_resampled_a_is_a_on_a_finer_grid():
    mesh = bench.resampled_a(10000)
    assert len(mesh.faces) == 10640 and mesh.is_watertight
    a, fine = get_model("A"), MeshModel(mesh)
    # The same surface both ways: every vertex of each solid lies on the other one.
    assert np.max(np.abs(a.query(np.asarray(mesh.vertices)).distance)) < 1e-9 * a.scale
    assert np.max(np.abs(fine.query(a.vertices).distance)) < 1e-9 * a.scale
    assert np.allclose(mesh.bounds, a.bounds)


def test_hypothetical_rows_match_the_selection():
    """The rows are p0_k + R_k u for the K particles of Y and every hit draw, in that layout."""
    model = get_model("A")
    sc = get_scenario("A", model, "auto")
    rng = np.random.default_rng(5)
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(schedule=ParticleSchedule(initial=200, floor=200)), rng,
                      first_approach=world.first_approach)
    res = make_selector("kde").select_with_scores(filt, sc, rng)
    rows = bench.hypothetical_rows(filt, sc, res).reshape(-1, res.K, 3)
    assert len(rows) == int(res.hit.sum())
    m, c = np.argwhere(res.hit)[0]  # first hit draw, checked row by row against its own ray
    o, d = bench._rays(filt, res)
    hit = model.raycast(o[m * res.hit.shape[1] + c][None], d[m * res.hit.shape[1] + c][None])
    u = np.array([*res.candidates[m].xy_offset, model.scale - hit.t[0]])
    ps = filt.particles
    for i, k in enumerate(res.subset[:5]):
        assert np.allclose(rows[0, i], ps.anchor[k] + ps.rotation[k] @ u)


@pytest.mark.parametrize("args, text", [
    (["--objects", "A,Z"], "unknown object 'Z'"),
    (["--methods", "telepathy"], "unknown method 'telepathy'"),
    (["--modes", "sideways"], "unknown mode 'sideways'"),
])
def test_bad_arguments_give_one_line_and_exit_2(capsys, args, text):
    assert main(["bench", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0] and "Traceback" not in err[0]
