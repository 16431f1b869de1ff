"""Free space in the app: a guarded move that found nothing is a miss (``Session.miss``), and a contact's guarded move
carries where it began; with ``free_space`` on, both weigh the filter (core.free_space), through the log, undo,
reject, resume, replay and the export. The automatic approaches start inside the rig's workspace (``set_reach``).

Contacts come from core.simulation's exact world (no hardware) but for the tests that drive the simulated rig.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from touchreg.app import replay as replay_mod
from touchreg.app.operator import ScriptedOperator, SessionTarget
from touchreg.app.rig import simulated_rig
from touchreg.app.session import MissRecord, Session, SessionError, SessionSettings, parse_log, read_log
from touchreg.core.free_space import penetration
from touchreg.core.simulation import draw_world

J = 400


def _auto(tmp_path, name="s.jsonl", **kw) -> Session:
    settings = SessionSettings(**{"object": "demo", "mode": "auto", "particles": J, "seed": 7, "method": "random",
                                  "probe_radius": 1.0, **kw})
    return Session(settings, log=tmp_path / name)


def _beside(model, truth, c0, gap: float, side: int = 0, sign: float = 1.0):
    """A vertical path from above the true part down past its bottom, ``gap`` outside its extreme along robot axis
    ``side`` (``sign``): free space under the truth, through the part of poses shifted that way by more than the gap."""
    v = truth.to_robot(model.vertices)
    k = int(np.argmax(sign * v[:, side]))
    start = v[k].copy()
    start[side] += sign * (model.probe_radius + gap)
    start[2] = v[:, 2].max() + 20.0
    length = float(start[2] - v[:, 2].min() + 10.0)
    return start, np.array([0.0, 0.0, -1.0]), length


def _crossing(filt, start, direction, length) -> np.ndarray:
    """(J,) whether each particle's part is crossed by the path deeper than the free-space guard."""
    ps = filt.particles
    _, eta = penetration(filt.model, ps.anchor, ps.rotation, filt.c0, start[None], direction[None], np.array([length]))
    guard = filt.config.measurement.free_space_guard * np.sqrt(filt.config.measurement.variance)
    return eta[:, 0] > guard


def _fed(tmp_path, name: str, src: Session) -> Session:
    """A fresh session with ``src``'s settings fed ``src``'s contacts and misses by hand, in their id order."""
    sess = Session(src.settings, log=tmp_path / name)
    first = src.contacts[0]
    sess.start(first.position, None, approach=first.approach, start=first.start)
    for rec in sorted([*src.contacts[1:], *src.misses], key=lambda r: r.id):
        sess._next_id = rec.id
        if isinstance(rec, MissRecord):
            sess.miss(rec.start, rec.direction, rec.length)
        else:
            sess.add_contact(rec.position, approach=rec.approach, start=rec.start)
    return sess


def test_a_miss_moves_the_posterior_off_the_poses_the_free_path_crosses(tmp_path):
    sess = _auto(tmp_path)
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, None)
    start, down, length = _beside(sess.model, world.truth, c0, gap=1.0)
    truth_eta = penetration(sess.model, world.truth.to_object(c0)[None], world.truth.R[None], c0, start[None],
                            down[None], np.array([length]))[1]
    assert truth_eta[0, 0] == 0.0  # the path is free under the true pose
    before = sess.filt.particles.weights @ _crossing(sess.filt, start, down, length)
    assert before > 0.1, before  # ... and crosses the part under a good share of the prior
    T0 = sess.view.estimate.T_robot_object
    sess.miss(start, down, length)
    after = sess.filt.particles.weights @ _crossing(sess.filt, start, down, length)
    assert after < min(0.1, before / 5.0), (before, after)
    assert not np.array_equal(sess.view.estimate.T_robot_object, T0)
    rec = sess.misses[0]
    assert rec.id == 1 and rec.source == "auto" and rec.length == length
    ev = [e for e in read_log(tmp_path / "s.jsonl") if e["event"] == "miss"]
    assert len(ev) == 1 and ev[0]["start"] == pytest.approx(list(start)) and ev[0]["length"] == length
    status = [e for e in read_log(tmp_path / "s.jsonl") if e["event"] == "status"][-1]
    assert status["n_misses"] == 1 and status["n_contacts"] == 1

    # off: recorded and logged, the posterior untouched, a new suggestion (keyed by the miss)
    off = _auto(tmp_path, "off.jsonl", free_space=False)
    off.start(c0, None)
    w = off.filt.particles.log_weight.copy()
    key = off.view.suggestion.key
    off.miss(start, down, length)
    np.testing.assert_array_equal(off.filt.particles.log_weight, w)
    assert len(off.misses) == 1 and off.view.suggestion.key != key and off.view.suggestion.key[0] == off.misses[0].id


def test_misses_survive_undo_and_reject_and_resume_and_replay_exactly(tmp_path):
    sess = _auto(tmp_path, method="weight-targeted")
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(5))
    sess.start(c0, None, approach=[0, 0, -1], start=c0 + [0.0, 0.0, 20.0])
    assert np.array_equal(sess.filt.starts[0], c0 + [0.0, 0.0, 20.0])

    def touch():
        for _ in range(20):
            t = sess.view.suggestion.touch
            c = world.touch(t)
            if c is not None:
                return sess.add_contact(c, approach=t.direction, start=t.start)
            sess.skip_suggestion()
        raise AssertionError("no touch found the part")

    touch()
    sess.miss(*_beside(sess.model, world.truth, c0, gap=2.0))
    touch()
    sess.miss(*_beside(sess.model, world.truth, c0, gap=2.0, side=1, sign=-1.0))
    touch()
    assert [type(r).__name__ for r in sorted([*sess.contacts, *sess.misses], key=lambda r: r.id)] == [
        "ContactRecord", "ContactRecord", "MissRecord", "ContactRecord", "MissRecord", "ContactRecord"]
    assert all(c.start is not None for c in sess.contacts) and len(sess.filt.missed) == 2

    def same(a: Session, b: Session) -> None:
        np.testing.assert_array_equal(a.filt.particles.log_weight, b.filt.particles.log_weight)
        np.testing.assert_array_equal(a.filt.particles.rotation, b.filt.particles.rotation)
        np.testing.assert_array_equal(a.view.estimate.T_robot_object, b.view.estimate.T_robot_object)

    # resume re-runs contacts and misses in their order: bit for bit
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert [m.id for m in again.misses] == [m.id for m in sess.misses]
    same(again, sess)
    # undo of the last contact keeps both misses (the saved filter would lack none here: the misses came before)
    again.undo()
    assert len(again.misses) == 2 and len(again.contacts) == 3
    # reject the second contact: re-run without it, the misses kept in their places
    second = again.contacts[1].id
    again.reject(second)
    assert len(again.misses) == 2 and second not in [c.id for c in again.contacts]
    # a fresh session fed the same sequence by hand reaches the same state
    same(_fed(tmp_path, "fresh.jsonl", again), again)
    # undo after a miss: the saved filter lacks it, so the session re-runs; the miss stays
    again.miss(*_beside(again.model, world.truth, c0, gap=3.0, side=0, sign=-1.0))
    last = again.contacts[-1].id
    again.undo()
    assert len(again.misses) == 3 and last not in [c.id for c in again.contacts]
    same(_fed(tmp_path, "replayed.jsonl", again), again)
    # the log folds to that state; the export lists the misses; the replay reproduces every logged step
    again.close()
    state = parse_log(tmp_path / "s.jsonl")
    assert [m.id for m in state.misses] == [m.id for m in again.misses]
    doc = again.export_dict()
    assert [m["id"] for m in doc["misses"]] == [m.id for m in again.misses]
    assert all("start" in c for c in doc["contacts"])
    json.dumps(doc)
    res = replay_mod.replay(tmp_path / "s.jsonl")
    compared = [s for s in res.steps if s.d_translation is not None]
    assert len(compared) == len(res.steps)
    assert max(s.d_translation for s in compared) == 0.0 and max(s.d_rotation_deg for s in compared) == 0.0


def test_a_bad_miss_is_refused_and_changes_nothing(tmp_path):
    sess = _auto(tmp_path)
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    with pytest.raises(SessionError, match="start the registration first"):
        sess.miss(c0 + [0, 0, 10], [0, 0, -1], 5.0)
    sess.start(c0, None)
    n_events = len(list(read_log(tmp_path / "s.jsonl")))
    view = sess.view
    cap = 10.0 * sess.model.scale
    for args, message in [
        ((c0 + [np.nan, 0, 0], [0, 0, -1], 5.0), "the start of a guarded move: .* not finite"),
        (("here", [0, 0, -1], 5.0), "three numbers"),
        ((c0, [0, 0, 0], 5.0), "direction: .* not a finite non-zero vector"),
        ((c0, [0, 0, -1], -1.0), r"length must be finite, in \[0, "),
        ((c0, [0, 0, -1], float("inf")), "length must be finite"),
        ((c0, [0, 0, -1], cap * 1.01), f"{cap:g}"),
        ((c0, [0, 0, -1], "far"), "length is a number"),
    ]:
        with pytest.raises(SessionError, match=message):
            sess.miss(*args)
        assert sess.view is view and not sess.misses
    assert len(list(read_log(tmp_path / "s.jsonl"))) == n_events


def test_the_free_space_setting():
    assert SessionSettings().free_space is True
    old = {k: v for k, v in SessionSettings().to_dict().items() if k != "free_space"}
    assert SessionSettings.from_dict(old).free_space is False  # a log from before it ran without
    assert SessionSettings(free_space=False).filter_config().free_space is False
    assert SessionSettings().filter_config().free_space is True


def test_switching_free_space_re_runs_the_filter_over_the_misses(tmp_path):
    sess = _auto(tmp_path, free_space=False)
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, None)
    path = _beside(sess.model, world.truth, c0, gap=1.0)
    sess.miss(*path)
    before = sess.filt.particles.weights @ _crossing(sess.filt, *path)
    sess.update_settings(free_space=True)
    after = sess.filt.particles.weights @ _crossing(sess.filt, *path)
    assert before > 0.1 and after < before / 5.0, (before, after)
    on = _auto(tmp_path, "on.jsonl")
    on.start(c0, None)
    on.miss(*path)
    np.testing.assert_array_equal(on.filt.particles.log_weight, sess.filt.particles.log_weight)


def test_an_automatic_guarded_move_that_finds_nothing_is_a_miss_with_its_free_path(tmp_path):
    """Through the simulated rig: the guarded move's start and the length it travelled free become the session's
    miss, and the path is free under the true pose; the contact after it carries its start."""
    sess = _auto(tmp_path, seed=1)
    rig = simulated_rig(sess.model, sess.scenario, seed=1, realtime=False).start()
    try:
        op = ScriptedOperator(SessionTarget(sess, "auto"), rig, seed=1)
        c0 = op.first_touch()
        sess.start(c0, None, approach=op.last_approach, start=op.last_start)
        assert np.allclose(sess.contacts[0].start[:2], c0[:2], atol=0.1) and sess.contacts[0].start[2] > c0[2]
        # beside the true part, horizontally away from it: nothing to find
        T = rig.world.T_robot_object
        v = sess.model.vertices @ T[:3, :3].T + T[:3, 3]
        start = np.array([v[:, 0].max() + 10.0, v[:, 1].mean(), v[:, 2].max() - 5.0])
        z = op.auto_height(c0)
        assert op.approach_along(start, [1.0, 0.0, 0.0], z) is None
        s0, d, length = op.last_miss
        assert np.allclose(s0, start, atol=0.05) and np.allclose(d, [1.0, 0.0, 0.0])
        ws = rig.workspace
        expected = min(2.0 * sess.model.scale, ws.hi[0] - start[0])  # clipped at the workspace wall
        assert length == pytest.approx(expected, abs=0.1)
        assert op._report_miss(s0, d, length)
        rec = sess.misses[0]
        along = rec.start + np.linspace(0.0, rec.length, 200)[:, None] * rec.direction
        assert np.all(rig.world.true_distance(along) > 0.0)
        # the next suggestion is touched, and its contact carries where its guarded move began
        contact = op.approach_along(sess.view.suggestion.touch.start, sess.view.suggestion.touch.direction, z)
        if contact is not None:
            sess.add_contact(contact, approach=op.last_approach, start=op.last_start)
            assert np.allclose(sess.contacts[-1].start, op.last_start)
            path = op.last_start + np.linspace(0.0, 1.0, 100)[:-5, None] * (contact - op.last_start)
            assert np.all(rig.world.true_distance(path) > -0.5)
    finally:
        rig.stop()


def test_automatic_approaches_start_inside_the_reach_box(tmp_path):
    sess = _auto(tmp_path, method="weight-targeted", approach="normal-wide")
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, None)
    free = sess.view.suggestion.touch.start
    lo, hi = c0 - [40.0, 40.0, 5.0], c0 + [40.0, 40.0, 60.0]
    sess.set_reach(lo, hi)
    t = sess.view.suggestion.touch
    if t.start is not None:
        assert np.all(t.start >= lo) and np.all(t.start <= hi)
    # a box that holds no approach: the suggestions fall back to vertical descents (always reachable from above)
    sess.set_reach(c0 + 500.0, c0 + 501.0)
    assert sess.view.suggestion.touch.xy_offset is not None
    sess.set_reach(None, None)
    np.testing.assert_array_equal(sess.view.suggestion.touch.start, free)
    with pytest.raises(SessionError, match="lo < hi"):
        sess.set_reach(hi, lo)


def test_a_miss_that_fails_while_computing_is_marked_failed_and_not_resumed(tmp_path):
    sess = _auto(tmp_path)
    world, _, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, None)
    before, held = sess.view, sess.filt
    real, calls = sess._missed, []

    def failing(filt, rec):
        if not calls:
            calls.append(rec.id)
            raise RuntimeError("the miss update failed (injected)")
        return real(filt, rec)

    sess._missed = failing
    path = _beside(sess.model, world.truth, c0, gap=1.0)
    with pytest.raises(RuntimeError, match="injected"):
        sess.miss(*path)
    assert not sess.misses and sess.view.estimate is before.estimate and sess.filt is held
    events = list(read_log(tmp_path / "s.jsonl"))
    assert events[-1]["event"] == "failed" and events[-1]["action"] == "miss"
    assert parse_log(tmp_path / "s.jsonl").misses == []
    sess.miss(*path)  # the next one gets a new id and counts
    assert [m.id for m in sess.misses] == [calls[0] + 1]
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert [m.id for m in again.misses] == [calls[0] + 1]
    np.testing.assert_array_equal(again.filt.particles.log_weight, sess.filt.particles.log_weight)
