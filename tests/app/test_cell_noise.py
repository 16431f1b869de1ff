"""``touchreg cell-noise``: the contact noise pooled from the app's exports and from table runs.

The registrations are real ones: sessions driven by core.simulation's world with a known contact noise (0.5, the
noise at which the default model's declarations are over-confident), exported as an operator would.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from touchreg.app.cli import main as cli
from touchreg.app.session import Session, SessionSettings
from touchreg.app.web.text import status
from touchreg.core.noise import pooled_noise_of
from touchreg.core.simulation import draw_world

SIGMA = 0.5


def _exported_registrations(directory, n_sessions=6, max_contacts=20, **settings):
    """Registrations to the app's declaration (as an operator stops), each exported."""
    for k in range(n_sessions):
        sess = Session(SessionSettings(object="demo", particles=400, seed=10 + k, method="random", **settings),
                       log=directory / f"s{k}.jsonl")
        world, prior, c0 = draw_world(sess.model, replace(sess.scenario, noise=SIGMA), np.random.default_rng(k))
        sess.start(c0, prior.center)
        while sess.view.suggestion is not None and len(sess.contacts) < max_contacts:
            c = None
            while c is None:
                c = world.touch(sess.view.suggestion.touch)
            sess.add_contact(c)
        line = [x for x in status(sess.view, []).split("\n\n") if x.startswith("**contact residuals**")]
        own = pooled_noise_of([sess.view.derived.residuals.distance])
        assert len(line) == 1 and f"{own.sigma:.3f} rms over {own.n_contacts} contacts" in line[0]
        sess.export(directory / "exports" / f"reg{k}.json")
        sess.close()


def test_cell_noise_from_exports_finds_the_contacts_noise(tmp_path, capsys):
    _exported_registrations(tmp_path)
    (tmp_path / "exports" / "notes.json").write_text("{not json")  # skipped, said so
    out = tmp_path / "noise.json"
    assert cli(["cell-noise", str(tmp_path / "exports"), "--confidence", "0.99", "--json", str(out)]) == 0
    text = capsys.readouterr()
    est = json.loads(out.read_text())
    assert est["registrations"] == 6 and est["dof"] >= 6 * 2
    assert est["lower"] <= SIGMA <= est["upper"]
    assert "notes.json: not readable JSON" in text.err
    assert "ran with a model noise of 0.316" in text.out and "noisier than the model" in text.out
    assert est["sigma_f"] == pytest.approx(np.sqrt(est["upper"] ** 2 - 0.1**2))
    assert f"--sigma-f {est['sigma_f']:.3f} --sigma-z 0.1" in text.out
    assert f"the stopping rule's prior {est['sigma']:.3f} worth {est['dof']} residuals" in text.out
    # serve --noise-model fixed --noise-from: the same pooling (its 95% bound) sets the session's model, said on the
    # console
    import argparse

    from touchreg.app.web import server

    assert cli(["cell-noise", str(tmp_path / "exports"), "--json", str(out)]) == 0
    est = json.loads(out.read_text())  # (at the default confidence)
    expected = est["sigma_f"]
    p = argparse.ArgumentParser(prog="touchreg")
    server.add_parser(p.add_subparsers(dest="command"))
    capsys.readouterr()
    args = p.parse_args(["serve", "--noise-model", "fixed", "--noise-from", str(tmp_path / "exports"), "--log",
                         str(tmp_path / "n.jsonl")])
    sess = server._session(args, "weight-targeted")
    s = sess.settings
    assert s.sigma_f_human == pytest.approx(expected, abs=1e-12) and s.sigma_f == 0.3 and s.sigma_z == 0.1
    assert s.mode == "human" and s.filter_config().measurement.sigma_f == pytest.approx(expected, abs=1e-12)
    assert f"-> human-guided --sigma-f {expected:.3f} --sigma-z 0.1" in capsys.readouterr().out
    assert s.noise_prior_sigma is None  # (the fixed model has no rule prior)
    sess.close()
    # the automatic mode keeps the model's noise in the filter (switched before the first touch, as the app does)
    sess = server._session(p.parse_args(["serve", "--noise-model", "fixed", "--noise-from", str(tmp_path / "exports"),
                                         "--mode", "auto", "--log", str(tmp_path / "a.jsonl")]), "weight-targeted")
    assert sess.settings.filter_config().measurement.sigma_f == 0.3 and sess.settings.model_sigma == pytest.approx(
        np.hypot(0.3, 0.1))
    sess.update_settings(mode="human")
    assert sess.settings.filter_config().measurement.sigma_f == pytest.approx(expected, abs=1e-12)
    sess.close()
    # the scaled noise model (the default): the pooled noise and its degrees of freedom are the rule's prior
    args = p.parse_args(["serve", "--noise-from", str(tmp_path / "exports"), "--log", str(tmp_path / "m.jsonl")])
    sess = server._session(args, "weight-targeted")
    s = sess.settings
    assert s.noise_model == "scaled" and s.sigma_f_human == pytest.approx(expected, abs=1e-12)
    assert s.noise_prior_sigma == pytest.approx(est["sigma"], abs=1e-12) and s.noise_prior_dof == est["dof"]
    assert s.filter_config().residual_noise_sigma == pytest.approx(est["sigma"], abs=1e-12)
    assert f"prior on the contacts' noise: {est['sigma']:.3f} worth {est['dof']} residuals" in capsys.readouterr().out
    sess.close()
    with pytest.raises(SystemExit, match="not both"):
        server._session(p.parse_args(["serve", "--noise-from", str(tmp_path), "--sigma-f", "0.2"]), "random")
    with pytest.raises(SystemExit, match="no registration of 'A'"):
        server._session(p.parse_args(["serve", "--object", "A", "--noise-from", str(tmp_path / "exports")]), "random")


def test_a_human_guided_registration_at_the_cells_noise_is_read_at_that_noise(tmp_path, capsys):
    """An export of a session run with ``sigma_f_human`` (serve --noise-from) says the noise its filter ran with, which
    the status line shows too; an automatic one ran at ``sigma_f``."""
    _exported_registrations(tmp_path, n_sessions=2, max_contacts=12, sigma_f_human=0.5)
    assert cli(["cell-noise", str(tmp_path / "exports")]) == 0
    assert f"ran with a model noise of {np.hypot(0.5, 0.1):.3f}" in capsys.readouterr().out
    s = SessionSettings(object="demo", sigma_f_human=0.2)
    assert s.model_sigma == pytest.approx(np.hypot(0.2, 0.1)) and s.changed(mode="auto").model_sigma == pytest.approx(
        np.hypot(0.3, 0.1))
    with pytest.raises(ValueError, match="sigma_f_human"):
        SessionSettings(sigma_f_human=0.0)


def test_cell_noise_from_a_table_run(tmp_path, capsys):
    d = tmp_path / "t"
    assert cli(["table", "--trials", "3", "--objects", "A", "--modes", "human", "--methods", "random",
                "--stop", "declared", "--contact-noise", str(SIGMA), "--workers", "1", "--quiet",
                "--out", str(d)]) == 0
    capsys.readouterr()
    out = tmp_path / "noise.json"
    assert cli(["cell-noise", str(d), "--verbose", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("table1_trials.jsonl:") == 3 and "3 registrations" in text
    est = json.loads(out.read_text())
    assert 0.2 < est["sigma"] < 1.0 and est["lower"] < est["sigma"] < est["upper"]
    # the bias measured on simulated registrations of the same part and settings, at the estimate
    assert cli(["cell-noise", str(d), "--simulate", "5", "--iterations", "2", "--workers", "1",
                "--json", str(out)]) == 0
    text = capsys.readouterr().out
    sim = json.loads(out.read_text())
    assert sim["simulated"]["n_registrations"] == 5 and sim["sigma"] == est["sigma"]
    assert sim["sigma_corrected"] == pytest.approx(est["sigma"] / sim["bias"])
    assert sim["upper_corrected"] == pytest.approx(est["upper"] / sim["bias"])
    assert "simulated 5 registrations per step, 2 steps" in text and "corrected upper bound" in text


def test_cell_noise_says_what_is_missing(tmp_path, capsys):
    assert cli(["cell-noise", str(tmp_path / "nowhere")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli(["cell-noise", str(tmp_path / "empty")]) == 2
    assert "no registration found" in capsys.readouterr().err
    doc = {"T_robot_object": np.eye(4).tolist(), "contacts": [{"residual": 0.1, "outlier": False}] * 6,
           "settings": {"sigma_f": 0.3, "sigma_z": 0.1}}
    (tmp_path / "few.json").write_text(json.dumps(doc))
    assert cli(["cell-noise", str(tmp_path / "few.json")]) == 2
    assert "no registration has more than 6 contacts" in capsys.readouterr().err
    doc["contacts"] = [{"residual": "x"}] * 8
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    assert cli(["cell-noise", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert "contact 0 has no numeric residual" in err and "no registration found" in err


def test_cell_noise_measures_the_friction_cone_from_the_exported_force_angles(tmp_path, capsys):
    """Registrations whose contacts carry a wrench (core.simulation's force directions: the true normal tilted by a
    friction angle uniform in [0, atan 0.3], plus 1 degree of noise): each export holds every contact's angle to the
    normal at the estimate, and cell-noise's suggested friction holds them all, close to the simulated 0.3."""
    from touchreg.app.cell_noise import friction_from_angles

    for k in range(4):
        sess = Session(SessionSettings(object="demo", particles=400, seed=20 + k, method="random"))
        world, prior, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(30 + k))
        world.force_rng = np.random.default_rng(40 + k)
        approach = -(sess.model.query(world.truth.to_object(world.c0_true)[None]).normal[0] @ world.truth.R)
        f0 = world.measure_force(world.c0_true, approach)
        sess.start(c0, prior.center, wrench=np.r_[2.0 * f0, 0.0, 0.0, 0.0])
        while sess.view.suggestion is not None and len(sess.contacts) < 20:
            c = world.touch(sess.view.suggestion.touch)
            if c is not None:
                sess.add_contact(c, wrench=np.r_[2.0 * world.last_force, 0.0, 0.0, 0.0])
        sess.export(tmp_path / "exports" / f"reg{k}.json")
        doc = json.loads((tmp_path / "exports" / f"reg{k}.json").read_text())
        T = np.asarray(doc["T_robot_object"])
        for row in doc["contacts"]:  # the angle, recomputed from the exported numbers
            f = np.asarray(row["wrench"][:3]) / np.linalg.norm(row["wrench"][:3])
            n = T[:3, :3] @ sess.model.query(np.asarray(row["position_object"])[None]).normal[0]
            assert row["force_angle_deg"] == pytest.approx(np.degrees(np.arccos(f @ n)), abs=1e-6)
    out = tmp_path / "noise.json"
    assert cli(["cell-noise", str(tmp_path / "exports"), "--json", str(out)]) == 0
    angles = json.loads(out.read_text())["force_angles"]
    assert angles["n"] >= 4 * 7 and angles["max_deg"] < np.degrees(np.arctan(0.3)) + 6.0
    assert 0.2 <= angles["friction"] <= 0.45 and angles["friction"] >= np.tan(np.radians(angles["max_deg"]))
    assert f"--force-normal --friction {angles['friction']:.2f}" in capsys.readouterr().out
    assert friction_from_angles([10.0, 21.8]) == pytest.approx(0.40) and friction_from_angles([21.9]) == 0.45
    # serve --noise-from --force-normal: the same cone for the session, said on the console; --friction wins
    import argparse

    from touchreg.app.web import server

    p = argparse.ArgumentParser(prog="touchreg")
    server.add_parser(p.add_subparsers(dest="command"))
    sess = server._session(p.parse_args(["serve", "--noise-from", str(tmp_path / "exports"), "--force-normal",
                                         "--log", str(tmp_path / "n.jsonl")]), "random")
    assert sess.settings.force_normal and sess.settings.friction == angles["friction"]
    assert f"-> --friction {angles['friction']:.2f}" in capsys.readouterr().out
    sess.close()
    sess = server._session(p.parse_args(["serve", "--noise-from", str(tmp_path / "exports"), "--force-normal",
                                         "--friction", "0.7", "--log", str(tmp_path / "m.jsonl")]), "random")
    assert sess.settings.friction == 0.7
    sess.close()
