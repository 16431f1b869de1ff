"""``touchreg table`` and ``touchreg figure fig6`` on a tiny run (few particles, few contacts)."""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
from matplotlib.image import imread
from touchreg.app.experiments import figures, table


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="touchreg")
    sub = p.add_subparsers(dest="command")
    table.add_parser(sub)
    figures.add_parser(sub)
    return p


def test_table_then_fig6(tmp_path, capsys):
    out = tmp_path / "t"
    args = _parser().parse_args([
        "table", "--trials", "2", "--objects", "A", "--modes", "auto,human", "--methods", "random,kde",
        "--particles", "100", "--particle-floor", "100", "--max-contacts", "5", "--workers", "1",
        "--seed", "3", "--out", str(out), "--quiet", "--stop", "truth",
    ])
    assert args.func(args) == 0
    rows = json.loads((out / "table1.json").read_text())
    assert [(r["object"], r["mode"], r["method"]) for r in rows] == [
        ("A", "auto", "random"), ("A", "auto", "kde"), ("A", "human", "random"), ("A", "human", "kde")]
    for r in rows:
        assert r["trials"] == 2 and 1 <= r["mean_measurements"] <= 5 and r["seconds"] > 0
        assert {"success_rate", "false_convergence_rate", "mean_measurements_declared"} <= set(r)
    assert rows[0]["paper_mean"] == 11.5 and rows[1]["paper_mean"] == 8.9
    data = json.loads((out / "table1_trials.json").read_text())
    trials = data["trials"]
    assert len(trials) == 8 and {t["seed"] for t in trials} == set(data["meta"]["seeds"])
    # paired: every cell saw the same seeds, hence the same hidden pose and first contact error
    for mode in ("auto", "human"):
        by = {m: [t for t in trials if t["mode"] == mode and t["method"] == m] for m in ("random", "kde")}
        assert [t["seed"] for t in by["random"]] == [t["seed"] for t in by["kde"]]
        assert [t["errors_translation"][0] for t in by["random"]] == [t["errors_translation"][0] for t in by["kde"]]
    with (out / "table1.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 4
    md = (out / "table1.md").read_text()
    assert "[11.5 ± 0.3]" in md and "[8.9 ± 0.2]" in md and "Kernel Gauss." in md

    args = _parser().parse_args(["figure", "fig6", "--out", str(tmp_path / "f"), "--from", str(out)])
    assert args.func(args) == 0
    printed = capsys.readouterr().out.split()
    assert printed[-2:] == [str(tmp_path / "f" / "fig6_auto.png"), str(tmp_path / "f" / "fig6_human.png")]
    img = imread(printed[-1])
    assert img.shape[0] > 300 and img.std() > 0.05


def test_error_curves_carry_the_last_error_forward():
    trials = [
        {"errors_translation": [3.0, 1.0], "errors_rotation_deg": [5.0, 0.5]},
        {"errors_translation": [2.0, 1.5, 0.5, 0.2], "errors_rotation_deg": [4.0, 2.0, 1.0, 0.1]},
    ]
    et, er, running = figures.error_curves(trials)
    assert np.array_equal(et, [[3.0, 1.0, 1.0, 1.0], [2.0, 1.5, 0.5, 0.2]])
    assert np.array_equal(er[0], [5.0, 0.5, 0.5, 0.5]) and list(running) == [2, 2, 1, 1]


def test_unknown_method_is_an_error(tmp_path, capsys):
    args = _parser().parse_args(["table", "--methods", "random,nope", "--out", str(tmp_path)])
    assert args.func(args) == 2
    assert "nope" in capsys.readouterr().err


RESUMABLE = ["table", "--trials", "3", "--objects", "A", "--modes", "human", "--methods", "random",
             "--particles", "100", "--particle-floor", "100", "--max-contacts", "5", "--workers", "1", "--seed", "4",
             "--quiet", "--stop", "truth"]


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return args.func(args)


def _outputs(out) -> tuple[list, list]:
    """table1.json rows and the trials, without timings."""
    timing = {"seconds", "update_ms_mean", "select_ms_mean", "mean_seconds_per_trial", "mean_select_ms"}
    rows = [{k: v for k, v in r.items() if k not in timing} for r in json.loads((out / "table1.json").read_text())]
    trials = [{k: v for k, v in t.items() if k not in timing}
              for t in json.loads((out / "table1_trials.json").read_text())["trials"]]
    return rows, trials


def test_a_torn_last_journal_line_is_cut_off_and_its_trial_redone(tmp_path, capsys):
    out = tmp_path / "t"
    assert _run([*RESUMABLE, "--out", str(out)]) == 0
    want = _outputs(out)
    journal = out / "table1_trials.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    assert len(lines) == 3 and all(json.loads(x)["trial"]["seed"] == json.loads(x)["seed"] for x in lines)
    # killed mid-write: half of the last line on disk, and no outputs yet
    journal.write_bytes(b"".join(lines[:2]) + lines[2][: len(lines[2]) // 2])
    for name in ("table1.json", "table1_trials.json", "table1.md", "table1.csv"):
        (out / name).unlink()
    capsys.readouterr()
    assert _run(["table", "--resume", str(out), "--quiet", "--workers", "1"]) == 0
    err = capsys.readouterr().err
    assert "2 of 3 trials done (cut off a torn last line" in err and "1 to run" in err
    again = journal.read_bytes().splitlines(keepends=True)
    assert again[:2] == lines[:2] and len(again) == 3 and json.loads(again[2])["seed"] == json.loads(lines[2])["seed"]
    assert _outputs(out) == want


def test_resume_refuses_other_settings_and_bad_journals_and_loses_nothing(tmp_path, capsys):
    out = tmp_path / "t"
    assert _run([*RESUMABLE, "--out", str(out)]) == 0
    journal = out / "table1_trials.jsonl"
    kept = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    # the same directory again without --resume
    assert _run([*RESUMABLE, "--out", str(out)]) == 2
    assert "already holds a table run" in capsys.readouterr().err
    # settings that differ from the stored ones are named
    assert _run(["table", "--resume", str(out), "--trials", "4", "--methods", "random,weight"]) == 2
    err = capsys.readouterr().err
    assert "--trials 4 (the run has 3)" in err and "--methods random,weight (the run has random)" in err
    # the stored settings given again are fine; a finished run resumes to the same table with nothing to run
    assert _run(["table", "--resume", str(out), "--trials", "3", "--objects", "A", "--quiet"]) == 0
    assert "3 of 3 trials done" in capsys.readouterr().err
    assert journal.read_bytes() == kept[journal.name]
    # a damaged line that is not the last is an error, and the journal is left as it is
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(lines[0] + b'{"cell": \n' + b"".join(lines[1:]))
    damaged = journal.read_bytes()
    assert _run(["table", "--resume", str(out), "--quiet"]) == 2
    assert "line 2 is not a trial record" in capsys.readouterr().err
    assert journal.read_bytes() == damaged
    # not a run directory at all
    assert _run(["table", "--resume", str(tmp_path / "nothing")]) == 2
    assert "not a touchreg table run" in capsys.readouterr().err
    assert {p.name for p in out.iterdir()} == set(kept)


NOISY = ["--contact-noise", "0.3", "--contact-bias", "0.1", "--model-noise", "0.2", "--noise-model", "learned"]


def test_noise_settings_reach_the_trials_are_stored_and_resume_refuses_others(tmp_path, capsys):
    plain, noisy = tmp_path / "plain", tmp_path / "noisy"
    assert _run([*RESUMABLE, "--out", str(plain)]) == 0
    assert _run([*RESUMABLE, *NOISY, "--out", str(noisy)]) == 0
    stored = json.loads((noisy / table.RUN_FILE).read_text())["settings"]
    assert (stored["contact_noise"], stored["contact_bias"], stored["model_noise"], stored["noise_model"]) == (
        0.3, 0.1, 0.2, "learned")
    meta = json.loads((noisy / "table1_trials.json").read_text())["meta"]
    assert meta["settings"]["measurement"]["sigma_f"] == 0.2 and meta["settings"]["noise"] is not None
    _, a = _outputs(plain)
    _, b = _outputs(noisy)
    # the same seeds (hidden poses), other contacts: the first contact differs by the noise and the bias
    assert [t["seed"] for t in a] == [t["seed"] for t in b]
    assert all(x["errors_translation"][0] != y["errors_translation"][0] for x, y in zip(a, b, strict=True))
    assert all("noise_sigma_mean" in t and "noise_sigma_mean" not in s for s, t in zip(a, b, strict=True))
    assert "Simulated contact noise 0.3, bias 0.1" in (noisy / "table1.md").read_text()
    capsys.readouterr()
    assert _run(["table", "--resume", str(noisy), "--contact-noise", "0.1", "--noise-model", "fixed"]) == 2
    err = capsys.readouterr().err
    assert "--contact-noise 0.1 (the run has 0.3)" in err and "--noise-model fixed (the run has learned)" in err
    assert _run(["table", "--resume", str(noisy), *NOISY, "--quiet"]) == 0
    assert "3 of 3 trials done" in capsys.readouterr().err


def test_a_run_file_from_before_the_noise_settings_resumes_with_their_defaults(tmp_path, capsys):
    """A run from before the noise settings existed ran with the fixed noise model (its defaults then): resumed, it
    runs its missing trials so, and the table is the same."""
    out = tmp_path / "t"
    assert _run([*RESUMABLE, "--noise-model", "fixed", "--noise-min-ratio", "0", "--noise-clean-max-ratio", "0",
                 "--noise-clean-rms-ratio", "0", "--out", str(out)]) == 0
    want = _outputs(out)
    run = json.loads((out / table.RUN_FILE).read_text())
    for k in ("contact_noise", "contact_bias", "model_noise", "noise_model", "noise_prior_dof", "noise_prior_sigma",
              "noise_min_ratio", "noise_clean_max_ratio", "noise_clean_rms_ratio"):
        del run["settings"][k]
    (out / table.RUN_FILE).write_text(json.dumps(run))
    journal = out / "table1_trials.jsonl"
    journal.write_bytes(b"".join(journal.read_bytes().splitlines(keepends=True)[:2]))  # one trial to run again
    capsys.readouterr()
    assert _run(["table", "--resume", str(out), "--quiet", "--workers", "1"]) == 0
    assert "2 of 3 trials done" in capsys.readouterr().err
    assert _outputs(out) == want
    # what such runs ran with: the fixed noise model; a scaled one from before the rule's floor, no floor
    assert table.read_run_file(out)["settings"]["noise_model"] == "fixed"
    run["settings"]["noise_model"] = "scaled"  # (noise_min_ratio and noise_clean_max_ratio still missing)
    (out / table.RUN_FILE).write_text(json.dumps(run))
    stored = table.read_run_file(out)["settings"]
    assert (stored["noise_model"], stored["noise_min_ratio"], stored["noise_clean_max_ratio"],
            stored["noise_clean_rms_ratio"]) == ("scaled", 0.0, 0.0, 0.0)
    # a key the table does not know is still refused
    run["settings"]["warp"] = 9
    (out / table.RUN_FILE).write_text(json.dumps(run))
    assert _run(["table", "--resume", str(out), "--quiet"]) == 2
    assert "not a table run file" in capsys.readouterr().err


def test_the_cluster_task_of_a_trial_depends_on_its_noise_settings():
    """A Dask task's key is the hash of its experiment: trials with other noise settings are other tasks (a
    cluster never hands back a cached trial of another noise)."""
    from touchreg.app.experiments.simulate import Experiment, _task_key

    base = Experiment("A", "human", "random")
    keys = {_task_key(e, 7, "f") for e in (base, Experiment("A", "human", "random", contact_noise=0.3),
                                            Experiment("A", "human", "random", contact_bias=0.1))}
    assert len(keys) == 3
    assert _task_key(base, 7, "f") == _task_key(Experiment("A", "human", "random"), 7, "f")
