"""``--approach normal|vertical`` through ``touchreg table`` and ``touchreg simulate``: it reaches the trials, is
stored in the run file, and a resumed run keeps it."""

from __future__ import annotations

import json

import numpy as np
from touchreg.app.catalogue import APPROACH_STANDOFF, get_model, get_scenario, make_selector
from touchreg.app.cli import main as cli_main
from touchreg.app.experiments import table
from touchreg.app.experiments.simulate import Experiment, _task_key, trial_seeds

AUTO = ["table", "--trials", "2", "--objects", "A", "--modes", "auto", "--methods", "random",
        "--particles", "100", "--particle-floor", "100", "--max-contacts", "4", "--workers", "1", "--seed", "4",
        "--quiet", "--stop", "truth"]


def _trials(out) -> list[dict]:
    timing = {"seconds", "update_ms_mean", "select_ms_mean"}
    return [{k: v for k, v in t.items() if k not in timing}
            for t in json.loads((out / "table1_trials.json").read_text())["trials"]]


def test_the_approach_reaches_the_trials_is_stored_and_resumed(tmp_path, capsys):
    vertical, normal, default = tmp_path / "v", tmp_path / "n", tmp_path / "d"
    assert cli_main([*AUTO, "--approach", "vertical", "--out", str(vertical)]) == 0
    assert cli_main([*AUTO, "--out", str(default)]) == 0
    assert cli_main([*AUTO, "--approach", "normal", "--out", str(normal)]) == 0
    assert _trials(default) == _trials(vertical)  # vertical is the default: the paper's set-up
    stored = json.loads((normal / table.RUN_FILE).read_text())["settings"]
    assert stored["approach"] == "normal"
    assert json.loads((normal / "table1_trials.json").read_text())["meta"]["approach"] == "normal"
    assert "--approach normal" in (normal / "table1.md").read_text()
    v, n = _trials(vertical), _trials(normal)
    # the same hidden poses and first contact, other touches from the second contact on
    assert [t["errors_translation"][0] for t in v] == [t["errors_translation"][0] for t in n]
    assert all(a["errors_translation"][1:] != b["errors_translation"][1:] for a, b in zip(v, n, strict=True))
    want = _trials(normal)
    # resume: another approach is refused; a lost trial runs again with the stored approach, the same record
    capsys.readouterr()
    assert cli_main(["table", "--resume", str(normal), "--approach", "vertical"]) == 2
    assert "--approach vertical (the run has normal)" in capsys.readouterr().err
    journal = normal / table.JOURNAL
    journal.write_bytes(journal.read_bytes().splitlines(keepends=True)[0])
    assert cli_main(["table", "--resume", str(normal), "--quiet", "--workers", "1"]) == 0
    assert "1 of 2 trials done" in capsys.readouterr().err
    assert _trials(normal) == want


def test_a_run_file_from_before_the_approach_resumes_vertical(tmp_path, capsys):
    out = tmp_path / "old"
    assert cli_main([*AUTO, "--out", str(out)]) == 0
    want = _trials(out)
    run = json.loads((out / table.RUN_FILE).read_text())
    del run["settings"]["approach"]
    (out / table.RUN_FILE).write_text(json.dumps(run))
    journal = out / table.JOURNAL
    journal.write_bytes(journal.read_bytes().splitlines(keepends=True)[0])
    assert cli_main(["table", "--resume", str(out), "--quiet", "--workers", "1"]) == 0
    assert _trials(out) == want


def test_the_cluster_task_of_a_trial_depends_on_its_approach():
    keys = {_task_key(Experiment("A", "auto", "random", approach=a), 7, "f") for a in ("vertical", "normal")}
    assert len(keys) == 2


def test_the_cell_makes_the_normal_approaches_as_planned():
    """``--hardware sim --approach normal-wide``: each automatic touch through the simulated arm, F/T sensor and
    detector is a guarded move from the planned start along the planned direction (not a descent), and its
    contact, compensated along that direction, lies on the part's surface as a descent's does."""
    from touchreg.app.experiments.cell import CellTrial
    from touchreg.core.filter import FilterConfig, ParticleSchedule
    from touchreg.core.simulation import TrialSettings, run_trial

    model = get_model("demo")
    scenario = get_scenario("demo", model, "auto", "normal-wide", APPROACH_STANDOFF * model.scale)  # as run_one
    settings = TrialSettings(max_contacts=5, stop="cap",
                             config=FilterConfig(schedule=ParticleSchedule(initial=400, floor=400)))
    seed = trial_seeds(3, 1)[0]
    cell = CellTrial("sim", seed)
    try:
        rec = run_trial(model, scenario, make_selector("weight-targeted"), settings, seed, world_factory=cell.draw)
    finally:
        cell.close()
    extra = cell.extra()
    d = np.asarray(extra["contact_direction"])
    # (a move planned under a wrong particle can pass the part: a miss, as in the app; never a fault)
    assert rec["n_contacts"] == 5 and len(d) == 5 and set(extra["guarded_failures"]) <= {"no_contact"}, extra
    np.testing.assert_allclose(d[0], [0.0, 0.0, -1.0])  # the first contact: the descent above the first touch
    assert np.all(np.abs(np.linalg.norm(d, axis=1) - 1.0) < 1e-9)
    assert (d[1:, 2] > -0.99).sum() >= 2, d  # approaches along normals, not descents
    assert np.all(np.asarray(extra["contact_depth_raw"]) < 0)  # the tip past the surface, along the approach
    assert np.all(np.abs(extra["contact_depth"]) < 0.05), extra["contact_depth"]


def test_simulate_carries_the_approach(tmp_path):
    out = tmp_path / "s.json"
    assert cli_main(["simulate", "--object", "A", "--mode", "auto", "--approach", "normal", "--trials", "1",
                     "--particles", "100", "--particle-floor", "100", "--max-contacts", "4", "--stop", "truth",
                     "--workers", "1", "--quiet", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["meta"]["approach"] == "normal" and data["trials"][0]["n_contacts"] == 4
