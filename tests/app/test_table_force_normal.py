"""``--force-normal`` through ``touchreg table`` and ``touchreg simulate``: it reaches the filter of the trials, is
stored in the run file (a run file from before it resumes with it off), and it moves the trials."""

from __future__ import annotations

import argparse
import json

from touchreg.app.cli import main as cli
from touchreg.app.experiments import simulate, table

AUTO = ["table", "--trials", "2", "--objects", "C", "--modes", "auto", "--methods", "random",
        "--particles", "200", "--particle-floor", "200", "--max-contacts", "5", "--workers", "1", "--seed", "4",
        "--quiet", "--stop", "truth"]


def _trials(out) -> list[dict]:
    return json.loads((out / "table1_trials.json").read_text())["trials"]


def test_force_normal_reaches_the_trials_and_is_stored(tmp_path, capsys):
    off, on = tmp_path / "off", tmp_path / "on"
    assert cli([*AUTO, "--out", str(off)]) == 0
    assert cli([*AUTO, "--force-normal", "--out", str(on)]) == 0
    assert json.loads((on / table.RUN_FILE).read_text())["settings"]["force_normal"] is True
    assert json.loads((off / table.RUN_FILE).read_text())["settings"]["force_normal"] is False
    meta = json.loads((on / "table1_trials.json").read_text())["meta"]
    assert meta["force_normal"] is True and meta["settings"]["force_normal"] is True
    assert "--force-normal" in (on / "table1.md").read_text()
    a, b = _trials(off), _trials(on)
    # the same hidden poses; the first contact's force reweighs the particles from the start
    assert [t["seed"] for t in a] == [t["seed"] for t in b]
    assert any(x["errors_translation"] != y["errors_translation"] for x, y in zip(a, b, strict=True))
    capsys.readouterr()
    assert cli(["table", "--resume", str(on), "--force-normal"]) == 0  # (the same setting: nothing to run)
    # a run file from before the option resumes with it off
    old = tmp_path / "old"
    old.mkdir()
    settings = {k: v for k, v in table._normalize(table.SETTING_DEFAULTS).items() if k != "force_normal"}
    (old / table.RUN_FILE).write_text(json.dumps({"format": 1, "settings": settings, "command": "touchreg table",
                                                  "fingerprint": "old"}))
    assert table.read_run_file(old)["settings"]["force_normal"] is False


def test_simulate_takes_force_normal():
    p = argparse.ArgumentParser(prog="touchreg")
    simulate.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["simulate", "--force-normal"])
    assert simulate.settings_from_args(args).config.force_normal is True
    assert simulate.settings_from_args(p.parse_args(["simulate"])).config.force_normal is False


def test_force_normal_is_refused_with_hardware(tmp_path, capsys):
    """The simulated cells measure no force direction for the filter: refused up front, nothing written."""
    out = tmp_path / "hw"
    assert cli(["table", "--trials", "1", "--objects", "A", "--modes", "auto", "--hardware", "sim",
                "--force-normal", "--out", str(out), "--quiet"]) == 2
    assert "--force-normal" in capsys.readouterr().err and not out.exists()
    assert cli(["simulate", "--hardware", "sim", "--force-normal", "--quiet"]) == 2
    assert "--force-normal" in capsys.readouterr().err
