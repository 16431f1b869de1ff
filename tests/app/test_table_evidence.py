"""The optional evidence terms through ``touchreg table`` and ``touchreg simulate`` — ``--free-space`` (the paths
before contacts and the misses) and ``--force-normal`` (the contact force's direction): each reaches the filter of
the trials, is stored in the run file (a run file from before it resumes with it off), and moves the trials."""

from __future__ import annotations

import argparse
import json

import pytest
from touchreg.app.cli import main as cli
from touchreg.app.experiments import simulate, table

# (setting, flag, object): the force term on C, whose thin sheet it can tell apart; free space on A
TERMS = [("free_space", "--free-space", "A"), ("force_normal", "--force-normal", "C")]


def _auto(obj: str) -> list[str]:
    return ["table", "--trials", "2", "--objects", obj, "--modes", "auto", "--methods", "random",
            "--particles", "200", "--particle-floor", "200", "--max-contacts", "5", "--workers", "1", "--seed", "4",
            "--quiet", "--stop", "truth"]


def _trials(out) -> list[dict]:
    return json.loads((out / "table1_trials.json").read_text())["trials"]


@pytest.mark.parametrize(("name", "flag", "obj"), TERMS, ids=[t[0] for t in TERMS])
def test_the_term_reaches_the_trials_and_is_stored(name, flag, obj, tmp_path, capsys):
    off, on = tmp_path / "off", tmp_path / "on"
    assert cli([*_auto(obj), "--out", str(off)]) == 0
    assert cli([*_auto(obj), flag, "--out", str(on)]) == 0
    assert json.loads((on / table.RUN_FILE).read_text())["settings"][name] is True
    assert json.loads((off / table.RUN_FILE).read_text())["settings"][name] is False
    meta = json.loads((on / "table1_trials.json").read_text())["meta"]
    assert meta[name] is True and meta["settings"][name] is True
    assert flag in (on / "table1.md").read_text()
    a, b = _trials(off), _trials(on)
    # the same hidden poses; the first contact's path or force reweighs the particles from the start
    assert [t["seed"] for t in a] == [t["seed"] for t in b]
    assert any(x["errors_translation"] != y["errors_translation"] for x, y in zip(a, b, strict=True))
    capsys.readouterr()
    assert cli(["table", "--resume", str(on), flag]) == 0  # (the same setting: nothing to run)
    # a run file from before the option resumes with it off
    old = tmp_path / "old"
    old.mkdir()
    settings = {k: v for k, v in table._normalize(table.SETTING_DEFAULTS).items() if k != name}
    (old / table.RUN_FILE).write_text(json.dumps({"format": 1, "settings": settings, "command": "touchreg table",
                                                  "fingerprint": "old"}))
    assert table.read_run_file(old)["settings"][name] is False


@pytest.mark.parametrize(("name", "flag"), [t[:2] for t in TERMS], ids=[t[0] for t in TERMS])
def test_simulate_takes_the_term(name, flag):
    p = argparse.ArgumentParser(prog="touchreg")
    simulate.add_parser(p.add_subparsers(dest="command"))
    assert getattr(simulate.settings_from_args(p.parse_args(["simulate", flag])).config, name) is True
    assert getattr(simulate.settings_from_args(p.parse_args(["simulate"])).config, name) is False
