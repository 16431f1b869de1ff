"""The web app's wording (``touchreg.app.web.text``): View and RigState in, markdown/HTML out, no server.

The Views are a real session's (a simulated first touch and one update); other phases are the same View
with fields replaced, so every branch is rendered from numbers the filter produced.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from touchreg.app.operator import ScriptedOperator, SessionTarget
from touchreg.app.rig import PendingContact, simulated_rig
from touchreg.app.session import Session, SessionSettings
from touchreg.app.web import text
from touchreg.hardware.wrench import SensorState


@pytest.fixture(scope="module")
def world():
    sess = Session(SessionSettings(object="demo", particles=300, seed=4, method="random", probe_radius=1.0))
    rig = simulated_rig(sess.model, sess.scenario, seed=4, realtime=False).start()
    ready = sess.view
    op = ScriptedOperator(SessionTarget(sess), rig, seed=2)
    c0 = op.first_touch()
    sess.start(c0, op.indicate(c0))
    yield {"session": sess, "rig": rig, "ready": ready, "running": sess.view}
    rig.stop()
    sess.close()


def numbers(s: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+]?\d+\.\d+", s)]


def test_fmt():
    assert text.fmt([1, -2.5, 3.0]) == "(1.00, -2.50, 3.00)"
    assert text.fmt(np.array([0.04, 10.0]), 1) == "(0.0, 10.0)"


def test_instructions_follow_the_phase(world):
    ready, running = world["ready"], world["running"]
    assert text.instructions(running, busy="updating", indicated=None, can_move=True) == "**updating…**"
    steps = text.instructions(ready, busy=None, indicated=None, can_move=True)
    assert steps.count("\n") == 2 and "Descend until contact" in steps and "Click that spot" in steps
    assert "Descend" not in text.instructions(ready, busy=None, indicated=None, can_move=False)
    clicked = text.instructions(ready, busy=None, indicated=np.array([1.0, 2.0, 3.25]), can_move=True)
    assert "Indicated point (1.0, 2.0, 3.2) ✓" in clicked and "Click that spot" not in clicked
    auto = dataclasses.replace(ready, settings=dataclasses.replace(ready.settings, mode="auto"))
    assert "Run automatic registration" in text.instructions(auto, busy=None, indicated=None, can_move=True)
    assert "Load a mesh" in text.instructions(dataclasses.replace(ready, phase="empty"), busy=None, indicated=None,
                                              can_move=True)
    touch = text.instructions(running, busy=None, indicated=None, can_move=True)
    assert "yellow region" in touch
    np.testing.assert_allclose(numbers(touch), running.suggestion.point, atol=0.051)  # one decimal
    done = dataclasses.replace(running, phase="converged")
    assert "Registered ✓" in text.instructions(done, busy=None, indicated=None, can_move=True)


def test_status_shows_the_filters_numbers(world):
    ready, running = world["ready"], world["running"]
    assert text.status(ready, []) == "No registration yet."
    s = text.status(running, [])
    u = running.derived.uncertainty
    assert f"**Contacts** 1 · **particles** {running.n_particles} · **mode** human · **selection** random" in s
    assert f"**95% position radius** {u.translation_95:.3f}" in s and f"{u.p_within:.3f}" in s
    assert "not converged" in s and "T_robot_object" not in s and "outliers" not in s
    d = running.derived
    lost = dataclasses.replace(running, derived=dataclasses.replace(d, uncertainty=dataclasses.replace(
        u, consistent=False, n_outliers=3, outlier_p_value=0.0123)))
    assert "⚠ **3 contacts are explained only as outliers** (p = 0.012)" in text.status(lost, [])
    unfit = dataclasses.replace(running, derived=dataclasses.replace(d, uncertainty=dataclasses.replace(
        u, p_within=0.97, fit_ok=False, fit_p_value=7e-10, fit_rms=0.518)))
    assert "⚠ **the contacts fit the estimate worse than the model's noise allows** (residuals 0.518 rms against " \
           "0.316, p = 7e-10)" in text.status(unfit, [])
    early = dataclasses.replace(unfit, derived=dataclasses.replace(d, uncertainty=dataclasses.replace(
        u, p_within=0.5, fit_ok=False, fit_p_value=1e-4)))
    assert "fit the estimate worse" not in text.status(early, [])  # not what keeps it from declaring: no warning
    from touchreg.app.session import MissRecord

    miss = MissRecord(5, np.zeros(3), np.array([0.0, 0.0, -1.0]), 40.0)
    missed = dataclasses.replace(running, misses=(miss, miss))
    assert "**Contacts** 1 · **no contact** 2 (free space) · **particles**" in text.status(missed, [])
    off = dataclasses.replace(missed, settings=dataclasses.replace(running.settings, free_space=False))
    assert "**no contact** 2 (free space, not used)" in text.status(off, [])
    from touchreg.app.session import ContactRecord

    pressed = ContactRecord(9, np.zeros(3), wrench=(0.0, 0.0, 1.2, 0.0, 0.0, 0.0))  # a direction to read
    light = ContactRecord(10, np.zeros(3), wrench=(0.0, 0.0, 0.3, 0.0, 0.0, 0.0))  # too weak to read
    forced = dataclasses.replace(running, contacts=(pressed, light), settings=dataclasses.replace(
        running.settings, force_normal=True, friction=0.5))
    assert "**Contacts** 2 · **force normal** 1 (μ 0.5) · **particles**" in text.status(forced, [])
    rejected = dataclasses.replace(running, rejected=running.contacts)
    assert f"Rejected: #{running.contacts[0].id}" in text.status(rejected, [])
    done = dataclasses.replace(running, phase="converged", derived=dataclasses.replace(
        d, uncertainty=dataclasses.replace(u, converged=True)))
    holes = [{"name": "H1", "robot": np.array([1.0, 2.0, 3.0]), "object": np.zeros(3)}]
    s = text.status(done, holes)
    assert "**converged ✓**" in s and "- H1: (1.00, 2.00, 3.00)" in s
    block = s.split("```\n")[1].split("\n```")[0]
    np.testing.assert_allclose(np.array([[float(x) for x in row.split()] for row in block.splitlines()]),
                               d.estimate.T_robot_object, atol=5e-4)  # three decimals


def test_progress_is_p_within_over_the_confidence(world):
    running = world["running"]
    assert text.progress(world["ready"]) == (0.0, "blue")
    value, colour = text.progress(running)
    u = running.derived.uncertainty
    assert value == pytest.approx(100 * min(1.0, u.p_within / 0.95)) and colour == "blue"
    done = dataclasses.replace(running, derived=dataclasses.replace(running.derived, uncertainty=dataclasses.replace(
        u, p_within=0.99, converged=True)))
    assert text.progress(done) == (100.0, "green")


def test_contact_badge_force_and_probe_text(world):
    rig = world["rig"]
    rig.world.step(0.2)
    rig.poll()
    st = rig.state()
    badge = text.contact_badge(st)
    assert text.BADGES[st.contact][1] in badge and "Sensor" not in badge and badge.count("<div>") == 1
    pending = PendingContact(serial=7, position=np.array([1.0, 2.0, 3.0]), wrench=np.zeros(6), t=0.0,
                             source="detector")
    assert "detected at robot (1.00, 2.00, 3.00)" in text.contact_badge(dataclasses.replace(st, pending=pending))
    typed = dataclasses.replace(st, pending=dataclasses.replace(pending, position=None))
    assert "type the tip position from the pendant" in text.contact_badge(typed)
    fault = dataclasses.replace(st, sensor_state=SensorState.DISCONNECTED, sensor_error="cable", contact="sensor fault")
    assert "Sensor disconnected: cable" in text.contact_badge(fault) and "Contacts so far are kept" in \
        text.contact_badge(fault)
    assert text.force(dataclasses.replace(st, wrench=None)) == f"no data yet ({st.sensor_state.value})"
    w = np.array([1.0, -2.0, 3.5, 0.001, 0.002, -0.003])
    f = text.force(dataclasses.replace(st, wrench=w, signal=4.25))
    assert "F = ( +1.00,  -2.00,  +3.50) N" in f and "|F| = **4.25 N**" in f and "τ = (+0.001, +0.002, -0.003)" in f
    est = world["running"].estimate
    lines = text.probe(st, est, can_move=True).split("  \n")
    assert len(lines) == 3 and lines[2] == "idle"
    np.testing.assert_allclose(numbers(lines[0]), st.tip, atol=0.0051)
    np.testing.assert_allclose(numbers(lines[1]), est.to_object(st.tip), atol=0.0051)
    unknown = text.probe(dataclasses.replace(st, tip=None, busy="guarded move"), None, can_move=False).split("  \n")
    assert unknown == ["Tip (robot): not known yet — type it from the pendant", "Tip (object): known once started",
                       "*guarded move…*"]
