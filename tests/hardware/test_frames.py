"""Sensor frame -> robot frame with a turned wrist: the simulated sensor measures in its own frame.

The part is a slab whose top face is tilted 35 deg about y (normal n = (sin 35, 0, cos 35)), so the
contact force has a horizontal part and a wrist turn about z changes where it points in the sensor frame.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from touchreg.core.geometry import MeshModel
from touchreg.hardware.arm import GuardedMoveConfig, ManualArm, OrientedArm, guarded_move
from touchreg.hardware.contact import ContactConfig, ContactDetector, ContactEventKind, DetectorState
from touchreg.hardware.errors import HardwareError
from touchreg.hardware.frames import RobotFrameSensor, ToolLoad, is_rotation, parse_rotation, rotation_about
from touchreg.hardware.sim import SimArmConfig, SimSensorConfig, SimulatedWorld
from touchreg.hardware.wrench import ForceSensor, wrenches_to_array
from waiting import wait_for

TILT = 35.0
NORMAL = np.array([np.sin(np.radians(TILT)), 0.0, np.cos(np.radians(TILT))])
DOWN = np.array([0.0, 0.0, -1.0])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.fixture(scope="module")
def model() -> MeshModel:
    return MeshModel(trimesh.creation.box(extents=(200.0, 200.0, 40.0)), probe_radius=1.5)


def make_world(model: MeshModel, sensor: SimSensorConfig | None = None, seed: int = 0) -> SimulatedWorld:
    T = np.eye(4)
    T[:3, :3] = rotation_about("y", TILT)
    top = T[:3, :3] @ np.array([0.0, 0.0, 20.0])  # centre of the top face, robot frame
    return SimulatedWorld(model, T, sensor=sensor, arm=SimArmConfig(position_noise=0.0),
                          start_position=(top[0], 0.0, top[2] + 6.0), seed=seed)


def mean_wrench(sensor: ForceSensor, world: SimulatedWorld, n: int = 40) -> np.ndarray:
    start = sensor.last_seq
    while sensor.last_seq - start < n:
        world.step(0.01)
    _, _, v = wrenches_to_array(sensor.samples_since(start, raw=True)[:n])
    return v.mean(axis=0)


# -- rotations ----------------------------------------------------------------------------------------------
def test_parse_rotation_forms_against_scipy() -> None:
    def rot(seq: str, angles) -> np.ndarray:
        return Rotation.from_euler(seq, angles, degrees=True).as_matrix()

    np.testing.assert_allclose(parse_rotation("rz=90"), rot("z", 90), atol=1e-12)
    np.testing.assert_allclose(parse_rotation("rz=90") @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(parse_rotation("rx=180, rz=90"), rot("XZ", [180, 90]), atol=1e-12)  # intrinsic
    np.testing.assert_allclose(parse_rotation("10,20,30"), rot("xyz", [10, 20, 30]), atol=1e-12)  # fixed-axis RPY
    np.testing.assert_allclose(parse_rotation("rotvec=0.1,-0.2,0.3"),
                               Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), atol=1e-12)
    for ident in ("", None, "none", "0", "rotvec=0,0,0"):
        np.testing.assert_allclose(parse_rotation(ident), np.eye(3), atol=0)
    for bad in ("rq=3", "rz=", "1,2", "rotvec=1,2", "rz=90;rx=1", "x=90"):
        with pytest.raises(ValueError, match="mount rotation is"):
            parse_rotation(bad)
    assert all(is_rotation(parse_rotation(t)) for t in ("rz=33", "1,2,3", "rotvec=1,1,1"))


def test_arms_report_their_orientation() -> None:
    assert isinstance(ManualArm(), OrientedArm)
    np.testing.assert_array_equal(ManualArm().tcp_rotation(), np.eye(3))
    world = SimulatedWorld(MeshModel(trimesh.creation.box(extents=(10, 10, 10))), np.eye(4))
    assert isinstance(world.arm, OrientedArm)
    R = rotation_about("x", 60)
    world.arm.set_tcp_rotation(R)
    np.testing.assert_allclose(world.arm.tcp_rotation(), R)
    with pytest.raises(HardwareError):
        world.arm.set_tcp_rotation(np.diag([1.0, 1.0, -1.0]))


# -- a contact along -z robot at turned wrists ---------------------------------------------------------
CASES = {"wrist 0": ("none", "none"), "wrist rz=90": ("rz=90", "none"), "wrist rz=180": ("rz=180", "none"),
         "wrist rx=60": ("rx=60", "none"), "mount rz=90": ("none", "rz=90"), "both": ("rx=60", "rz=90")}


@pytest.mark.parametrize("case", list(CASES))
def test_contact_along_minus_z_at_a_turned_wrist(model: MeshModel, case: str) -> None:
    wrist_text, mount_text = CASES[case]
    wrist, mount = parse_rotation(wrist_text), parse_rotation(mount_text)
    world = make_world(model, SimSensorConfig(mount_rotation=tuple(map(tuple, mount))))
    world.arm.set_tcp_rotation(wrist)
    world.sensor.start()
    corrected = RobotFrameSensor.for_arm(world.sensor, world.arm, mount_text)
    rest_robot, rest_sensor = mean_wrench(corrected, world), mean_wrench(world.sensor, world)

    # the real path: a two-speed guarded move along -z robot, the detector fed robot-frame wrenches
    res = guarded_move(world.arm, corrected, DOWN, GuardedMoveConfig())
    assert res.ok, res.message
    depth = float(world.true_distance(res.position)[0])
    assert -0.15 < depth < 0.0, depth  # at the surface (defaults: ~0.05 below it, hardware/README.md)

    # press 0.3 below the contact and read the force the surface exerts: along its normal, robot frame
    world.arm.move_relative(DOWN * (0.5 + 0.3), 1.0)
    f_robot = (mean_wrench(corrected, world) - rest_robot)[:3]
    f_sensor = (mean_wrench(world.sensor, world) - rest_sensor)[:3]  # what an uncorrected reader sees
    err_corrected, err_raw = angle_deg(f_robot, NORMAL), angle_deg(f_sensor, NORMAL)
    R_rs = wrist @ mount
    predicted_raw = angle_deg(R_rs.T @ NORMAL, NORMAL)  # the uncorrected force is the normal in sensor axes
    print(f"{case}: |F| {np.linalg.norm(f_robot):.2f} N, direction error corrected {err_corrected:.2f} deg, "
          f"uncorrected {err_raw:.2f} deg (predicted {predicted_raw:.2f}), depth {depth:.3f}")
    assert np.linalg.norm(f_robot) > 4.0
    assert err_corrected < 2.0
    assert -(f_robot @ DOWN) > 0.8 * np.linalg.norm(f_robot)  # pushes back against the approach
    assert abs(err_raw - predicted_raw) < 2.0
    if case == "wrist 0":
        assert err_raw < 2.0  # sensor frame = robot frame: nothing to correct
    else:
        assert err_raw > 40.0  # without the frame correction the force points elsewhere


def test_without_the_correction_a_turned_sensor_misses_the_contact(model: MeshModel) -> None:
    """rx=180 (sensor upside down): the uncorrected projection on -z has the wrong sign — the detector fed
    sensor-frame values never fires; fed robot-frame values it does."""
    for corrected_feed in (True, False):
        world = make_world(model)
        world.arm.set_tcp_rotation(parse_rotation("rx=180"))
        world.sensor.start()
        feed = RobotFrameSensor.for_arm(world.sensor, world.arm) if corrected_feed else world.sensor
        res = guarded_move(world.arm, feed, DOWN, GuardedMoveConfig(max_travel=20.0))
        if corrected_feed:
            assert res.ok and -0.15 < float(world.true_distance(res.position)[0]) < 0.0
        else:
            assert not res.ok and res.reason in ("no_contact", "overforce")


# -- tare, then turn the wrist ---------------------------------------------------------------------------
TOOL = ToolLoad(0.5, (0.0, 0.0, -0.05))


def _turn_after_tare(model: MeshModel, variant: str) -> tuple[list, np.ndarray]:
    """Tare (variant-dependent) with the probe free at wrist 0, arm the magnitude detector (as the app's
    monitor), turn the wrist 60 deg about x over 1 s, watch 1 s more.  Returns (events, force change in robot axes)."""
    world = make_world(model, SimSensorConfig(tool_mass_kg=TOOL.mass_kg, tool_com_m=TOOL.com_m,
                                              drift_walk=0.0, drift_rate=(0.0, 0.0, 0.0)))
    world.sensor.start()
    sensor = RobotFrameSensor.for_arm(world.sensor, world.arm, tool=TOOL if variant == "tare+tool" else None)
    if variant != "none":
        sensor.tare(50)
    det = ContactDetector(ContactConfig(direction=None, drift_tau=None, stale_timeout=1.0))
    det.skip_to(sensor.last_seq)
    while det.state is DetectorState.BIASING:
        world.step(0.01)
        det.poll(sensor)
    before = mean_wrench(sensor, world)
    events = []
    for k in range(1, 201):  # 60 deg in 1 s, a brisk wrist turn (an instant turn would mis-rotate the
        if k <= 100:         # ~15 ms of samples in flight: the orientation is read when they are converted)
            world.arm.set_tcp_rotation(rotation_about("x", 0.6 * k))
        world.step(0.01)
        events += det.poll(sensor)
    return [e for e in events if e.kind is ContactEventKind.ONSET], mean_wrench(sensor, world) - before


def test_tare_then_turn_makes_no_fake_contact(model: MeshModel) -> None:
    onsets, change = _turn_after_tare(model, "tare+tool")
    print("tare + tool model: force change after a 60 deg turn", np.round(change[:3], 3))
    assert not onsets and np.linalg.norm(change[:3]) < 0.1


def test_without_the_tool_model_or_the_sensor_frame_tare_the_turn_looks_like_a_contact(model: MeshModel) -> None:
    # tare in the sensor frame but the tool weight unmodelled: 2 m g sin(30 deg) = 4.90 N appears
    onsets, change = _turn_after_tare(model, "tare")
    print("tare only:", np.round(change[:3], 3), np.linalg.norm(change[:3]))
    assert onsets and abs(np.linalg.norm(change[:3]) - 2 * 0.5 * 9.80665 * np.sin(np.radians(30))) < 0.15
    # no sensor-frame tare: the sensor's own offset b_s turns with the wrist, |(R - I) b_s| = 2.02 N
    onsets, change = _turn_after_tare(model, "none")
    b = np.array(SimSensorConfig().bias_force)
    expected = np.linalg.norm((rotation_about("x", 60) - np.eye(3)) @ b)
    print("no tare:", np.round(change[:3], 3), np.linalg.norm(change[:3]), "expected", expected)
    assert onsets and abs(np.linalg.norm(change[:3]) - expected) < 0.15


# -- the --ft-mount flag -------------------------------------------------------------------------------------
def test_mount_rotation_from_the_flag() -> None:
    from touchreg.app.rig import frame_sensor, hardware_rig

    rig = hardware_rig("netft:fake", "manual", realtime=False, ft_mount="rz=90")
    try:
        assert isinstance(rig.sensor, RobotFrameSensor) and isinstance(rig.sensor, ForceSensor)
        np.testing.assert_allclose(rig.sensor.mount, parse_rotation("rz=90"), atol=1e-12)
        rig.start()
        inner = rig.sensor.sensor
        wait_for(lambda: inner.last_seq >= 20, what="20 readings from the fake Net F/T")
        seq = inner.last_seq - 10
        raw = inner.samples_since(seq, raw=True)
        robot = rig.sensor.samples_since(seq)
        _, s_raw, v_raw = wrenches_to_array(raw[:10])
        _, s_rob, v_rob = wrenches_to_array(robot[:10])
        np.testing.assert_array_equal(s_raw, s_rob)
        Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(v_rob[:, :3], v_raw[:, :3] @ Rz.T, atol=1e-12)  # (fx, fy) -> (-fy, fx)
        np.testing.assert_allclose(v_rob[:, 3:], v_raw[:, 3:] @ Rz.T, atol=1e-12)
        assert rig.description.startswith("Net F/T on 127.0.0.1:")
    finally:
        rig.stop()
    with pytest.raises(HardwareError, match="--ft-mount: bad rotation 'rq=3'"):
        frame_sensor(None, ManualArm(), "rq=3")
