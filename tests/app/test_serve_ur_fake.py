"""Human-guided registration on the fake UR cell: ``touchreg serve --arm ur:fake --ft ur:fake --mode human
--scripted-operator`` — the Session, rig and web app the server builds, the scripted operator driving the app's
own commands, every motion and force through the RTDE driver against the fake controller on loopback."""

from __future__ import annotations

import argparse
import time

import numpy as np
import pytest
from touchreg.app.web import server as webserver
from touchreg.core.estimate import true_errors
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
        assert view.converged, f"not converged after {view.n_contacts} contacts"
        T = rig.world.T_robot_object
        R = T[:3, :3].T
        et, er = true_errors(view.estimate, R, -R @ T[:3, 3], sess.model.reference_point)
        assert et <= 1.0 and er <= 1.0, (et, er)
        # every contact is a ball centre the driver reported at detection: on the true surface, within the
        # detection travel (~0.06 mm) and the operator's approach angle
        d = rig.world.true_distance(np.array([c.position for c in view.contacts]))
        assert np.all(np.abs(d) < 0.5), d
        assert rig.fake_device.fake.errors == []
        with capsys.disabled():
            print(f"\nur:fake human-guided: declared converged after {view.n_contacts} contacts, true errors "
                  f"{et:.3f} mm / {er:.3f} deg, contact depth {-d.mean():.3f} +- {d.std():.3f} mm, "
                  f"{time.monotonic() - t0:.0f} s")
    finally:
        app.close()
        server.stop()
