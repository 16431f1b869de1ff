"""``--free-space`` through ``touchreg table`` and ``touchreg simulate``: it reaches the filter of the trials, is
stored in the run file (a run file from before it resumes with it off), and it moves the trials."""

from __future__ import annotations

import argparse
import json

from touchreg.app.cli import main as cli
from touchreg.app.experiments import simulate, table

AUTO = ["table", "--trials", "2", "--objects", "A", "--modes", "auto", "--methods", "random",
        "--particles", "200", "--particle-floor", "200", "--max-contacts", "5", "--workers", "1", "--seed", "4",
        "--quiet", "--stop", "truth"]


def _trials(out) -> list[dict]:
    return json.loads((out / "table1_trials.json").read_text())["trials"]


def test_free_space_reaches_the_trials_and_is_stored(tmp_path, capsys):
    off, on = tmp_path / "off", tmp_path / "on"
    assert cli([*AUTO, "--out", str(off)]) == 0
    assert cli([*AUTO, "--free-space", "--out", str(on)]) == 0
    assert json.loads((on / table.RUN_FILE).read_text())["settings"]["free_space"] is True
    assert json.loads((off / table.RUN_FILE).read_text())["settings"]["free_space"] is False
    meta = json.loads((on / "table1_trials.json").read_text())["meta"]
    assert meta["free_space"] is True and meta["settings"]["free_space"] is True
    assert "--free-space" in (on / "table1.md").read_text()
    a, b = _trials(off), _trials(on)
    # the same hidden poses; the descents' paths reweigh the particles from the first contact on
    assert [t["seed"] for t in a] == [t["seed"] for t in b]
    assert any(x["errors_translation"] != y["errors_translation"] for x, y in zip(a, b, strict=True))
    capsys.readouterr()
    assert cli(["table", "--resume", str(on), "--free-space"]) == 0  # (the same setting: nothing to run)
    # a run file from before the option resumes with it off
    old = tmp_path / "old"
    old.mkdir()
    settings = {k: v for k, v in table._normalize(table.SETTING_DEFAULTS).items() if k != "free_space"}
    (old / table.RUN_FILE).write_text(json.dumps({"format": 1, "settings": settings, "command": "touchreg table",
                                                  "fingerprint": "old"}))
    assert table.read_run_file(old)["settings"]["free_space"] is False


def test_simulate_takes_free_space():
    p = argparse.ArgumentParser(prog="touchreg")
    simulate.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["simulate", "--free-space"])
    assert simulate.settings_from_args(args).config.free_space is True
    assert simulate.settings_from_args(p.parse_args(["simulate"])).config.free_space is False
