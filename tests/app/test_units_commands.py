"""``--units`` on every command that loads a mesh: the same part exported in mm and in m gives the same results
in mm (the model's unit) when each file is given its unit; a file read with an implausible unit is refused."""

from __future__ import annotations

import argparse
import json
import re

import numpy as np
import pytest
from touchreg.app import meshes, replay
from touchreg.app.catalogue import get_model
from touchreg.app.experiments import bench, demo, simulate, table
from touchreg.app.session import Session, SessionSettings
from touchreg.app.web import server

TINY = ["--particles", "100", "--particle-floor", "100", "--max-contacts", "4", "--seed", "3", "--workers", "1",
        "--quiet"]


def _write_obj(path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """OBJ with every digit (STL and trimesh's PLY store float32: 1e-6 relative differences between exports)."""
    with open(path, "w") as f:
        f.writelines(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in vertices)
        f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


@pytest.fixture(scope="module")
def part(tmp_path_factory):
    """Object A (100 x 100 x 20 mm) as two files: in mm and in m."""
    d = tmp_path_factory.mktemp("units")
    a = meshes.load_mesh("A")
    v, f = np.asarray(a.vertices), np.asarray(a.faces)
    _write_obj(d / "a_mm.obj", v, f)
    _write_obj(d / "a_m.obj", v * 1e-3, f)
    return {"mm": str(d / "a_mm.obj"), "m": str(d / "a_m.obj")}


def _parse(module, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="touchreg")
    module.add_parser(p.add_subparsers(dest="command"))
    return p.parse_args(argv)


def _same_trials(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x["n_contacts"] == y["n_contacts"] and x["measurements_to_truth"] == y["measurements_to_truth"]
        np.testing.assert_allclose(x["errors_translation"], y["errors_translation"], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(x["errors_rotation_deg"], y["errors_rotation_deg"], rtol=1e-6, atol=1e-9)


def test_the_model_is_in_mm_whatever_the_file_unit(part):
    mm, m = get_model(part["mm"], units="mm"), get_model(part["m"], units="m")
    np.testing.assert_allclose(m.vertices, mm.vertices, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.vertices, get_model("A").vertices, rtol=1e-12, atol=1e-12)


def test_simulate_and_table_give_the_same_trials_for_either_export(part, tmp_path, capsys):
    runs = {}
    for unit, path in part.items():
        out = tmp_path / f"sim_{unit}.json"
        args = _parse(simulate, ["simulate", "--object", path, "--units", unit, "--trials", "1", "--json", str(out),
                                 *TINY])
        assert args.func(args) == 0
        runs[unit] = json.loads(out.read_text())["trials"]
    _same_trials(runs["mm"], runs["m"])
    tables = {}
    for unit, path in part.items():
        out = tmp_path / f"table_{unit}"
        args = _parse(table, ["table", "--objects", path, "--units", unit, "--modes", "auto", "--methods", "random",
                              "--trials", "1", "--stop", "truth", "--out", str(out), *TINY])
        assert args.func(args) == 0
        tables[unit] = json.loads((out / "table1_trials.json").read_text())
    assert tables["m"]["meta"]["units"] == "m"
    _same_trials(tables["mm"]["trials"], tables["m"]["trials"])
    # the metre file read as mm is refused with the unit that fits, before anything runs
    args = _parse(simulate, ["simulate", "--object", part["m"], "--units", "mm", "--trials", "1", *TINY])
    assert args.func(args) == 2
    assert "units='m' (100 mm)" in capsys.readouterr().err
    args = _parse(table, ["table", "--objects", part["m"], "--units", "mm", "--modes", "auto", "--trials", "1",
                          "--out", str(tmp_path / "refused"), *TINY])
    assert args.func(args) == 2 and not (tmp_path / "refused").exists()


def test_demo_prints_the_same_registration_for_either_export(part, capsys):
    printed, codes = {}, {}
    for unit, path in part.items():
        args = _parse(demo, ["demo", "--object", path, "--units", unit, "--mode", "auto", "--max-contacts", "3"])
        codes[unit] = args.func(args)
        out = capsys.readouterr().out.replace(path, "PART")
        # without the timings (the ms column of each contact row, the total seconds)
        printed[unit] = [re.sub(r"\s+\d+$", "", re.sub(r" \(\d+\.\d s\)", "", line)) for line in out.splitlines()]
        assert any("true error" in line for line in printed[unit])
    assert codes["mm"] == codes["m"] and printed["mm"] == printed["m"]


def test_bench_options_load_the_model_in_mm(part):
    args = _parse(bench, ["bench", "--objects", part["m"], "--units", "m", "--touches", "1"])
    opts = bench.options_from_args(args)
    assert isinstance(opts, bench.BenchOptions) and opts.units == "m"
    assert "units='m'" in bench.options_from_args(
        _parse(bench, ["bench", "--objects", part["m"], "--units", "mm"]))


def _contacts(model, n: int = 4) -> np.ndarray:
    """Ball-centre contacts on the part's top (robot = object frame), the same numbers for both sessions."""
    rng = np.random.default_rng(0)
    pts, _ = model.sample_surface(n, rng, face_mask=model.face_normals[:, 2] > 0.9)
    return pts


def test_serve_session_and_replay_keep_the_unit(part, tmp_path):
    views = {}
    for unit, path in part.items():
        args = _parse(server, ["serve", "--object", path, "--units", unit, "--mode", "human", "--particles", "100",
                               "--seed", "1", "--probe-radius", "0", "--log", str(tmp_path / f"{unit}.jsonl")])
        sess = server._session(args, "random")
        assert sess.settings.units == unit
        np.testing.assert_allclose(sess.model.vertices, get_model("A").vertices, rtol=1e-12, atol=1e-12)
        c = _contacts(sess.model)
        sess.start(c[0], c[0])
        for p in c[1:]:
            sess.add_contact(p)
        views[unit] = sess.view
        sess.close()
    a, b = views["mm"].derived.estimate, views["m"].derived.estimate
    np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-9)
    np.testing.assert_allclose(a.translation, b.translation, atol=1e-6)
    # resume and replay read the unit from the log
    again = Session.resume(tmp_path / "m.jsonl")
    assert again.settings.units == "m"
    np.testing.assert_allclose(again.derived.estimate.translation, b.translation, atol=1e-9)
    again.close()
    res = replay.replay(tmp_path / "m.jsonl")
    assert res.settings.units == "m" and res.steps[-1].d_translation < 1e-9
    # --units on replay overrides the log's: the mm log replayed as if its file had been read as mm again
    assert replay.main(["replay", str(tmp_path / "mm.jsonl"), "--units", "mm"]) == 0
    assert replay.main(["replay", str(tmp_path / "mm.jsonl"), "--units", "m"]) == 2  # 100 m: refused, one line
    with pytest.raises(ValueError, match="units must be one of"):
        SessionSettings(units="furlong")


def test_objects_reads_the_shipped_meshes_in_the_given_unit(capsys):
    args = _parse(meshes, ["objects", "--units", "mm"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "demo" in out and "implausible" not in out and "outside" not in out
    args = _parse(meshes, ["objects", "--units", "m"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert out.count("m across") == 4 and "units='mm'" in out  # every shipped part refused as metres, with the fix
