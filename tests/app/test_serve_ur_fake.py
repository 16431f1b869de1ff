"""Human-guided registration on the fake UR cell: ``touchreg serve --arm ur:fake --ft ur:fake --mode human
--scripted-operator`` — the Session, rig and web app the server builds, the scripted operator driving the app's
own commands, every motion and force through the RTDE driver against the fake controller on loopback."""

from __future__ import annotations

import argparse
import time

import pytest
from fake_cell import assert_registered
from touchreg.app.web import server as webserver
from touchreg.hardware.ur import URArm, URForceSensor


@pytest.mark.slow  # real time: ~60 s of motion at load 15 (the quick part, -m "not slow", leaves it out)
def test_scripted_operator_registers_the_demo_part_human_guided_on_ur_fake(tmp_path, capsys):
    p = argparse.ArgumentParser()
    webserver.add_parser(p.add_subparsers())
    args = p.parse_args(["serve", "--arm", "ur:fake?max_speed=250", "--ft", "ur:fake", "--mode", "human",
                         "--object", "demo", "--particles", "1000", "--seed", "2", "--no-token",
                         "--log", str(tmp_path / "s.jsonl")])
    server, app = webserver.build(args, threads=False)
    try:
        rig, sess = app.rig, app.session
        assert isinstance(rig.arm, URArm) and isinstance(rig.sensor, URForceSensor) and rig.simulated
        t0 = time.monotonic()
        thread = app.run_scripted(1.0)
        deadline = time.monotonic() + 600  # real time on a loaded machine: ~10 contacts of a few seconds each
        while thread.is_alive() and time.monotonic() < deadline:
            thread.join(1.0)
        assert not thread.is_alive(), f"still registering after 600 s ({sess.view.n_contacts} contacts)"
        view = sess.view
        et, er, d = assert_registered(view, rig, sess.model)
        with capsys.disabled():
            print(f"\nur:fake human-guided: declared converged after {view.n_contacts} contacts, true errors "
                  f"{et:.3f} mm / {er:.3f} deg, contact depth {-d.mean():.3f} +- {d.std():.3f} mm, "
                  f"{time.monotonic() - t0:.0f} s")
    finally:
        app.close()
        server.stop()
