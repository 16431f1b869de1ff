"""End to end without a browser: the scripted operator registers the demo part and objects A, B, C in
human-guided mode through the Session API, with the simulated F/T sensor and arm (stepped clock). (The
kill-and-resume test is in test_session.py.)

Tolerance: the registration must be *declared* converged (95% rule, tolerances 1 unit / 1 deg) and its
true errors must then be within those tolerances. The stopping rule is calibrated to be wrong in <= 5%
of trials (docs/design.md, "Stopping rule"), so a fixed seed per object is used; the seeds were not searched for.
"""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.app.operator import ScriptedOperator, SessionTarget, register
from touchreg.app.rig import simulated_rig
from touchreg.app.session import Session, SessionSettings, parse_log
from touchreg.core.estimate import true_errors
from touchreg.core.selection import DEFAULT_METHOD

J = 3200  # the paper's J0; with 1600 one false convergence (3.9 deg) was seen on the demo part


def truth(rig):
    """(R, b) of the hidden object-from-robot pose."""
    T = rig.world.T_robot_object
    R = T[:3, :3].T
    return R, -R @ T[:3, 3]


# (seed, selection method) per object: seed 0 and the app's default method everywhere. (With kde, the
# default until the 100-trial Table I run, B stalled in 2 of 3 seeds: the 95% bounds stopped shrinking
# although the true errors were ~0.1; weight-targeted declared on every object and seed 0-2 within
# 7-21 contacts, true errors <= 0.2 units / 0.2 deg.)
CASES = {obj: (0, DEFAULT_METHOD) for obj in ("demo", "A", "B", "C")}


@pytest.mark.parametrize("obj", list(CASES))
def test_scripted_operator_registers_human_guided(obj, tmp_path):
    seed, method = CASES[obj]
    sess = Session(SessionSettings(object=obj, particles=J, seed=seed, method=method, probe_radius=1.0),
                   log=tmp_path / "s.jsonl")
    rig = simulated_rig(sess.model, sess.scenario, seed=seed, realtime=False).start()
    view, op = register(sess, rig, miss_distance=1.0, max_contacts=40)
    assert view.converged, f"{obj}: not converged after {view.n_contacts} contacts"
    R, b = truth(rig)
    et, er = true_errors(view.estimate, R, b, sess.model.reference_point)
    assert et <= 1.0 and er <= 1.0, f"{obj}: true errors {et:.3f}, {er:.3f} deg"
    assert np.all(np.abs(op.stats.click_error) <= 3.0)
    # contacts are the sensor's detections: ball centres within a fraction of a unit of the true surface
    d = rig.world.true_distance(np.array([c.position for c in view.contacts]))
    assert np.all(np.abs(d) < 0.5), d
    assert len(parse_log(tmp_path / "s.jsonl").contacts) == view.n_contacts


def test_operator_misses_within_the_configured_distance():
    sess = Session(SessionSettings(object="A", particles=200, seed=1, method="random", probe_radius=1.0))
    rig = simulated_rig(sess.model, sess.scenario, seed=1, realtime=False).start()
    op = ScriptedOperator(SessionTarget(sess), rig, seed=1, miss_distance=2.0)
    c0 = op.first_touch()
    sess.start(c0, op.indicate(c0))
    sug = sess.view.suggestion
    c = op.touch_surface(sug.point, sug.normal)
    assert c is not None
    p = op.to_object(c)  # the contact's ball centre in the true object frame
    q = sess.model.query(p[None])
    assert np.linalg.norm(q.closest[0] - sug.point) <= 2.0 + 0.3  # + detection overtravel along the normal
    assert abs(q.distance[0]) < 0.3


def test_the_operator_leaves_a_touch_the_way_it_came_and_a_protective_stop_is_a_fault():
    """Human-guided, demo part (seed 8): the probe goes back along each approach to its start. Out along the nearest
    face's normal ran into the next face of a concave corner once; the simulated arm's protective stop then ended
    every later move without a word, and 50 suggestions in a row "could not be touched". Now that registration
    declares, and a free move the arm stops itself is an error that says so."""
    from touchreg.hardware.errors import HardwareError

    sess = Session(SessionSettings(object="demo", particles=3200, seed=8, probe_radius=1.0, free_space=False))
    rig = simulated_rig(sess.model, sess.scenario, seed=8, realtime=False).start()
    try:
        op = ScriptedOperator(SessionTarget(sess), rig, seed=8)
        c0 = op.first_touch()
        sess.start(c0, op.indicate(c0), approach=op.last_approach, start=op.last_start)
        for _ in range(10):  # (a suggestion can be blocked or missed: the next one, as the loop does)
            sug = sess.view.suggestion
            c = op.touch_surface(sug.point, sug.normal)
            if c is not None:
                break
            sess.skip_suggestion()
        assert c is not None
        assert np.allclose(rig.arm.true_tip_position(), op.last_start, atol=0.05)  # back at the approach's start
        sess.add_contact(c, approach=op.last_approach, start=op.last_start)
        view, _ = register(sess, rig, max_contacts=40)
        assert view.converged
        # straight through the part: the arm's own stop (45 N) ends the move, and the rig says so
        T = rig.world.T_robot_object
        centre = T[:3, :3] @ sess.model.reference_point + T[:3, 3]
        above = rig.workspace.hi[2] - 1.0  # (up first, then across: clear of the part wherever the probe ended)
        rig.move_to([*rig.arm.true_tip_position()[:2], above])
        rig.move_to([*centre[:2], above])
        with pytest.raises(HardwareError, match="protective stop"):
            rig.move_to(centre - [0.0, 0.0, 0.0], 20.0)
    finally:
        rig.stop()
