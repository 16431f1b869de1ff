"""The app's automatic mode along the surface normal (``SessionSettings.approach``, default ``normal``): the
suggestion is a straight approach, the scripted operator drives the simulated arm's guarded move along it, and old
logs keep the vertical descents they ran with."""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.app.catalogue import APPROACH_STANDOFF
from touchreg.app.operator import register
from touchreg.app.rig import simulated_rig
from touchreg.app.session import Session, SessionSettings, parse_log
from touchreg.app.session.model import SettingsError
from touchreg.core.estimate import true_errors
from touchreg.core.simulation import draw_world, reference_pose


def test_the_approach_setting():
    assert SessionSettings().approach == "normal-wide"
    with pytest.raises(SettingsError, match="approach must be one of vertical, normal"):
        SessionSettings(approach="sideways")
    # a log from before the setting ran vertical descents; a new one keeps what it had
    old = {k: v for k, v in SessionSettings(mode="auto").to_dict().items() if k != "approach"}
    assert SessionSettings.from_dict(old).approach == "vertical"
    assert SessionSettings.from_dict(SessionSettings(approach="normal").to_dict()).approach == "normal"


def test_an_automatic_suggestion_is_a_straight_approach(tmp_path):
    sess = Session(SessionSettings(object="demo", mode="auto", particles=400, seed=2), log=tmp_path / "s.jsonl")
    assert sess.scenario.approach == "normal-wide"
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, None)
    sug = sess.view.suggestion
    t = sug.touch
    assert sug.robot_xy is None and t.xy_offset is None
    assert np.isclose(np.linalg.norm(t.direction), 1.0) and t.direction[2] <= 0  # never upward
    # the start is the app's stand-off out along the outward normal of the planned point (robot frame)
    R, b = reference_pose(sess.filt)
    np.testing.assert_allclose(t.start - (t.target - b) @ R, -APPROACH_STANDOFF * sess.model.scale * t.direction,
                               atol=1e-9 * sess.model.scale)
    js = sug.to_json()
    assert js["start"] == pytest.approx(list(t.start)) and js["direction"] == pytest.approx(list(t.direction))
    assert abs(sess.model.query(sug.point[None]).distance[0]) < 1e-6 and np.isclose(np.linalg.norm(sug.normal), 1)
    # switching to vertical before the next suggestion gives the paper's descents again
    sess.update_settings(approach="vertical")
    assert sess.scenario.approach == "vertical"
    sug = sess.view.suggestion
    np.testing.assert_allclose(sug.robot_xy, c0[:2] + sug.touch.xy_offset)


def test_scripted_automatic_registration_along_the_normal(tmp_path):
    """The demo part, automatic mode, normal approaches through the simulated arm and F/T sensor: declared
    converged with the true errors within the tolerances, every contact on the true surface, every touch a guarded
    move along its planned direction (seed 0, not searched: seeds 0-2 declared in 7, 9 and 9 contacts)."""
    sess = Session(SessionSettings(object="demo", mode="auto", seed=0, probe_radius=1.0), log=tmp_path / "s.jsonl")
    rig = simulated_rig(sess.model, sess.scenario, seed=0, realtime=False).start()
    view, op = register(sess, rig, max_contacts=40)
    assert view.converged, f"not converged after {view.n_contacts} contacts"
    T = rig.world.T_robot_object
    R = T[:3, :3].T
    et, er = true_errors(view.estimate, R, -R @ T[:3, 3], sess.model.reference_point)
    assert et <= 1.0 and er <= 1.0, (et, er)
    d = rig.world.true_distance(np.array([c.position for c in view.contacts]))
    assert np.all(np.abs(d) < 0.5), d
    assert op.stats.touches == view.n_contacts - 1 + op.stats.misses
    assert op.stats.skipped == 0  # no start outside the rig's workspace, no approach that found nothing
    log = parse_log(tmp_path / "s.jsonl")
    assert len(log.contacts) == view.n_contacts


@pytest.mark.parametrize("flag", [[], ["--approach", "vertical"]], ids=["default", "vertical"])
def test_serve_takes_the_approach(flag, tmp_path):
    import argparse

    from touchreg.app.web import server

    p = argparse.ArgumentParser(prog="touchreg")
    server.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["serve", "--object", "A", "--mode", "auto", "--particles", "100", "--seed", "1",
                         "--log", str(tmp_path / "s.jsonl"), *flag])
    sess = server._session(args, "random")
    want = flag[-1] if flag else "normal-wide"
    assert sess.settings.approach == want and sess.scenario.approach == want


def test_an_approach_whose_travel_leaves_the_workspace_is_skipped_before_the_arm_moves(tmp_path):
    """The planned start is inside the workspace but the travel to it (up to the safe height, across) is not: the
    rig would refuse that move half-way, so the operator skips the suggestion with the arm where it was."""
    from touchreg.app.operator import ScriptedOperator, SessionTarget
    from touchreg.app.rig import Workspace

    sess = Session(SessionSettings(object="demo", mode="auto", seed=0, probe_radius=1.0), log=tmp_path / "s.jsonl")
    rig = simulated_rig(sess.model, sess.scenario, seed=0, realtime=False).start()
    op = ScriptedOperator(SessionTarget(sess), rig, seed=0)
    tip = rig.arm.tip_position().copy()
    start = tip + np.array([20.0, 0.0, -5.0])
    rig.workspace = Workspace(tip - 50.0, np.array([tip[0] + 50.0, tip[1] + 50.0, tip[2] + 1.0]))
    assert rig.workspace.contains(start)
    assert op.approach_along(start, np.array([0.0, 0.0, -1.0]), z_safe=float(tip[2]) + 10.0) is None
    np.testing.assert_allclose(rig.arm.tip_position(), tip, atol=0.1)  # (the simulated reading's noise is 0.01)
    assert op.stats.touches == 0
