"""The force-normal term in the app: a contact's wrench (the rig's peak-force sample, robot axes) gives the filter its
force direction when ``force_normal`` is on (``ContactRecord.force_direction``), through the log, resume, replay,
the speculative update and a change of the setting; the simulated rig's guarded moves measure it.

Contacts come from core.simulation's exact world (its simulated force directions, friction 0.3 and 1 degree of
noise) but for the test that drives the simulated rig.
"""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.app import replay as replay_mod
from touchreg.app.operator import register
from touchreg.app.rig import simulated_rig
from touchreg.app.session import Session, SessionError, SessionSettings, parse_log, read_log
from touchreg.app.session.model import FORCE_DIRECTION_MIN_N
from touchreg.core.prior import initialize
from touchreg.core.simulation import draw_world

J = 400


def _settings(**kw) -> SessionSettings:
    return SessionSettings(**{"object": "demo", "mode": "auto", "particles": J, "seed": 5, "method": "random",
                              "probe_radius": 1.0, "free_space": False, "force_normal": True, **kw})


def _touches(n: int, scale: float = 3.0, seed: int = 2):
    """``n`` contacts of an automatic registration of the demo part, each with a wrench whose force is ``scale`` N
    along the simulated force direction: (position, approach, start, wrench) tuples, planned by a session as it goes
    (the first, the first descent's)."""
    sess = Session(_settings(force_normal=False))
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(seed))
    world.force_rng = np.random.default_rng(seed + 1)
    f0 = world.measure_force(world.c0_true, np.array([0.0, 0.0, -1.0]))
    out = [(c0, np.array([0.0, 0.0, -1.0]), None, np.r_[scale * f0, 0.0, 0.0, 0.0])]
    sess.start(c0, None, approach=out[0][1])
    while len(out) < n:
        t = sess.view.suggestion.touch
        c = world.touch(t)
        if c is None:
            sess.skip_suggestion()
            continue
        rec = (c, world.approach(t), world.start(t), np.r_[scale * world.last_force, 0.0, 0.0, 0.0])
        out.append(rec)
        sess.add_contact(c, approach=rec[1], start=rec[2])
    return out


def _state(filt) -> np.ndarray:
    """The particles as one array (after a resampling the weights alone are uniform)."""
    ps = filt.particles
    return np.concatenate([ps.anchor.ravel(), ps.rotation.ravel(), ps.weights])


def _fed(touches, settings: SessionSettings, log=None) -> Session:
    sess = Session(settings, log=log)
    (c0, a0, s0, w0), rest = touches[0], touches[1:]
    sess.start(c0, None, wrench=w0, approach=a0, start=s0)
    for c, a, s0, w in rest:
        sess.add_contact(c, wrench=w, approach=a, start=s0)
    return sess


def test_the_session_gives_the_filter_each_contacts_force_direction_as_the_core_takes_it():
    touches = _touches(5)
    sess = _fed(touches, _settings())
    # the same contacts fed to the core by hand, with the session's random streams
    cfg = sess.settings.filter_config()
    assert cfg.force_normal and cfg.measurement.force_normal_friction == sess.settings.friction
    (c0, a0, _, w0) = touches[0]
    filt = initialize(sess.model, sess.prior, c0, cfg, rng=sess._rng(1, 0), first_approach=a0,
                      first_force=w0[:3] / np.linalg.norm(w0[:3]))
    for k, (c, a, s0, w) in enumerate(touches[1:], start=1):
        filt = filt.snapshot()
        filt.rng = sess._rng(2, k)
        filt.update(c, a, s0, force_direction=w[:3] / np.linalg.norm(w[:3]))
    np.testing.assert_array_equal(_state(sess.filt), _state(filt))
    np.testing.assert_allclose(np.asarray(sess.filt.forces), [w[:3] / np.linalg.norm(w[:3]) for *_, w in touches])
    # ... and the term counts: off, the same contacts give other weights
    off = _fed(touches, _settings(force_normal=False))
    assert np.isnan(np.asarray(off.filt.forces)).all()
    assert not np.array_equal(_state(off.filt), _state(sess.filt))


def test_a_weak_force_says_nothing_and_a_bad_wrench_is_refused_before_the_log(tmp_path):
    touches = _touches(4)
    weak = [(c, a, s0, w * (0.9 * FORCE_DIRECTION_MIN_N / np.linalg.norm(w[:3]))) for c, a, s0, w in touches]
    on = _fed(weak, _settings())
    off = _fed(weak, _settings(force_normal=False))
    assert np.isnan(np.asarray(on.filt.forces)).all()  # below the threshold: no direction, as without a wrench
    np.testing.assert_array_equal(_state(on.filt), _state(off.filt))
    sess = _fed(touches[:2], _settings(), log=tmp_path / "s.jsonl")
    n_events = len(list(read_log(tmp_path / "s.jsonl")))
    c, a, s0, w = touches[2]
    for bad, says in ((np.r_[w[:5], np.nan], "six finite numbers"), (w[:3], "six finite numbers"),
                      ("forty newtons", "six numbers")):
        with pytest.raises(SessionError, match=says):
            sess.add_contact(c, wrench=bad, approach=a, start=s0)
    assert sess.view.n_contacts == 2 and len(list(read_log(tmp_path / "s.jsonl"))) == n_events  # nothing logged


def test_resume_replay_and_the_setting_rerun_the_force_term_bit_for_bit(tmp_path):
    touches = _touches(5)
    sess = _fed(touches, _settings(), log=tmp_path / "s.jsonl")
    w_final = _state(sess.filt)
    sess.close()
    resumed = Session.resume(tmp_path / "s.jsonl")
    assert resumed.settings.force_normal and resumed.settings.friction == 0.4
    np.testing.assert_array_equal(_state(resumed.filt), w_final)
    assert parse_log(tmp_path / "s.jsonl").contacts[3].force_direction() is not None
    rep = replay_mod.replay(tmp_path / "s.jsonl")
    compared = [s for s in rep.steps if s.d_translation is not None]
    assert len(compared) == len(rep.steps) == 5
    assert max(s.d_translation for s in compared) == 0.0 and max(s.d_rotation_deg for s in compared) == 0.0
    assert rep.settings.force_normal  # (without the wrenches the replay would differ: the first test shows how)
    # turned on afterwards: the filter re-runs over the logged wrenches, as if it had been on from the start
    later = _fed(touches, _settings(force_normal=False))
    later.update_settings(force_normal=True)
    np.testing.assert_array_equal(_state(later.filt), w_final)
    later.update_settings(friction=0.8)  # a wider cone re-runs too
    assert not np.array_equal(_state(later.filt), w_final)
    with pytest.raises(SessionError, match="friction"):
        later.update_settings(friction=-0.1)
    assert SessionSettings.from_dict({"object": "demo"}).force_normal is False  # an older log: it was off


def test_a_prepared_update_is_kept_only_for_the_same_force_direction():
    touches = _touches(4)
    c, a, s0, w = touches[3]
    turned = np.r_[np.linalg.norm(w[:3]) * np.array([1.0, 0.0, 0.0]), 0.0, 0.0, 0.0]
    plain = _fed(touches[:3], _settings())
    plain.add_contact(c, wrench=turned, approach=a, start=s0)
    sess = _fed(touches[:3], _settings())
    assert sess.prepare(c, approach=a, start=s0, wrench=w)
    sess.add_contact(c, wrench=turned, approach=a, start=s0)  # another direction: not what was prepared
    np.testing.assert_array_equal(_state(sess.filt), _state(plain.filt))
    again = _fed(touches[:3], _settings())
    assert again.prepare(c, approach=a, start=s0, wrench=2.0 * w)  # the same direction, another magnitude
    prepared = again._prepared[1]
    again.add_contact(c, wrench=w, approach=a, start=s0)
    assert again.filt is prepared


def test_the_simulated_rig_measures_each_contacts_force_normal_and_the_registration_uses_it():
    """Automatic registration of the demo part on the stepped simulated rig with the term on: every contact's wrench
    is its guarded move's settled peak, above the threshold, and its direction within a few degrees of the true
    outward normal at the true contact (the simulated contact has no friction; the sensor 0.05 N of noise)."""
    sess = Session(_settings(particles=3200, seed=1, method=SessionSettings.method, free_space=True))
    rig = simulated_rig(sess.model, sess.scenario, seed=1, realtime=False).start()
    try:
        view, _ = register(sess, rig, max_contacts=40)
        world = rig.world
        T = world.T_robot_object
        for c in view.contacts:
            f = c.force_direction()
            assert f is not None, c.wrench
            n = T[:3, :3] @ sess.model.query(world.to_object(c.position[None])).normal[0]
            assert np.degrees(np.arccos(np.clip(f @ n, -1.0, 1.0))) < 10.0
    finally:
        rig.stop()
    assert view.converged
    assert not np.isnan(np.asarray(sess.filt.forces)).any()


def test_a_jog_into_the_part_keeps_the_pressed_wrench_for_its_contact():
    """Human-guided, the rig's contact monitor: the pending contact is made at the onset (at the threshold, its
    force too weak to read a direction from) and then follows the peak of the press, the same contact (serial), its
    direction the part's normal."""
    from touchreg.hardware.contact import DetectorState

    sess = Session(_settings(mode="human"))
    rig = simulated_rig(sess.model, sess.scenario, seed=3, realtime=False).start()

    def run(seconds: float, until=lambda: False) -> None:
        for _ in range(int(seconds / 0.005)):
            rig.world.step(0.005)
            rig.poll()
            if until():
                return

    try:
        run(2.0, lambda: rig.detector.state is DetectorState.ARMED)
        gap = float(rig.world.true_distance(rig.arm.true_tip_position()[None])[0])  # to the part below
        rig.jog([0.0, 0.0, -(gap - 0.2)], speed=20.0)
        run(30.0, lambda: not rig.arm.is_moving())
        rig.jog([0.0, 0.0, -1.0], speed=0.5)  # slowly onto the part's top: it stops at the contact
        run(10.0, lambda: rig.pending is not None)
        first = rig.pending  # as the onset made it
        assert first is not None and first.source == "detector"
        np.testing.assert_array_equal(first.wrench, rig.detector.onset.wrench)
        run(0.5)
        rig.jog([0.0, 0.0, -0.1], speed=1.0)  # press 0.1 more: ~2 N at 20 N per unit
        run(1.0)
        pressed = rig.pending
        assert pressed is not None and pressed.serial == first.serial
        f0, f1 = np.linalg.norm(first.wrench[:3]), np.linalg.norm(pressed.wrench[:3])
        assert f0 < FORCE_DIRECTION_MIN_N < f1 and f1 > 1.5, (f0, f1)
        T = rig.world.T_robot_object
        n = T[:3, :3] @ sess.model.query(rig.world.to_object(pressed.position[None])).normal[0]
        assert np.degrees(np.arccos(pressed.wrench[:3] @ n / f1)) < 5.0
    finally:
        rig.stop()
