"""Simulated arm + F/T sensor on the demo part: physics, and the contact error of guarded moves.

The reported contact position must carry the *configured* detection error: its depth below the true
surface (along the normal) averages the predicted overtravel ``F_on/(k cos θ) + v cos θ · delay`` and
spreads like the uniform sampling/poll phases plus the arm's position noise
(:func:`touchreg.hardware.sim.expected_overtravel`).  Tolerances are stated per assertion.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from touchreg.core.geometry import MeshModel
from touchreg.core.objects import make_demo_part
from touchreg.hardware.arm import GuardedMoveConfig, MotionArm, guarded_move
from touchreg.hardware.contact import ContactConfig
from touchreg.hardware.errors import ErrorKind, HardwareError
from touchreg.hardware.sim import SimArmConfig, SimSensorConfig, SimulatedWorld, expected_overtravel
from touchreg.hardware.wrench import ForceSensor, SensorState
from waiting import wait_for

PROBE_RADIUS = 1.5
POSITION_NOISE = 0.01  # mm, arm repeatability
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def model() -> MeshModel:
    mesh, _ = make_demo_part()
    return MeshModel(mesh, probe_radius=PROBE_RADIUS)


@pytest.fixture(scope="module")
def pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [1.0, -0.5, 30.0], degrees=True).as_matrix()
    T[:3, 3] = [400.0, -50.0, 5.0]
    return T


def surface_spots(model: MeshModel, pose: np.ndarray, rng, n: int, tilt_deg: tuple[float, float]) -> list:
    """Ball-centre contact spots (robot frame) for a vertical approach whose neighbourhood (±2 mm) is one
    plane tilted by ``tilt_deg`` from the robot's z axis; found by ray casting on the hidden truth."""
    R, b = pose[:3, :3], pose[:3, 3]
    down_o = R.T @ -UP
    spots = []
    while len(spots) < n:
        xy = rng.uniform([5, 5], [155, 115])
        o_r = R @ np.array([*xy, 60.0]) + b
        offsets = np.array([[0, 0, 0], [2, 0, 0], [-2, 0, 0], [0, 2, 0], [0, -2, 0]], float)
        origins = ((o_r + offsets) - b) @ R  # to object frame
        hits = model.raycast(origins, np.broadcast_to(down_o, origins.shape))
        if not hits.hit.all():
            continue
        normals = hits.normal @ R.T
        tilt = np.degrees(np.arccos(np.clip(normals @ UP, -1, 1)))
        if tilt_deg[0] <= tilt[0] <= tilt_deg[1] and np.allclose(normals, normals[0], atol=1e-6):
            spots.append((R @ hits.points[0] + b, normals[0]))
    return spots


def run_moves(model, pose, spots, gcfg: GuardedMoveConfig, seed: int, sensor_cfg=None):
    world = SimulatedWorld(model, pose, sensor=sensor_cfg or SimSensorConfig(),
                           arm=SimArmConfig(position_noise=POSITION_NOISE), seed=seed)
    world.sensor.start()
    depth, cos, results = [], [], []
    rng = np.random.default_rng(seed)
    for p, n in spots:
        # a random start height: the touch then happens at a random phase of the 100 Hz sample clock
        world.arm.teleport(p + rng.uniform(10.0, 12.0) * UP)
        r = guarded_move(world.arm, world.sensor, -UP, gcfg)
        assert r.ok, r.message
        depth.append(-world.true_distance(r.position)[0])
        cos.append(float(n @ UP))
        results.append(r)
    return world, np.array(depth), np.array(cos), results


def test_sim_hardware_satisfies_the_protocols(model, pose) -> None:
    world = SimulatedWorld(model, pose)
    assert isinstance(world.sensor, ForceSensor)
    assert isinstance(world.arm, MotionArm)


def test_two_speed_guarded_moves_on_the_flat_top_match_the_configured_overtravel(model, pose) -> None:
    rng = np.random.default_rng(1)
    spots = surface_spots(model, pose, rng, 30, (0.0, 3.0))
    gcfg = GuardedMoveConfig(poll_period=0.0043)
    world, depth, cos, results = run_moves(model, pose, spots, gcfg, seed=2)
    f_on = float(np.mean([r.threshold for r in results]))
    pred, spread = expected_overtravel(world.sensor_config, gcfg.contact, gcfg.fine_speed, gcfg.poll_period,
                                       float(cos.mean()), f_on)
    spread = float(np.hypot(spread, POSITION_NOISE))  # the arm reports its position with noise
    print(f"flat top, fine {gcfg.fine_speed} mm/s: depth {depth.mean():.4f} ± {depth.std(ddof=1):.4f} mm, "
          f"predicted {pred:.4f} ± {spread:.4f} mm (F_on {f_on:.2f} N, k {world.sensor_config.stiffness} N/mm)")
    se = spread / np.sqrt(len(depth))
    assert abs(depth.mean() - pred) < max(4 * se, 0.1 * pred)  # mean: 4 standard errors or 10%
    assert 0.6 * spread < depth.std(ddof=1) < 1.6 * spread  # spread: within -40% / +60%
    assert np.all(depth > 0)  # always found *inside* the surface: overtravel, never early
    # the coarse touch of the same moves was much deeper: that is why the move is two-speed
    coarse = np.array([-world.true_distance(r.coarse_position)[0] for r in results])
    assert coarse.mean() > 4 * depth.mean()


def test_single_speed_at_coarse_speed_is_worse_and_also_predicted(model, pose) -> None:
    rng = np.random.default_rng(3)
    spots = surface_spots(model, pose, rng, 15, (0.0, 3.0))
    gcfg = GuardedMoveConfig(two_speed=False, fine_speed=10.0, poll_period=0.0043, back_off=1.0)
    world, depth, cos, results = run_moves(model, pose, spots, gcfg, seed=4)
    pred, spread = expected_overtravel(world.sensor_config, gcfg.contact, 10.0, gcfg.poll_period,
                                       float(cos.mean()), results[0].threshold)
    spread = float(np.hypot(spread, POSITION_NOISE))
    print(f"flat top, single speed 10 mm/s: depth {depth.mean():.4f} ± {depth.std(ddof=1):.4f} mm, "
          f"predicted {pred:.4f} ± {spread:.4f} mm")
    assert abs(depth.mean() - pred) < max(4 * spread / np.sqrt(len(depth)), 0.1 * pred)
    assert 0.6 * spread < depth.std(ddof=1) < 1.6 * spread


def test_inclined_planes_error_along_the_normal_and_force_direction(model, pose) -> None:
    """Vertical approach onto the 25-45° planes: depth F_on/(k cos θ) + v cos θ·delay; force along n."""
    rng = np.random.default_rng(5)
    spots = surface_spots(model, pose, rng, 15, (25.0, 45.0))
    gcfg = GuardedMoveConfig(poll_period=0.0043)
    world, depth, cos, results = run_moves(model, pose, spots, gcfg, seed=6)
    preds = np.array([expected_overtravel(world.sensor_config, gcfg.contact, gcfg.fine_speed, gcfg.poll_period,
                                          c, r.threshold)[0] for c, r in zip(cos, results, strict=True)])
    print(f"inclined planes (cos θ {cos.min():.2f}-{cos.max():.2f}): depth {depth.mean():.4f} mm, "
          f"predicted {preds.mean():.4f} mm, residual std {np.std(depth - preds):.4f} mm")
    resid = depth - preds
    assert abs(resid.mean()) < max(4 * resid.std(ddof=1) / np.sqrt(len(resid)), 0.1 * preds.mean())
    for (_, n), r in zip(spots, results, strict=True):
        f = r.onset.wrench[:3]
        ang = np.degrees(np.arccos(f @ n / np.linalg.norm(f)))
        assert ang < 10.0  # onset force (≈0.6 N, noise 0.05 N per axis) points along the outward normal


def test_sensor_noise_rate_bias_drift_and_spring_force(model, pose) -> None:
    cfg = SimSensorConfig(drift_walk=0.0)
    world = SimulatedWorld(model, pose, sensor=cfg, seed=7)
    s = world.sensor
    s.start()
    world.arm.teleport(pose[:3, :3] @ [80.0, 20.0, 80.0] + pose[:3, 3])  # far above the part
    world.step(10.0)
    seq, t, v = s.arrays_since(0, raw=True)
    assert len(seq) == pytest.approx(1000, abs=2)  # 100 Hz
    assert np.median(np.diff(t)) == pytest.approx(0.01, abs=1e-3)
    assert np.all(np.diff(t) > 0)
    bias_mid = np.array(cfg.bias_force) + np.array(cfg.drift_rate) * 5.0
    np.testing.assert_allclose(v[:, :3].mean(0), bias_mid, atol=4 * cfg.noise_force / np.sqrt(len(v)) + 1e-3)
    np.testing.assert_allclose((v[:, :3] - np.outer(t - t[0], cfg.drift_rate)).std(0), cfg.noise_force, rtol=0.1)
    # press the tip 0.2 mm into the block top: F = k · 0.2 along the outward normal (robot frame)
    top = surface_spots(model, pose, np.random.default_rng(0), 1, (0.0, 3.0))[0]
    p, n = top
    world.arm.teleport(p - 0.2 * n)
    after = s.last_seq
    world.step(2.0)
    _, t2, v2 = s.arrays_since(after + 5, raw=True)
    bias = np.array(cfg.bias_force) + np.outer(t2 - cfg.latency - world.t_start, cfg.drift_rate)
    f = (v2[:, :3] - bias).mean(0)
    np.testing.assert_allclose(f, cfg.stiffness * 0.2 * n, atol=0.03)
    torque = (v2[:, 3:] - np.array(cfg.bias_torque)).mean(0)
    np.testing.assert_allclose(torque, np.cross([0, 0, -cfg.probe_length_m], f), atol=0.003)


def test_latency_delays_delivery(model, pose) -> None:
    cfg = SimSensorConfig(latency=0.05, latency_jitter=0.0)
    world = SimulatedWorld(model, pose, sensor=cfg)
    world.sensor.start()
    world.step(0.055)
    assert world.sensor.last_seq == 0  # measured at 0.01 s, arrives at 0.06 s
    world.step(0.01)
    assert world.sensor.last_seq == 1 and world.sensor.latest().t == pytest.approx(0.06)


def test_bias_and_read_advance_the_simulated_clock(model, pose) -> None:
    world = SimulatedWorld(model, pose)
    s = world.sensor
    s.start()
    b = s.bias(n=50)
    assert world.time == pytest.approx(0.5 + world.sensor_config.latency, abs=0.05)
    np.testing.assert_allclose(b[:3], world.sensor_config.bias_force, atol=0.05)
    w = s.read(timeout=1.0)
    assert w.seq == 51 and np.linalg.norm(w.force) < 0.3  # tared


def test_aborts_no_contact_overforce_and_stale(model, pose) -> None:
    world = SimulatedWorld(model, pose, seed=8)
    world.sensor.start()
    top = surface_spots(model, pose, np.random.default_rng(2), 1, (0.0, 3.0))[0][0]
    world.arm.teleport(top + 20 * UP)
    r = guarded_move(world.arm, world.sensor, -UP, GuardedMoveConfig(max_travel=10.0))
    assert not r.ok and r.reason == "no_contact" and "within 10" in r.message
    world.arm.teleport(top + 2 * UP)
    hard = GuardedMoveConfig(coarse_speed=50.0, contact=ContactConfig(f_max=1.0))
    r = guarded_move(world.arm, world.sensor, -UP, hard)
    assert not r.ok and r.reason == "overforce" and not world.arm.is_moving()
    assert world.true_distance(world.arm.true_tip_position())[0] > 0.3  # backed off: the probe is unloaded
    world.arm.teleport(top + 5 * UP)
    world.sensor.inject_fault("stall")
    r = guarded_move(world.arm, world.sensor, -UP)
    assert not r.ok and r.reason == "sensor" and "check the sensor" in r.message
    assert world.sensor.state is SensorState.STALLED
    world.sensor.inject_fault(None)
    assert world.sensor.state is SensorState.STREAMING
    # stall in the middle of an approach: the detector's stale check stops the arm
    world.arm.teleport(top + 5 * UP)
    world.step(0.6)
    from touchreg.hardware.arm import _Abort, _approach, _bias  # the approach step on its own
    from touchreg.hardware.contact import ContactDetector
    det = ContactDetector(ContactConfig())
    _bias(world.sensor, det, world, GuardedMoveConfig())
    world.sensor.inject_fault("disconnect")
    with pytest.raises(_Abort) as ab:
        _approach(world.arm, world.sensor, det, -UP, 1.0, 4.0, world, GuardedMoveConfig())
    assert ab.value.reason == "stale" and not world.arm.is_moving()
    assert world.true_distance(world.arm.true_tip_position())[0] > 4.0  # stopped within ~0.1 mm of travel


def test_a_late_host_is_stopped_by_the_arm_and_without_that_is_an_overforce(model, pose) -> None:
    """A host that polls the sensor late (here every 0.25 s, at 20 units/s onto a 20 N/unit contact) would stop
    the coarse approach only after the force passed the detector's 40 N limit. With the arm's own stop on force
    (``controller_stop_force``, 30 N) the move ends there and the touch completes; without it, that is reported
    as the overforce it was and the probe is unloaded (it was reported as stale data, and the arm stayed, still
    pressing)."""
    late = GuardedMoveConfig(coarse_speed=20.0, poll_period=0.25)
    top = surface_spots(model, pose, np.random.default_rng(2), 1, (0.0, 3.0))[0][0]
    results = {}
    for guard in (None, 30.0):  # the same world twice: the same samples, the same late polls
        world = SimulatedWorld(model, pose, seed=8)
        world.sensor.start()
        world.arm.teleport(top + 3 * UP)
        r = guarded_move(world.arm, world.sensor, -UP, dataclasses.replace(late, controller_stop_force=guard))
        world.step(0.2)
        results[guard] = (r, world.true_distance(world.arm.true_tip_position())[0])
    r, clearance = results[None]
    assert not r.ok and r.reason == "overforce", (r.reason, r.message)
    assert "before the arm stopped after the coarse contact" in r.message and "limit 40 N" in r.message
    assert clearance > 0.3  # backed off: the probe is unloaded
    r, _ = results[30.0]
    assert r.ok, (r.reason, r.message)
    assert r.peak_force < 40.0


def test_the_arms_stop_on_force_ends_the_move_at_the_first_sample_over_it(model, pose) -> None:
    world = SimulatedWorld(model, pose, seed=8)
    world.sensor.start()
    top = surface_spots(model, pose, np.random.default_rng(2), 1, (0.0, 3.0))[0][0]
    world.arm.teleport(top + 1 * UP)
    world.arm.start_move(-5 * UP, 20.0, stop_force=30.0)
    world.step(1.0)  # one late look, as a starved host gets
    assert world.arm.force_stopped and not world.arm.is_moving()
    f = np.linalg.norm(world.contact_force(world.arm.true_tip_position()[None]), axis=1)[0]
    # stopped at the first 100 Hz sample over 30 N: at most one sample period (0.2 units, 4 N) past it
    assert 30.0 < f < 34.5, f


def test_protective_stop_without_a_guard(model, pose) -> None:
    world = SimulatedWorld(model, pose, arm=SimArmConfig(protective_stop_force=100.0))
    world.sensor.start()
    top = surface_spots(model, pose, np.random.default_rng(3), 1, (0.0, 3.0))[0][0]
    world.arm.teleport(top + 1 * UP)
    with pytest.raises(HardwareError, match="protective stop") as err:
        world.arm.move_relative(-20 * UP, 20.0)  # an unguarded jog into the part
    assert err.value.kind is ErrorKind.ARM
    assert world.arm.protective_stop and not world.arm.is_moving()
    depth = -world.true_distance(world.arm.true_tip_position())[0]
    # the controller sees 100 N (spring + the 2 N tool bias) and stops within one sample (0.2 mm)
    assert (100.0 - 3.0) / 20.0 <= depth < 100.0 / 20.0 + 0.3


def test_realtime_mode_streams_and_guarded_move_works(model, pose) -> None:
    world = SimulatedWorld(model, pose, realtime=True, seed=9)
    try:
        world.sensor.start()
        wait_for(lambda: world.sensor.health().frames >= 15, what="15 frames from the simulated sensor")
        h = world.sensor.health()
        assert h.state is SensorState.STREAMING and 60 < h.rate_hz < 140 and h.frames >= 15
        top = surface_spots(model, pose, np.random.default_rng(4), 1, (0.0, 3.0))[0][0]
        world.arm.teleport(top + 1.0 * UP)
        # stale after 2 s, not 0.1: a loaded machine starves the real-time sensor thread that long (stale data
        # detection has its own tests); this one is about streaming in real time and the move working
        cfg = GuardedMoveConfig(coarse_speed=20.0, fine_speed=2.0, retract=0.5, back_off=None,
                                contact=ContactConfig(stale_timeout=2.0))
        r = guarded_move(world.arm, world.sensor, -UP, cfg)
        assert r.ok, r.message
        depth = -world.true_distance(r.position)[0]
        # past the surface, and within what the detector guarantees whatever the threads' timing: a force over its
        # f_max is an overforce, not a contact (how deep a timely detection lands is the stepped tests' business: in
        # real time on a loaded machine the sensor thread runs late, 0.306 at 2 units/s seen at load 8)
        assert 0.0 < depth < cfg.contact.f_max / world.sensor_config.stiffness
    finally:
        world.stop()
