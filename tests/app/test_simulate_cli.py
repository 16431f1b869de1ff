"""``touchreg simulate`` and ``touchreg demo`` end to end through the command line."""

from __future__ import annotations

import json

import pytest
from touchreg.app.cli import main

SUMMARY_KEYS = {
    "trials", "success_rate", "declared_rate", "false_convergence_rate", "mean_measurements",
    "se_measurements", "mean_measurements_declared", "median_translation_error", "median_rotation_error_deg",
}


def test_simulate_writes_trials_and_summary(tmp_path, capsys):
    out = tmp_path / "run.json"
    rc = main(["simulate", "--object", "A", "--mode", "human", "--trials", "2", "--seed", "3", "--workers", "1",
               "--stop", "truth", "--max-contacts", "30", "--quiet", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(data["summary"])
    assert len(data["trials"]) == 2
    for t in data["trials"]:
        assert t["success"] and 2 <= t["measurements_to_truth"] <= 30
        assert len(t["errors_translation"]) == t["n_contacts"]
    s = data["summary"]
    assert s["success_rate"] == 1.0
    assert s["mean_measurements"] == pytest.approx(sum(t["measurements_to_truth"] for t in data["trials"]) / 2)
    assert "contacts to truth" in capsys.readouterr().out


def test_failed_trials_count_as_the_cap(tmp_path):
    out = tmp_path / "cap.json"
    # Two contacts cannot pin six degrees of freedom: every trial fails and counts as the cap.
    assert main(["simulate", "--object", "A", "--trials", "2", "--max-contacts", "2", "--workers", "1",
                 "--quiet", "--json", str(out)]) == 0
    s = json.loads(out.read_text())["summary"]
    assert s["success_rate"] == 0.0 and s["mean_measurements"] == 2.0 and s["declared_rate"] == 0.0


@pytest.mark.parametrize("bad", ["missing.stl", "empty"])
def test_bad_mesh_gives_one_clear_line(tmp_path, capsys, bad):
    path = tmp_path / bad
    if bad == "empty":
        path = tmp_path / "empty.stl"
        path.write_bytes(b"")
    assert main(["simulate", "--object", str(path), "--trials", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and path.name in err[0]
    assert "Traceback" not in err[0]


def test_unknown_method_is_rejected(capsys):
    assert main(["simulate", "--object", "A", "--method", "telepathy", "--trials", "1"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_demo_registers_and_prints_the_holes(capsys):
    rc = main(["demo", "--seed", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "converged after" in out and "T_robot_object" in out
    assert out.count("off by") == 8  # the eight validation holes
