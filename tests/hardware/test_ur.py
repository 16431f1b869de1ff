"""The UR adapter (hardware/ur.py) against the fake controller (hardware/fake_ur.py) on loopback sockets.

The fake serves the real RTDE byte protocol and runs the URScript the adapter sends on a SimulatedWorld,
so motion, contact and force are the simulation's.  Every wait polls a condition with a generous deadline
(the machine is loaded); latencies are asserted against those deadlines, not measured.
"""

from __future__ import annotations

import dataclasses
import re
import socket
import struct
import threading
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from touchreg.core.geometry import MeshModel
from touchreg.core.objects import make_demo_part
from touchreg.hardware.arm import GuardedMoveConfig, MotionArm, guarded_move
from touchreg.hardware.contact import ContactConfig
from touchreg.hardware.errors import ErrorKind, HardwareError
from touchreg.hardware.fake_ur import FakeURController, ScriptError, compile_program, parse_statement, split_program
from touchreg.hardware.sim import SimulatedWorld
from touchreg.hardware.ur import (
    ArmState,
    FrameReader,
    PackageType,
    RTDEProtocolError,
    URArm,
    URConfig,
    URConnection,
    URForceSensor,
    decode_values,
    encode_values,
    guarded_program,
    pack_package,
    parse_ur_spec,
)
from touchreg.hardware.wrench import ForceSensor, SensorState
from waiting import wait_for

DEADLINE = 30.0  # s: every wait for a condition (loaded machine)
# The guarded moves' detector: stale after 2 s without a sample instead of 0.1 s. The fake, the adapter and
# the test share one Python process on a machine seen at load 20-40, where a thread waited >0.5 s for its turn.
STALE = 2.0
GUARD = GuardedMoveConfig(coarse_speed=10.0, contact=ContactConfig(stale_timeout=STALE))
TCP = (0.0, 0.0, 0.12)  # ball centre 120 mm along the tool z axis (the fake's tool)
T_PART = np.eye(4)
T_PART[:3, 3] = [400.0, -50.0, 5.0]
XY = np.array([520.0, -20.0])  # above a flat part of the demo part's top (object x, y = 120, 30)
TOP = 36.5  # ball-centre z touching the top there (object z 30 + 5 + probe radius 1.5)


@pytest.fixture(scope="module")
def model() -> MeshModel:
    mesh, _ = make_demo_part()
    m = MeshModel(mesh, probe_radius=1.5)
    m.query(np.zeros((1, 3)))  # compile the kernels once, before any fake serves
    return m


class Cell:
    def __init__(self, model: MeshModel, z: float = 120.0, series: str = "e", xy=XY, T=T_PART, start=None,
                 **cfg) -> None:
        start = [*xy, z] if start is None else start
        self.world = SimulatedWorld(model, T, start_position=start, realtime=True)
        self.fake = FakeURController(self.world, series=series, tcp_offset=TCP).start()
        kw = dict(rtde_port=self.fake.rtde_port, script_port=self.fake.script_port, tcp=TCP, deadline=1.0)
        kw.update(cfg)
        self.config = URConfig("127.0.0.1", **kw)
        self.arm = URArm(self.config).start()
        self.sensor = URForceSensor(self.config)
        self.sensor.start()

    def close(self) -> None:
        self.arm.close()
        self.sensor.stop()
        self.fake.stop()

    def moving_fast(self) -> bool:
        return self.fake.speed_mm_s() > 1.0


@pytest.fixture
def cell(model):
    c = Cell(model)
    yield c
    c.close()


# -- wire format ----------------------------------------------------------------------------------------
def test_package_bytes_follow_the_rtde_framing():
    # protocol version request: size 5 (header included), 'V', uint16 2, all big-endian
    assert pack_package(PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x00\x05V\x00\x02"
    types = ["DOUBLE", "INT32", "VECTOR6D", "UINT32"]
    vals = [1.5, -3, (1, 2, 3, 4, 5, 6), 7]
    data = encode_values(types, vals)
    assert data[:8] == struct.pack(">d", 1.5) and data[8:12] == b"\xff\xff\xff\xfd" and len(data) == 8 + 4 + 48 + 4
    assert decode_values(types, data) == [1.5, -3, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0), 7]
    with pytest.raises(RTDEProtocolError, match="needs 64"):
        decode_values(types, data[:-1])
    # a package split anywhere comes out whole, once
    stream = pack_package(PackageType.DATA_PACKAGE, b"\x01" + data) + pack_package(PackageType.START, b"\x01")
    r = FrameReader()
    got = [p for i in range(len(stream)) for p in r.feed(stream[i:i + 1])]
    assert got == [(PackageType.DATA_PACKAGE, b"\x01" + data), (PackageType.START, b"\x01")]


@pytest.mark.parametrize("junk", [b"\x00\x01U", b"\x00\x05Z\x00\x00", b"\xff\xff\xff\xff", b"HTTP/1.1 200"])
def test_short_or_unknown_frames_are_a_protocol_error(junk):
    with pytest.raises(RTDEProtocolError, match="not an RTDE package"):
        FrameReader().feed(junk)


def test_spec_parsing():
    host, kw = parse_ur_spec("ur:192.168.1.10?tcp=0,0,0.12&hz=500&fsign=-1")
    assert host == "192.168.1.10" and kw == {"tcp": (0.0, 0.0, 0.12), "frequency": 500.0, "force_sign": -1.0}
    assert parse_ur_spec("ur:robot.local") == ("robot.local", {})
    assert parse_ur_spec("ur:h?stop_accel=3") == ("h", {"stop_force_accel": 3.0})
    for bad, msg in (("ur:", "no host"), ("ur:h?tcp=0,0,120", "metres"), ("ur:h?speed=3", "unknown option"),
                     ("ur:h?hz=-1", "positive"), ("ur:h?tcp=1,2", "three")):
        with pytest.raises(HardwareError, match=msg):
            parse_ur_spec(bad)


def test_fake_script_parser():
    assert parse_statement("movel(pose_add(get_actual_tcp_pose(), p[0.001,0,-2e-3,0,0,0]), a=0.5, v=0.01)") == (
        "movel", [("call", "pose_add", [("call", "get_actual_tcp_pose", [], {}),
                                        ("pose", [0.001, 0.0, -0.002, 0.0, 0.0, 0.0])], {})], {"a": 0.5, "v": 0.01})
    assert split_program("def f():\n  stopl(0.5)  # stop\nend\nstopl(1)\n") == [["stopl(0.5)"], ["stopl(1)"]]


# -- handshake, positions ------------------------------------------------------------------------------------
def test_handshake_and_recipe(cell):
    hs = cell.fake.handshakes
    assert len(hs) == 1 and hs[0]["protocol"] == 2 and hs[0]["frequency"] == 125.0
    assert {"timestamp", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "robot_mode", "safety_mode",
            "safety_status", "runtime_state"} == set(hs[0]["names"])
    conn = cell.arm.conn
    assert conn is cell.sensor.conn  # one RTDE stream for the arm and the sensor of one host
    assert conn.version == cell.fake.version and conn.e_series
    assert dict(zip(conn.names, conn.types, strict=True))["actual_TCP_pose"] == "VECTOR6D"
    assert cell.fake.rtde_connections == 1
    assert wait_for(lambda: cell.sensor.health().rate_hz > 60)  # 125 Hz nominal
    assert cell.sensor.state is SensorState.STREAMING and isinstance(cell.sensor, ForceSensor)
    assert isinstance(cell.arm, MotionArm) and cell.arm.state is ArmState.READY


def test_cb3_handshake_drops_outputs_it_lacks(model):
    c = Cell(model, series="cb3", frequency=500.0)
    try:
        hs = c.fake.handshakes
        assert len(hs) == 2 and "safety_status" in hs[0]["names"] and "safety_status" not in hs[1]["names"]
        assert hs[1]["frequency"] == 125.0  # clamped to what a CB3 streams
        assert not c.arm.conn.e_series and c.arm.conn.has_force
        assert wait_for(lambda: c.arm.state is ArmState.READY)
    finally:
        c.close()


def test_tip_position_in_mm_matches_the_fake(cell):
    assert np.allclose(cell.arm.tip_position(), cell.fake.ball_mm(), atol=1e-6)
    R = cell.arm.tcp_rotation()
    assert np.allclose(R, Rotation.from_rotvec(cell.fake.rotvec).as_matrix(), atol=1e-9)
    # the TCP reported on the wire is 120 mm *above* the ball (tool z points down): the offset went through R
    assert np.allclose(cell.fake.tcp_pose()[:3] * 1000 - cell.fake.ball_mm(), [0, 0, 120.0], atol=1e-6)
    start = cell.arm.tip_position()
    cell.arm.move_relative(np.array([10.0, -4.0, 5.0]), 25.0)
    assert np.allclose(cell.arm.tip_position(), start + [10.0, -4.0, 5.0], atol=0.01)
    assert np.allclose(cell.arm.tip_position(), cell.fake.ball_mm(), atol=0.01)
    cell.arm.move_to(start, 50.0)
    assert np.allclose(cell.fake.ball_mm(), start, atol=0.01)
    assert not cell.arm.is_moving() and cell.fake.speed_mm_s() == 0.0
    assert cell.fake.errors == []
    assert cell.fake.statements[0][0] == "movel"


def test_motion_is_bounded(cell):
    with pytest.raises(HardwareError, match="refused"):
        cell.arm.start_move(np.array([0.0, 0.0, 1200.0]), 10.0)
    with pytest.raises(HardwareError, match="bad move"):
        cell.arm.start_move(np.array([0.0, np.nan, 1.0]), 10.0)
    n = len(cell.fake.statements)
    cell.arm.start_move(np.array([0.0, 0.0, 200.0]), 5000.0)  # clamped to max_speed (100 mm/s): 2 s up
    assert wait_for(cell.moving_fast, step=0.005)
    assert cell.fake.speed_mm_s() == pytest.approx(100.0)
    assert wait_for(lambda: not cell.arm.is_moving())
    moves = [kw for name, _, kw in cell.fake.statements[n:] if name == "movel"]
    assert len(moves) == 1 and float(moves[0]["v"]) == pytest.approx(0.1)  # what the arm was told: 0.1 m/s


# -- contact -------------------------------------------------------------------------------------------------
def test_guarded_two_speed_move_stops_on_contact(model):
    c = Cell(model, z=TOP + 8.0)
    try:
        res = guarded_move(c.arm, c.sensor, [0.0, 0.0, -1.0], dataclasses.replace(GUARD, max_travel=20.0))
        assert res.ok, res.message
        depth = -float(c.world.true_distance(res.position)[0])
        # The reported tip lies inside the surface by the force threshold over the stiffness (0.5 N /
        # 20 N/mm = 0.025 mm) plus the fine speed (1 mm/s) times the detection delay: a 125 Hz sample, two
        # for the debounce, the 5 ms poll, plus scheduling (allowed: 200 ms on a loaded machine).
        assert 0.0 < depth < res.threshold / 20.0 + 1.0 * (0.024 + 0.005 + 0.2), depth
        assert abs(res.position[2] - TOP) < 0.3
        # backed off by 0.5 mm and at rest: the fake reports zero speed and no force
        assert wait_for(lambda: not c.arm.is_moving())
        assert c.fake.speed_mm_s() == 0.0 and np.linalg.norm(c.fake.contact_force()) == 0.0
        # 0.5 mm above where it stopped, which is a little below where it was read (it moved on at 1 mm/s
        # until the stopl ran: allowed 200 ms)
        assert res.position[2] + 0.5 - 0.2 < c.arm.tip_position()[2] < res.position[2] + 0.5 + 0.01
        # the sensor saw the contact in the base frame: the part pushed up (+z) on the probe
        peak = max(w.fz for w in c.sensor.samples_since(0, raw=True))
        assert peak > c.fake.force_bias[2] + res.threshold
    finally:
        c.close()


def test_pressing_gives_the_contact_force_in_the_base_frame(model):
    c = Cell(model, z=TOP + 1.0)
    try:
        c.arm.move_relative(np.array([0.0, 0.0, -1.2]), 1.0)  # 0.2 mm into the top: 4 N at 20 N/mm
        assert wait_for(lambda: c.sensor.latest(raw=True).fz > 3.0)
        seq = c.sensor.last_seq
        assert wait_for(lambda: c.sensor.last_seq > seq + 30)
        f = np.mean([w.force for w in c.sensor.samples_since(seq, raw=True)], axis=0) - c.fake.force_bias
        assert np.allclose(f, [0.0, 0.0, 0.2 * 20.0], atol=0.1)
    finally:
        c.close()


# -- faults --------------------------------------------------------------------------------------------------
def _start_free_move(cell: Cell) -> None:
    cell.arm.start_move(np.array([60.0, 0.0, 0.0]), 10.0)  # 6 s through free space above the part
    assert wait_for(cell.moving_fast, step=0.005) and wait_for(lambda: cell.arm.state is ArmState.MOVING)


def _fault_seen(cell: Cell, state: ArmState) -> float:
    """Seconds from now until the arm shows ``state``."""
    t0 = time.monotonic()
    assert wait_for(lambda: cell.arm.state is state), cell.arm.state
    return time.monotonic() - t0


def test_protective_stop_mid_guarded_move(model):
    c = Cell(model)  # 78 mm above the top: the coarse phase takes ~8 s
    try:
        out: dict = {}

        def run():
            try:
                out["result"] = guarded_move(c.arm, c.sensor, [0, 0, -1], dataclasses.replace(GUARD, max_travel=100.0))
            except HardwareError as exc:
                out["error"] = exc

        th = threading.Thread(target=run)
        th.start()
        assert wait_for(c.moving_fast, step=0.005)
        c.fake.protective_stop()
        assert _fault_seen(c, ArmState.PROTECTIVE_STOP) < DEADLINE
        th.join(DEADLINE)
        assert not th.is_alive()
        err = out.get("error")
        assert err is not None and err.kind is ErrorKind.ARM and "protective stop" in str(err), out
        assert c.fake.speed_mm_s() == 0.0
        with pytest.raises(HardwareError, match="protective stop"):
            c.arm.start_move(np.array([0.0, 0.0, 1.0]), 5.0)
        c.fake.unlock_protective_stop()
        assert wait_for(lambda: c.arm.state is ArmState.READY)
        c.arm.move_relative(np.array([0.0, 0.0, 2.0]), 20.0)  # moves again once unlocked
    finally:
        c.close()


def test_force_limit_protective_stop(model):
    c = Cell(model, z=TOP + 2.0)
    c.fake.protective_stop_force = 30.0
    try:
        c.arm.start_move(np.array([0.0, 0.0, -10.0]), 5.0)  # into the part, nobody watching the force
        assert _fault_seen(c, ArmState.PROTECTIVE_STOP) < DEADLINE
        assert c.fake.speed_mm_s() == 0.0
        with pytest.raises(HardwareError, match="protective stop"):
            c.arm.is_moving()
        # the controller stopped it at its limit: 30 N / 20 N/mm = 1.5 mm inside, not 8 mm
        assert -float(c.world.true_distance(c.fake.ball_mm())[0]) == pytest.approx(30.0 / 20.0, abs=0.01)
    finally:
        c.close()


def test_emergency_stop(cell):
    _start_free_move(cell)
    cell.fake.emergency_stop()
    assert _fault_seen(cell, ArmState.EMERGENCY_STOP) < DEADLINE
    assert cell.fake.speed_mm_s() == 0.0
    with pytest.raises(HardwareError, match="emergency stop") as ei:
        cell.arm.is_moving()
    assert ei.value.kind is ErrorKind.ARM
    # raised once, to the waiter of the interrupted move; then the arm is just not moving (status panels poll)
    assert cell.arm.is_moving() is False and cell.arm.state is ArmState.EMERGENCY_STOP
    assert "emergency stop" in cell.arm.last_error
    n = len(cell.fake.programs)
    with pytest.raises(HardwareError, match="emergency stop"):
        cell.arm.start_move(np.array([1.0, 0.0, 0.0]), 5.0)
    assert len(cell.fake.programs) == n  # nothing sent while e-stopped
    cell.fake.release_emergency_stop()
    assert wait_for(lambda: cell.arm.state is ArmState.READY)


def _arm_error(cell):
    """A condition for wait_for: the arm's next status poll raises; its message is kept in ``.msg``."""

    def raised() -> bool:
        try:
            cell.arm.is_moving()
        except HardwareError as exc:
            raised.msg = str(exc)
            return True
        return False

    return raised


@pytest.mark.parametrize("how", ["stop", "pause"])
def test_program_stopped_on_the_pendant(cell, how):
    _start_free_move(cell)
    (cell.fake.stop_program if how == "stop" else cell.fake.pause_program)()
    assert wait_for(lambda: cell.fake.speed_mm_s() == 0.0)

    raised = _arm_error(cell)
    assert wait_for(raised)
    assert ("paused" if how == "pause" else "before its target") in raised.msg
    assert cell.arm.state is ArmState.PROGRAM_STOPPED
    cell.fake.stop_program()
    cell.arm.move_relative(np.array([-5.0, 0.0, 0.0]), 20.0)  # a new command clears it
    assert cell.arm.state is ArmState.READY


def test_a_move_stopped_by_another_thread_raises_short_of_its_target(cell):
    out: dict = {}

    def run():
        try:
            cell.arm.move_relative(np.array([40.0, 0.0, 0.0]), 10.0)
        except HardwareError as exc:
            out["error"] = exc

    th = threading.Thread(target=run)
    th.start()
    assert wait_for(lambda: cell.arm.state is ArmState.MOVING)
    cell.arm.stop()  # as the rig's contact monitor does on a sensor fault
    th.join(DEADLINE)
    assert "short of its target" in str(out.get("error")) and cell.fake.speed_mm_s() == 0.0
    assert cell.arm.state is ArmState.READY  # our own stop is no fault


def test_program_that_never_starts(cell):
    cell.fake.program_start_delay = 1e6  # e.g. not in remote control: the controller ignores the program
    cell.arm.start_move(np.array([5.0, 0.0, 0.0]), 10.0)
    with pytest.raises(HardwareError, match="did not run the motion program"):
        assert wait_for(lambda: not cell.arm.is_moving())
    assert cell.arm.state is ArmState.PROGRAM_NOT_STARTED


def test_connection_drop_mid_move_stops_the_arm_and_reconnects(cell):
    _start_free_move(cell)
    cell.fake.drop_connections(refuse=1.0)
    assert _fault_seen(cell, ArmState.CONNECTION_LOST) < DEADLINE
    # the adapter cannot see the arm any more: it stopped it over the script connection
    assert wait_for(lambda: cell.fake.speed_mm_s() == 0.0)
    assert any(p.startswith("stopl") for p in cell.fake.programs)
    with pytest.raises(HardwareError) as ei:
        cell.arm.tip_position()
    assert ei.value.kind is ErrorKind.DISCONNECTED
    assert cell.sensor.state is SensorState.DISCONNECTED
    # back by itself once the controller accepts connections again
    assert wait_for(lambda: cell.arm.state is ArmState.READY)
    assert cell.fake.rtde_connections >= 2 and cell.arm.conn.reconnects >= 1
    assert np.allclose(cell.arm.tip_position(), cell.fake.ball_mm(), atol=1e-6)
    assert wait_for(lambda: cell.sensor.state is SensorState.STREAMING)
    assert cell.sensor.health().reconnects >= 1
    cell.arm.move_relative(np.array([-5.0, 0.0, 0.0]), 20.0)


def test_packet_delay_beyond_the_deadline_is_a_lost_connection(cell):
    _start_free_move(cell)
    cell.fake.delay_packets(3.0)  # deadline 1 s
    assert _fault_seen(cell, ArmState.CONNECTION_LOST) < DEADLINE
    assert wait_for(lambda: cell.fake.speed_mm_s() == 0.0)  # stopped through the script connection
    assert "no RTDE data" in cell.arm.conn.last_error.message
    assert wait_for(lambda: cell.arm.state is ArmState.READY)


def test_short_packet_delay_keeps_the_controllers_sample_spacing(model):
    c = Cell(model, deadline=3.0)  # the 0.3 s hold must not count as lost on a loaded machine
    try:
        _spacing(c)
    finally:
        c.close()


def _spacing(cell: Cell) -> None:
    assert wait_for(lambda: cell.sensor.last_seq > 10)
    seq = cell.sensor.last_seq
    cell.fake.delay_packets(0.3)  # below the 1 s deadline: held, then delivered in one burst
    assert wait_for(lambda: cell.sensor.last_seq > seq + 80)
    t = np.array([w.t for w in cell.sensor.samples_since(seq, raw=True)])
    dt = np.diff(t)
    assert np.all(dt > 0)
    # the burst arrived within microseconds; the stamps keep the controller's 8 ms spacing (but for the
    # odd sample where a faster delivery moved the clock offset estimate)
    assert np.mean(np.abs(dt - 0.008) < 0.001) > 0.9, dt
    assert cell.arm.state is ArmState.READY and cell.arm.conn.reconnects == 0


@pytest.mark.parametrize("junk", [b"\xde\xad\xbe\xef" * 4, b"\x00\x01U", pack_package(PackageType.DATA_PACKAGE,
                                                                                      b"\x07" + b"\x00" * 8)])
def test_garbage_on_the_socket_is_a_clear_error_then_reconnects(cell, junk):
    assert wait_for(lambda: cell.arm.conn.seq > 5)
    cell.fake.send_raw(junk)
    assert wait_for(lambda: cell.arm.conn.protocol_errors >= 1)
    err = cell.arm.conn.last_protocol_error  # (last_error is cleared once the reconnect delivers data)
    assert err.kind is ErrorKind.GARBAGE and "not RTDE" in str(err) and "RTDE interface" in str(err)
    assert wait_for(lambda: cell.fake.rtde_connections >= 2 and cell.arm.state is ArmState.READY)


def _server(reply: bytes | None):
    """A TCP server on loopback that sends ``reply`` on connect (None: accepts and stays silent)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    conns = []

    def run():
        try:
            s, _ = srv.accept()
        except OSError:
            return
        conns.append(s)
        if reply:
            s.sendall(reply)

    threading.Thread(target=run, daemon=True).start()
    return srv, conns


def test_connect_errors_say_what_to_check():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens here
    with pytest.raises(HardwareError, match="connection refused") as ei:
        URConnection(URConfig("127.0.0.1", rtde_port=port, connect_timeout=2.0)).acquire()
    assert ei.value.kind is ErrorKind.REFUSED
    srv, _ = _server(b"Connected: Universal Robots Dashboard Server\n")  # the wrong port
    try:
        with pytest.raises(HardwareError, match="not RTDE") as ei:
            URConnection(URConfig("127.0.0.1", rtde_port=srv.getsockname()[1], connect_timeout=2.0)).acquire()
        assert ei.value.kind is ErrorKind.GARBAGE
    finally:
        srv.close()
    srv, _ = _server(None)
    try:
        with pytest.raises(HardwareError, match="did not answer") as ei:
            URConnection(URConfig("127.0.0.1", rtde_port=srv.getsockname()[1], connect_timeout=0.5)).acquire()
        assert ei.value.kind is ErrorKind.TIMEOUT
    finally:
        srv.close()


# -- the app's rig ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_session_parts():
    from touchreg.app.session import Session, SessionSettings

    sess = Session(SessionSettings(object="demo", mode="auto", particles=200, seed=0, probe_radius=1.5))
    return sess.model, sess.scenario


def test_hardware_rig_ur_fake_shares_one_connection(demo_session_parts):
    from touchreg.app.rig import hardware_rig

    model, scenario = demo_session_parts
    rig = hardware_rig("ur:fake", "ur:fake", realtime=True, model=model, scenario=scenario, seed=3).start()
    try:
        assert isinstance(rig.arm, URArm) and isinstance(rig.sensor, URForceSensor)
        assert rig.arm.conn is rig.sensor.conn and rig.fake_device.fake.rtde_connections == 1
        assert rig.can_move and rig.world is rig.fake_device.fake.world  # the operator's eyes
        assert np.allclose(rig.arm.tip_position(), rig.world.arm.true_tip_position(), atol=1e-6)
        cfg = rig.guarded_config
        # the coarse phase at 10 mm/s instead of 20: at load 40 a 100 ms late stop at 20 mm/s is 40 N (f_max)
        rig.guarded_config = dataclasses.replace(cfg, coarse_speed=10.0,
                                                 contact=dataclasses.replace(cfg.contact, stale_timeout=STALE))
        res = rig.guarded([0.0, 0.0, -1.0], max_travel=3.0 * model.scale)
        assert res.ok, res.message
        assert abs(float(rig.world.true_distance(res.position)[0])) < 1.0  # the surface (wiring; depth: above)
        assert rig.pending is not None and rig.pending.source == "guarded"
    finally:
        rig.stop()
    assert not rig.arm.conn.connected


def test_hardware_rig_ur_spec_errors(demo_session_parts):
    from touchreg.app.rig import hardware_rig

    model, scenario = demo_session_parts
    with pytest.raises(HardwareError, match="use it for both"):
        hardware_rig("robotiq:fake", "ur:fake", model=model, scenario=scenario)
    with pytest.raises(HardwareError, match="unknown option"):
        hardware_rig("sim", "ur:10.0.0.1?speed=3", model=model, scenario=scenario)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(HardwareError, match="connection refused"):
        hardware_rig("ur:127.0.0.1", f"ur:127.0.0.1?rtde_port={port}", model=model, scenario=scenario)


def test_automatic_registration_end_to_end_on_the_fake_cell(tmp_path):
    """The app's path without the browser: hardware_rig("ur:fake") + the scripted operator, automatic mode, demo
    part, until the filter declares convergence; the true errors must then be within the tolerances."""
    from fake_cell import assert_registered
    from touchreg.app.operator import register
    from touchreg.app.rig import hardware_rig
    from touchreg.app.session import Session, SessionSettings

    sess = Session(SessionSettings(object="demo", mode="auto", particles=3200, seed=0, probe_radius=1.5),
                   log=tmp_path / "s.jsonl")
    spec = "ur:fake?max_speed=250"
    rig = hardware_rig(spec, spec, realtime=True, model=sess.model, scenario=sess.scenario, seed=0).start()
    # coarse 10 mm/s: at load 40 the coarse stop came >0.4 s late at 20 mm/s (over 150 N: protective stop)
    rig.guarded_config = dataclasses.replace(rig.guarded_config, coarse_speed=10.0)
    try:
        view, op = register(sess, rig, max_contacts=40)
        assert_registered(view, rig, sess.model)
    except Exception:
        # what the fake and the connection saw, for a failure that does not repeat (a stop from outside the move?)
        try:
            fake, conn = rig.fake_device.fake, rig.arm.conn
            print("fake faults:", fake.fault_log[-10:], "errors:", fake.errors[-5:])
            print("last programs:", [p.replace("\n", " | ")[:160] for p in fake.programs[-4:]])
            print("reconnects:", conn.reconnects, "messages:", conn.messages[-5:])
        except Exception as diag:  # noqa: BLE001 - the test's own failure is the one to report
            print("no diagnostics:", repr(diag))
        raise
    finally:
        rig.stop()


def test_a_free_move_the_rigs_monitor_stops_says_so(model):
    """A free move into the part through hardware_rig("ur:fake"): the rig's contact monitor stops it at its 40 N limit,
    and the error says that (the arm alone can only say it stopped short, "(ready)"; the end-to-end failure above)."""
    from touchreg.app.catalogue import get_scenario
    from touchreg.app.rig import hardware_rig
    from touchreg.hardware.contact import DetectorState

    scenario = get_scenario("demo", model, "auto")  # the probe starts straight above the first contact
    rig = hardware_rig("ur:fake", "ur:fake", realtime=True, model=model, scenario=scenario, seed=0).start()
    try:
        assert wait_for(lambda: rig.detector.state is DetectorState.ARMED)  # the monitor's rest bias
        tip = rig.arm.tip_position()
        gap = float(rig.world.model.query(rig.world.to_object(tip[None])).distance[0])
        assert gap > 0
        with pytest.raises(HardwareError, match=r"monitor stopped the move: the force reached \d+ N \(limit 40 N\)"):
            rig.move_to(tip - [0.0, 0.0, gap + 5.0], 2.0)  # 5 mm into the part (100 N) at 2 mm/s: 40 N after 1 s
        assert rig.fake_device.fake.fault_log == []  # no protective stop of the fake (150 N)
    finally:
        rig.stop()


# -- the controller's stop on force ----------------------------------------------------------------------------
class StarvedHost:
    """guarded_move's clock on a busy host: once the probe touches while the arm moves at coarse speed (over
    5 mm/s), ``sleep`` does not return until the arm has stopped or the contact force has passed ``wake_force`` —
    the host's next look at its sensor comes that late, however the machine is loaded (a condition, not a time).
    The fine approach (1 mm/s) is polled as usual."""

    def __init__(self, fake: FakeURController, wake_force: float = 45.0) -> None:
        self.fake, self.wake_force = fake, wake_force
        self.starved = 0
        self.woke_at: list[float] = []  # the true contact force when the host looked again [N]

    def now(self) -> float:
        return time.monotonic()

    def _busy(self) -> bool:
        f = float(np.linalg.norm(self.fake.contact_force()))
        return 0.0 < f <= self.wake_force and self.fake.speed_mm_s() > 5.0

    def sleep(self, dt: float) -> None:
        time.sleep(dt)
        if self._busy():
            self.starved += 1
            wait_for(lambda: not self._busy(), what="the arm to stop or the force to pass the wake force", step=0.001)
            self.woke_at.append(float(np.linalg.norm(self.fake.contact_force())))


LATE = dataclasses.replace(GUARD, coarse_speed=20.0)  # the late-host case: 20 mm/s onto 20 N/mm, 400 N/s


def test_a_starved_host_is_stopped_by_the_controller_and_without_that_is_an_overforce(model):
    """The simulated arm's late-host test (test_sim.py), through the UR adapter and the fake controller: the host's
    guarded-move thread does not look between the touch and the stop. With ``controller_stop_force`` (30 N) the
    URScript program ends the move on the controller at 30 N and the touch completes; without it the probe is
    pushed past the detector's 40 N limit before the host stops it, and the move reports the overforce."""
    out = {}
    for guard in (None, 30.0):  # the same cell twice
        c = Cell(model, z=TOP + 3.0)
        # without the controller's stop the host's late stop is the only one: the fake's own protective stop
        # (150 N) must not end the move first, or a very late host gets a protective stop instead of an overforce
        c.fake.protective_stop_force = None
        try:
            assert c.arm.supports_stop_force  # an e-Series with actual_TCP_force
            host = StarvedHost(c.fake)
            n, seq = len(c.fake.statements), c.sensor.last_seq
            r = guarded_move(c.arm, c.sensor, [0.0, 0.0, -1.0], dataclasses.replace(LATE, controller_stop_force=guard),
                             clock=host)
            assert host.starved >= 1, "the host was never starved: the touch was not at coarse speed"
            ran = [name for name, _, _ in c.fake.statements[n:]]
            # the largest force the host's sensor (the RTDE stream) saw, bias removed
            samples = c.sensor.samples_since(seq, raw=True)
            seen = max(float(np.linalg.norm(w.force - c.fake.force_bias)) for w in samples)
            out[guard] = (r, host.woke_at[0], ran, c.arm.state, seen)
            assert wait_for(lambda arm=c.arm: not arm.is_moving())
        finally:
            c.close()
    r, woke, ran, _, seen = out[None]
    print(f"no controller stop: host looked again at {woke:.1f} N, largest force streamed {seen:.1f} N, "
          f"result {r.reason}: {r.message}")
    assert woke > 45.0 and seen > 45.0 and "kill" not in ran  # plain movel programs; the probe went past 45 N
    assert not r.ok and r.reason == "overforce", (r.reason, r.message)
    reached = re.search(r"the force reached (\d+) N \(limit 40 N\)", r.message)
    assert reached and int(reached.group(1)) >= 40, r.message  # (the detector's first sample over 40 N, rounded)
    r, woke, ran, state, seen = out[30.0]
    print(f"controller stop at 30 N: the arm stopped at {woke:.2f} N, largest force streamed {seen:.2f} N, "
          f"result {r.reason}")
    # The fake's program checks force() once per 2 ms frame of its own clock (the frames are simulated instants:
    # a late physics thread steps through them one by one), and the host's thread is held until the arm has
    # stopped, so nothing on the host can race the stop. force() reads the contact + the fake's bias (0.5 N along
    # z) + 0.05 N noise per axis: the stop comes at the first frame over 30 N on that reading, with the contact
    # force at most one frame (20 mm/s x 2 ms x 20 N/mm = 0.8 N) past it.
    assert 29.0 < woke < 31.0, woke
    assert r.ok, (r.reason, r.message)
    assert seen < 31.5, seen  # the stream saw the same stop (+ its noise)
    assert "kill" in ran and ran.index("kill") < len(ran) - 1 and ran[ran.index("kill") + 1] == "stopl"
    assert state is ArmState.READY


def test_the_controllers_stop_on_force_ends_the_move_at_the_first_frame_over_it(model):
    c = Cell(model, z=TOP + 1.0)
    try:
        c.arm.start_move(np.array([0.0, 0.0, -5.0]), 20.0, stop_force=30.0)  # nobody on the host watches
        assert wait_for(lambda: c.fake.runtime_state == 1 and c.fake.speed_mm_s() == 0.0 and c.fake.frames_run > 0
                        and np.linalg.norm(c.fake.contact_force()) > 0)  # 1: STOPPED, after the program ran
        assert wait_for(lambda: not c.arm.is_moving())  # ends without a fault: stopped short on force, not by someone
        assert c.arm.force_stopped and c.arm.state is ArmState.READY and c.fake.errors == []
        f = float(np.linalg.norm(c.fake.contact_force()))
        assert 29.0 < f < 31.0, f  # as above: the first 2 ms frame over 30 N as the controller reads it
        # a move without stop_force keeps the plain program and is not flagged
        c.arm.move_relative(np.array([0.0, 0.0, 3.0]), 20.0)
        assert not c.arm.force_stopped and c.fake.programs[-1].startswith("movel(")
        # with the stop, a free move reaches its target: the loop ends with the motion thread
        c.arm.start_move(np.array([5.0, 0.0, 0.0]), 20.0, stop_force=30.0)
        assert wait_for(lambda: c.fake.runtime_state == 1 and c.fake.frames_run > 0 and not c.arm.is_moving())
        assert not c.arm.force_stopped and c.arm.state is ArmState.READY
        with pytest.raises(HardwareError, match="bad move"):
            c.arm.start_move(np.array([1.0, 0.0, 0.0]), 20.0, stop_force=float("nan"))
    finally:
        c.close()


@pytest.fixture(scope="module")
def plate() -> MeshModel:
    """A 300 x 300 x 20 mm plate (at T_PART its top is at robot z 15, x from 250 to 550)."""
    m = MeshModel(trimesh.creation.box(extents=(300.0, 300.0, 20.0)), probe_radius=1.5)
    m.query(np.zeros((1, 3)))
    return m


def test_a_touch_the_controllers_stop_ends_before_the_detector_fires_is_no_no_contact(plate):
    """The host's detector looks along the approach (s = -(F - F0) . d), the controller's stop at |F|. A touch whose
    force is not against the approach direction (an edge, a glancing face: here 0.6 deg onto a flat plate, s =
    0.01 |F|, 0.3 N at 30 N) is ended by the controller at 30 N before the detector fires. That is no "no contact":
    left so, the probe stays pressed at 30 N and the next free move starts loaded (the end-to-end registration's
    travel up from an edge ran into the part). The guarded move says the force limit ended it and unloads."""
    c = Cell(plate, xy=(300.0, -50.0), z=15.0 + 1.5 + 0.1)  # 0.1 mm above the top
    try:
        d = np.array([1.0, 0.0, -0.01]) / np.linalg.norm([1.0, 0.0, -0.01])
        cfg = dataclasses.replace(GUARD, coarse_speed=50.0, max_travel=200.0)  # 0.5 mm/s into the plate, 10 N/s
        r = guarded_move(c.arm, c.sensor, d, cfg)
        ran = [name for name, _, _ in c.fake.statements]
        assert "kill" in ran and c.fake.errors == []  # the controller's loop ended the approach
        assert not r.ok and r.reason == "overforce", (r.reason, r.message)
        assert "own stop on force ended the approach at 30 N" in r.message, r.message
        assert wait_for(lambda: not c.arm.is_moving())
        f = float(np.linalg.norm(c.fake.contact_force()))
        assert f < 0.5, f  # unloaded: the probe retraced the approach (at 0.6 deg, 0.01 mm off the plate per mm)
        assert c.arm.state is ArmState.READY
    finally:
        c.close()


def test_an_approach_under_an_edge_does_not_leave_the_probe_pressed(model):
    """The end-to-end registration's failure, made deterministic. The demo part tilted as in that run (6 deg about y:
    its bottom face rises toward +x); an approach along about -x, 1.6 mm under the bottom edge of the +x wall, passes
    under the edge and runs into the bottom face at 2.3 deg. The detector (along the approach) sees 4% of that force:
    the coarse one fires at ~12 N, each 1 mm retract eases it by 0.8 N, and the move used to end as "no_release" (or
    "no_contact" from the fine approach) with the probe left pressed at ~9 N under the part. The next free move (up,
    to the safe height) then drove into the part: in the registration the rig's monitor stopped it at 40 N ("the move
    stopped 120.2 mm short of its target — it was stopped (ready)"), here the fake's protective stop would. The
    guarded move backs out along its approach until the probe is free."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, np.radians(-6.0), 0.0]).as_matrix()
    T[:3, 3] = [-125.0, -140.0, -7.0]
    d = np.array([-0.99, -0.126, -0.06]) / np.linalg.norm([-0.99, -0.126, -0.06])
    edge = T[:3, :3] @ [160.0, 60.0, -1.6] + T[:3, 3]  # 1.6 mm under the bottom plane at the +x wall (ball 1.5)
    c = Cell(model, T=T, start=edge - 20.0 * d)
    try:
        r = guarded_move(c.arm, c.sensor, d, GUARD)
        f = float(np.linalg.norm(c.fake.contact_force()))
        assert f < 0.5, (f, r.message)  # (9 N before the back-out)
        # no_release, or (the coarse stop came later on a loaded host: a retract eased the projection below the
        # release) "the fine approach found no contact" — the CI run's end, the fine bias taken with the probe pressed
        assert not r.ok and r.reason in ("no_release", "no_contact"), (r.reason, r.message)
        assert "was pressed" in r.message and "backed out along it" in r.message, r.message
        c.arm.move_relative(np.array([0.0, 0.0, 30.0]), 20.0)  # up, as the operator's travel to the safe height
        assert c.fake.fault_log == [] and c.arm.state is ArmState.READY
    finally:
        c.close()


def test_after_a_normal_approach_the_operator_leaves_the_way_the_probe_came(model):
    """The same edge, deeper under it (2.2 mm) and along the approach of the CI failure's touch: the fine approach
    finds "no contact" and the probe backs out until free, but still under the part, and the operator's travel to the
    next touch began with a move up, into the part's underside (the run after the back-out: "the contact monitor
    stopped the move: the force reached 44 N"). ``approach_along`` now goes back along the approach to its start
    first: the way the probe came."""
    from touchreg.app.operator import ScriptedOperator
    from touchreg.app.rig import Rig

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, np.radians(-6.0), 0.0]).as_matrix()
    T[:3, 3] = [-125.0, -140.0, -7.0]
    d = np.array([-0.998, -0.0615, -0.0295]) / np.linalg.norm([-0.998, -0.0615, -0.0295])
    start = T[:3, :3] @ [160.0, 60.0, -2.2] + T[:3, 3] - 20.0 * d
    c = Cell(model, T=T, start=start)
    # the rig's monitor as the app's, but stale after 2 s (this loaded machine): its 40 N stop is what is watched
    rig = Rig(c.sensor, c.arm, c.world, guarded=GUARD, detector=ContactConfig(direction=None, f_max=40.0,
                                                                              stale_timeout=STALE)).start()
    try:
        op = ScriptedOperator(None, rig)  # (no registration target: one approach and one travel)
        assert op.approach_along(start, d, z_safe=float(start[2])) is None  # no contact where the coarse one was
        assert np.linalg.norm(c.fake.ball_mm() - start) < 0.5  # back at the approach's start
        op.travel_to(start + [0.0, 0.0, 40.0], z_safe=float(start[2]) + 40.0)  # the next travel: up first
        assert c.fake.fault_log == [] and np.linalg.norm(c.fake.contact_force()) == 0.0
    finally:
        rig.stop()
        c.close()


def test_a_pendant_stop_during_a_move_with_a_stop_on_force_is_still_a_fault(cell):
    """Ending short is a force stop only with the force still near the limit: stopped in free space, it is what it
    was without the stop on force (PROGRAM_STOPPED, raised once to the waiter)."""
    cell.arm.start_move(np.array([60.0, 0.0, 0.0]), 10.0, stop_force=30.0)  # 6 s through free space
    assert wait_for(cell.moving_fast, step=0.005) and wait_for(lambda: cell.arm.state is ArmState.MOVING)
    cell.fake.stop_program()

    raised = _arm_error(cell)
    assert wait_for(raised)
    assert "before its target" in raised.msg and cell.arm.state is ArmState.PROGRAM_STOPPED
    assert not cell.arm.force_stopped


def test_a_cb3_offers_no_stop_on_force(model):
    c = Cell(model, series="cb3")
    try:
        assert c.arm.conn.has_force and not c.arm.supports_stop_force
        n = len(c.fake.programs)
        with pytest.raises(HardwareError, match="no stop on force"):
            c.arm.start_move(np.array([0.0, 0.0, -1.0]), 10.0, stop_force=30.0)
        assert len(c.fake.programs) == n  # nothing sent
    finally:
        c.close()


def test_the_guarded_program_as_the_fake_parses_it():
    movel = "movel(pose_add(get_actual_tcp_pose(), p[0.000000,0.000000,-0.050000,0,0,0]), a=0.5, v=0.020000)"
    (body,) = split_program(guarded_program(movel, 30.0, 2.0))
    prog = compile_program(body)
    move = ("call", "movel", [("call", "pose_add", [("call", "get_actual_tcp_pose", [], {}),
                                                    ("pose", [0.0, 0.0, -0.05, 0.0, 0.0, 0.0])], {})],
            {"a": 0.5, "v": 0.02})
    assert prog.threads == {"touchreg_move_thread": [move, ("assign", "touchreg_move_done", True, False)]}
    assert prog.main == [
        ("assign", "touchreg_move_done", False, True),
        ("run", "touchreg_move_handle", "touchreg_move_thread", False),
        ("while", ("and", ("not", ("var", "touchreg_move_done")), ("lt", ("call", "force", [], {}), 30.0)),
         [("call", "sync", [], {})]),
        ("kill", "touchreg_move_handle"),
        ("call", "stopl", [2.0], {})]
    # nested blocks keep their end lines inside the def's body
    assert split_program("def f():\n  while True:\n    sync()\n  end\nend\nstopl(1)\n") == [
        ["while True:", "sync()", "end"], ["stopl(1)"]]


@pytest.mark.parametrize("bad, why", [
    ("def f():\n  if force() < 3.0:\n    sync()\n  end\nend\n", "unknown block"),
    ("def f():\n  while force2() < 3.0:\n    sync()\n  end\nend\n", "unknown function force2"),
    ("def f():\n  while (force() < :\n    sync()\n  end\nend\n", "unexpected"),
    ("def f():\n  h = run nothing()\nend\n", "undefined thread"),
    ("def f():\n  kill\nend\n", "expected"),
    ("def f():\n  while True:\n    thread t():\n      sync()\n    end\n  end\nend\n", "top level"),
    ("def f():\n  global x\nend\n", "global without"),
    ("def f():\n  x = 1.0\n  y = x < x < x\nend\n", "unexpected"),
])
def test_malformed_programs_are_refused(cell, bad, why):
    with pytest.raises(ScriptError, match=why):
        for body in split_program(bad):
            compile_program(body)
    n, e = len(cell.fake.programs), len(cell.fake.errors)
    cell.arm.conn.send_script(bad)  # over the script port: refused as a whole, nothing runs
    assert wait_for(lambda: len(cell.fake.errors) > e)
    assert why.split()[0] in cell.fake.errors[-1] and len(cell.fake.programs) == n
    assert cell.fake.speed_mm_s() == 0.0 and cell.fake.runtime_state == 1


def test_a_loop_without_sync_is_a_runtime_error(cell):
    e = len(cell.fake.errors)
    cell.arm.conn.send_script("def f():\n  while True:\n    textmsg(\"busy\")\n  end\nend\n")
    assert wait_for(lambda: len(cell.fake.errors) > e)
    assert "used too much time" in cell.fake.errors[-1]
    assert wait_for(lambda: cell.fake.runtime_state == 1)  # halted: STOPPED
    cell.arm.move_relative(np.array([1.0, 0.0, 0.0]), 20.0)  # and the next program runs


def test_the_next_move_waits_until_a_decelerating_arm_is_still(model):
    """A real controller's stop ramps the speed down (stopl(0.5) from 100 mm/s: 0.2 s, 10 mm): the next motion
    program is sent only once the arm is still, so each move is planned from where the arm really stopped."""
    c = Cell(model)
    c.fake.decelerate = True
    try:
        for _ in range(3):
            c.arm.start_move(np.array([0.0, 0.0, 60.0]), 100.0)
            assert wait_for(lambda: c.fake.speed_mm_s() > 90.0, step=0.002)
            c.arm.stop()
            c.arm.move_relative(np.array([0.0, 0.0, -30.0]), 50.0)  # at once: the arm is still ramping down
            assert c.fake.speed_mm_s() == 0.0
        moves = [(text, v) for text, v in c.fake.received if "movel" in text]
        assert len(moves) == 6
        assert all(v == 0.0 for _, v in moves), [v for _, v in moves]  # every motion sent to a still arm
        assert any(v > 0.0 for text, v in c.fake.received if "stopl" in text)  # (the stops were sent mid-move)
        assert c.fake.errors == []
    finally:
        c.close()
