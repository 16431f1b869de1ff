"""``--approach normal|vertical`` through ``touchreg table`` and ``touchreg simulate``: it reaches the trials, is
stored in the run file, and a resumed run keeps it."""

from __future__ import annotations

import argparse
import json

from touchreg.app.cli import main as cli_main
from touchreg.app.experiments import table
from touchreg.app.experiments.simulate import Experiment, _task_key

AUTO = ["table", "--trials", "2", "--objects", "A", "--modes", "auto", "--methods", "random",
        "--particles", "100", "--particle-floor", "100", "--max-contacts", "4", "--workers", "1", "--seed", "4",
        "--quiet", "--stop", "truth"]


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="touchreg")
    table.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(argv)
    return args.func(args)


def _trials(out) -> list[dict]:
    timing = {"seconds", "update_ms_mean", "select_ms_mean"}
    return [{k: v for k, v in t.items() if k not in timing}
            for t in json.loads((out / "table1_trials.json").read_text())["trials"]]


def test_the_approach_reaches_the_trials_is_stored_and_resumed(tmp_path, capsys):
    vertical, normal, default = tmp_path / "v", tmp_path / "n", tmp_path / "d"
    assert _run([*AUTO, "--approach", "vertical", "--out", str(vertical)]) == 0
    assert _run([*AUTO, "--out", str(default)]) == 0
    assert _run([*AUTO, "--approach", "normal", "--out", str(normal)]) == 0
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
    assert _run(["table", "--resume", str(normal), "--approach", "vertical"]) == 2
    assert "--approach vertical (the run has normal)" in capsys.readouterr().err
    journal = normal / table.JOURNAL
    journal.write_bytes(journal.read_bytes().splitlines(keepends=True)[0])
    assert _run(["table", "--resume", str(normal), "--quiet", "--workers", "1"]) == 0
    assert "1 of 2 trials done" in capsys.readouterr().err
    assert _trials(normal) == want


def test_a_run_file_from_before_the_approach_resumes_vertical(tmp_path, capsys):
    out = tmp_path / "old"
    assert _run([*AUTO, "--out", str(out)]) == 0
    want = _trials(out)
    run = json.loads((out / table.RUN_FILE).read_text())
    del run["settings"]["approach"]
    (out / table.RUN_FILE).write_text(json.dumps(run))
    journal = out / table.JOURNAL
    journal.write_bytes(journal.read_bytes().splitlines(keepends=True)[0])
    assert _run(["table", "--resume", str(out), "--quiet", "--workers", "1"]) == 0
    assert _trials(out) == want


def test_the_cluster_task_of_a_trial_depends_on_its_approach():
    keys = {_task_key(Experiment("A", "auto", "random", approach=a), 7, "f") for a in ("vertical", "normal")}
    assert len(keys) == 2


def test_the_normal_approach_with_the_cell_is_refused(tmp_path, capsys):
    assert cli_main(["simulate", "--object", "A", "--mode", "auto", "--approach", "normal", "--hardware", "sim",
                     "--trials", "1", "--workers", "1", "--quiet"]) == 2
    assert "--approach normal runs with the Gaussian contacts only" in capsys.readouterr().err
    assert _run([*AUTO, "--approach", "normal", "--hardware", "sim", "--out", str(tmp_path / "c")]) == 2
    assert "--approach normal runs with the Gaussian contacts only" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()  # refused before anything was written


def test_simulate_carries_the_approach(tmp_path):
    out = tmp_path / "s.json"
    assert cli_main(["simulate", "--object", "A", "--mode", "auto", "--approach", "normal", "--trials", "1",
                     "--particles", "100", "--particle-floor", "100", "--max-contacts", "4", "--stop", "truth",
                     "--workers", "1", "--quiet", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["meta"]["approach"] == "normal" and data["trials"][0]["n_contacts"] == 4
