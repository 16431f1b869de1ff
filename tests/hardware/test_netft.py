"""The Net F/T RDT driver against the protocol-level fake on loopback UDP (and its HTTP configuration).

Waits poll with generous deadlines (the fake runs in real time on a shared machine); exact checks use the
fake's own record of what it sent.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from touchreg.hardware.contact import ContactConfig, ContactDetector, ContactEventKind
from touchreg.hardware.errors import ErrorKind, HardwareError
from touchreg.hardware.fake_netft import FakeNetFT, counter_index, netftapi2_xml
from touchreg.hardware.netft import (
    NetFT,
    NetFTCalibration,
    RDTCommand,
    fetch_calibration,
    pack_records,
    pack_request,
    parse_netft_spec,
    parse_netft_xml,
    unpack_records,
    unpack_request,
)
from touchreg.hardware.wrench import ForceSensor, SensorState
from waiting import wait_for


def delivered(sensor: NetFT) -> tuple[np.ndarray, np.ndarray]:
    got = sensor.samples_since(0, raw=True)
    vals = np.array([w.vector for w in got]).reshape(-1, 6)
    return counter_index(vals), vals


def settle(dev: FakeNetFT, sensor: NetFT) -> None:
    """Stop the fake sending and let the driver take in what is in flight."""
    dev.pause()
    n = -1
    while n != sensor.health().frames:
        n = sensor.health().frames
        time.sleep(0.1)


def check_exact(dev: FakeNetFT, sensor: NetFT) -> np.ndarray:
    """Every delivered record was sent with exactly these values, in increasing record order."""
    idx, vals = delivered(sensor)
    assert len(idx) > 0
    assert np.all(np.diff(idx) > 0), "records out of order or duplicated"
    by_index = {int(np.rint(v[0])): v for v in dev.sent.values()}
    for i, v in zip(idx, vals, strict=True):
        np.testing.assert_allclose(v, by_index[int(i)], atol=1e-12)
    return idx


# -- packing -----------------------------------------------------------------------------------------------
def test_request_bytes_match_an_independent_struct_packing() -> None:
    assert pack_request(RDTCommand.START_REALTIME, 0) == struct.pack(">HHI", 0x1234, 2, 0)
    assert pack_request(RDTCommand.START_BUFFERED, 10) == bytes.fromhex("12340003 0000000a".replace(" ", ""))
    assert pack_request(RDTCommand.STOP) == b"\x12\x34\x00\x00\x00\x00\x00\x00"
    assert pack_request(RDTCommand.SET_BIAS, 0) == struct.pack(">HHI", 0x1234, 0x42, 0)
    assert pack_request(2, 0xFFFFFFFF)[4:] == b"\xff\xff\xff\xff"  # a non-zero count in the last 4 bytes
    assert unpack_request(struct.pack(">HHI", 0x1234, 3, 7)) == (3, 7)
    with pytest.raises(ValueError):
        unpack_request(struct.pack(">HHI", 0x4321, 2, 0))
    with pytest.raises(ValueError):
        unpack_request(b"\x12\x34\x00\x02")
    with pytest.raises(ValueError):
        pack_request(2, -1)


def test_records_match_an_independent_struct_packing() -> None:
    rows = [(1, 7, 0, (1, -2, 3_000_000, -4, 5, -2_147_483_648)),
            (0xFFFFFFFF, 0xFFFFFFF0, 0x80000001, (2_147_483_647, 0, 0, 0, 0, -1)),
            (42, 9, 4, (-1_000_000, 123_456, -7, 8, -9, 10))]
    ref = b"".join(struct.pack(">III6i", r, f, s, *c) for r, f, s, c in rows)
    ours = pack_records([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows])
    assert ours == ref and len(ref) == 3 * 36
    rec = unpack_records(ref)
    for k, (r, f, s, c) in enumerate(rows):
        assert (int(rec.rdt_sequence[k]), int(rec.ft_sequence[k]), int(rec.status[k])) == (r, f, s)
        assert rec.counts[k].tolist() == list(c)
    for bad in (b"", ref[:35], ref + b"\x00"):
        with pytest.raises(ValueError, match="36-byte"):
            unpack_records(bad)


def test_counts_conversion_to_newtons_and_newton_metres() -> None:
    np.testing.assert_allclose(NetFTCalibration(1e6, 1e6).scale(), [1e-6] * 6)
    # 1 lbf = 4.4482216152605 N, 1 lbf-in = 0.1129848290276167 N·m, 1 N·mm = 1e-3 N·m (independent constants)
    np.testing.assert_allclose(NetFTCalibration(5000, 2000, "lbf", "lbf-in").scale()[[0, 3]],
                               [4.4482216152605 / 5000, 0.1129848290276167 / 2000])
    np.testing.assert_allclose(NetFTCalibration(1e6, 1e3, "N", "N-mm").scale()[3:], [1e-6] * 3)
    np.testing.assert_allclose(NetFTCalibration(1, 1, "N", "N·m").scale(), [1.0] * 6)
    with pytest.raises(ValueError, match="unknown force unit"):
        NetFTCalibration(1e6, 1e6, "stone")
    with pytest.raises(ValueError, match="positive"):
        NetFTCalibration(0, 1e6)


def test_netftapi2_xml_parsing() -> None:
    cal = parse_netft_xml(netftapi2_xml(1e6, 1e3, "N", "N-mm", 7000))
    assert (cal.counts_per_force, cal.counts_per_torque, cal.force_unit, cal.torque_unit, cal.rdt_rate) == \
        (1e6, 1e3, "N", "N-mm", 7000)
    with pytest.raises(ValueError, match="cfgcpt"):
        parse_netft_xml("<netft><cfgcpf>1000000</cfgcpf><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>")
    with pytest.raises(ValueError, match="not XML"):
        parse_netft_xml("<html>not closed")


def test_spec_parsing() -> None:
    s = parse_netft_spec("192.168.1.1")
    assert (s.host, s.port, s.calibration(), s.http_port, s.mode) == ("192.168.1.1", 49152, None, 80, "realtime")
    s = parse_netft_spec("127.0.0.1:5000?cpf=1000000&cpt=1000&tu=N-mm&http=8080&mode=buffered&rate=500")
    assert (s.port, s.http_port, s.mode, s.rate) == (5000, 8080, "buffered", 500.0)
    np.testing.assert_allclose(s.calibration().scale(), [1e-6] * 6)
    assert parse_netft_spec("[::1]:6000").host == "::1"
    for bad, msg in [("", "bad Net F/T address"), ("host?cpf=1", "both cpf"), ("host?cpf=-3&cpt=1", "positive"),
                     ("host?speed=3", "unknown Net F/T option"), ("host:99999", "bad Net F/T address"),
                     ("host?cpf=1&cpt=1&fu=stone", "unknown force unit"), ("host?mode=fast", "realtime or buffered")]:
        with pytest.raises(ValueError, match=msg):
            parse_netft_spec(bad)


# -- streaming against the fake ------------------------------------------------------------------------------
def test_driver_satisfies_the_force_sensor_protocol() -> None:
    assert isinstance(NetFT("127.0.0.1", calibration=NetFTCalibration(1e6, 1e6)), ForceSensor)


def test_start_reads_the_configuration_streams_and_stop_stops() -> None:
    with FakeNetFT(signal="counter", rate_hz=500, cpf=5000, cpt=2000, force_unit="lbf",
                   torque_unit="lbf-in") as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert sensor.calibration.force_unit == "lbf" and sensor.calibration.counts_per_force == 5000
            assert wait_for(lambda: sensor.health().frames >= 300)
            assert sensor.state is SensorState.STREAMING and dev.starts == 1 and not dev.buffered
            settle(dev, sensor)
            idx = check_exact(dev, sensor)  # lbf counts decoded back to the newtons the fake streamed
            assert idx.tolist() == list(range(idx[0], idx[0] + len(idx)))  # loopback: nothing lost
            c = sensor.rdt_counters()
            assert c["lost"] == c["garbage"] == c["duplicates"] == c["status_errors"] == 0
            w = sensor.latest(raw=True)
            assert w.fz == pytest.approx(1.0, abs=4.45 / 5000)  # 1 N through 5000 counts/lbf
        finally:
            sensor.stop()
        assert wait_for(lambda: dev.stops >= 1 and not dev.streaming)
        assert sensor.state is SensorState.STOPPED


def test_buffered_mode_several_records_per_datagram() -> None:
    with FakeNetFT(signal="counter", rate_hz=400, records_per_packet=8, http=False) as dev:
        sensor = NetFT.from_spec(dev.url + "&mode=buffered&rate=400")
        sensor.start()
        try:
            assert wait_for(lambda: sensor.health().frames >= 200)
            assert dev.buffered
            settle(dev, sensor)
            idx = check_exact(dev, sensor)
            assert idx.tolist() == list(range(idx[0], idx[0] + len(idx)))
            t = np.array([w.t for w in sensor.samples_since(0)])
            assert np.all(np.diff(t) > 0)  # records of one datagram back-dated, strictly increasing
        finally:
            sensor.stop()


@pytest.mark.parametrize("fault", ["loss", "duplicate", "reorder"])
def test_udp_faults_are_counted_and_never_disorder_the_stream(fault: str) -> None:
    kw = {"loss": {"loss_fraction": 0.1}, "duplicate": {"duplicate_fraction": 0.2},
          "reorder": {"reorder_fraction": 0.1}}[fault]
    with FakeNetFT(signal="counter", rate_hz=500, http=False, seed=3, **kw) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.health().frames >= 400)
            settle(dev, sensor)
            idx = check_exact(dev, sensor)
            c = sensor.rdt_counters()
            last = max(dev.sent)
            print(fault, c, "dropped", len(dev.dropped), "dup", dev.n_duplicated, "reordered", dev.n_reordered)
            if fault == "loss":
                lost = [s for s in dev.dropped if s < last]
                assert len(lost) >= 10 and c["lost"] == len(lost)
                assert set(idx.tolist()).isdisjoint({int(np.rint(dev.sent.get(s, [-1])[0])) for s in dev.dropped})
            elif fault == "duplicate":
                assert dev.n_duplicated >= 20 and c["duplicates"] == dev.n_duplicated and c["lost"] == 0
                assert len(idx) == len(dev.sent)  # each record once
            else:
                # a held datagram arrives after its successor: late, dropped, counted as stale (and as lost)
                assert dev.n_reordered >= 10 and c["stale"] == dev.n_reordered == c["lost"]
            assert sensor.state is SensorState.STREAMING or sensor.state is SensorState.STALLED
        finally:
            sensor.stop()


def test_garbage_datagrams_are_ignored_and_counted() -> None:
    with FakeNetFT(signal="counter", rate_hz=500, http=False, garbage_fraction=0.3, seed=5) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.health().frames >= 300)
            # 36-byte datagrams of random bytes parse as records: the sequence window rejects them
            rng = np.random.default_rng(1)
            for _ in range(5):
                dev._send(rng.integers(0, 256, 36, dtype=np.uint8).tobytes())
            assert wait_for(lambda: sensor.rdt_counters()["out_of_window"] >= 5)
            settle(dev, sensor)
            idx = check_exact(dev, sensor)
            c = sensor.rdt_counters()
            assert dev.n_garbage >= 50 and c["garbage"] == dev.n_garbage
            assert len(idx) == len(dev.sent) and c["lost"] == 0
            assert sensor.health().bytes_skipped > 0
        finally:
            sensor.stop()


def test_only_garbage_is_reported_as_garbage_not_silence() -> None:
    with FakeNetFT(rate_hz=200, http=False, garbage_fraction=1.0, loss_fraction=1.0) as dev:
        sensor = NetFT.from_spec(dev.url, garbage_window=1.0)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.state is SensorState.STALLED and sensor.health().last_error is not None
                            and "no valid RDT records" in sensor.health().last_error)
            h = sensor.health()
            assert h.error_kind is ErrorKind.GARBAGE and h.frames == 0 and sensor.rdt_counters()["garbage"] > 0
        finally:
            sensor.stop()


def test_status_word_error_bits_are_reported_and_readings_withheld() -> None:
    with FakeNetFT(signal="counter", rate_hz=500, http=False) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.state is SensorState.STREAMING and sensor.health().frames > 20)
            dev.status = 0x80020004
            assert wait_for(lambda: sensor.state is SensorState.ERROR)
            h = sensor.health()
            assert h.error_kind is ErrorKind.DEVICE_FAULT
            assert "0x80020004" in h.last_error and "bits 31, 17, 2" in h.last_error
            n = h.frames
            assert wait_for(lambda: sensor.rdt_counters()["status_errors"] >= 50)
            assert sensor.health().frames == n  # faulty records are not delivered
            assert sensor.state is SensorState.ERROR  # records still arrive: a fault, not a stall
            dev.status = 0
            assert wait_for(lambda: sensor.state is SensorState.STREAMING and sensor.health().frames > n + 20)
            assert sensor.health().last_error is None
        finally:
            sensor.stop()


def test_a_status_fault_makes_the_contact_detector_abort_as_stale() -> None:
    with FakeNetFT(rate_hz=500, http=False, signal=np.array([0.1, 0.0, 1.0, 0.0, 0.0, 0.0])) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        det = ContactDetector(ContactConfig(direction=(0, 0, -1), stale_timeout=0.1, drift_tau=None))
        try:
            assert wait_for(lambda: (det.poll(sensor), det.state.value == "armed")[1])
            dev.status = 0x1
            assert wait_for(lambda: sensor.state is SensorState.ERROR)
            events = []
            assert wait_for(lambda: (events.extend(det.poll(sensor, now=time.monotonic())),
                                     any(e.kind is ContactEventKind.STALE for e in events))[1])
        finally:
            sensor.stop()


def test_stall_then_reconnect_resends_the_start_request() -> None:
    with FakeNetFT(signal="counter", rate_hz=500, http=False) as dev:
        sensor = NetFT.from_spec(dev.url, restart_interval=0.2, garbage_window=1.0)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.state is SensorState.STREAMING)
            # 1. silence: STALLED (silent), then the long message; data back -> STREAMING
            dev.pause()
            assert wait_for(lambda: sensor.state is SensorState.STALLED)
            assert sensor.health().error_kind is ErrorKind.SILENT and "stalled" in sensor.health().last_error
            assert wait_for(lambda: "for 1 s" in (sensor.health().last_error or ""))
            dev.resume()
            assert wait_for(lambda: sensor.state is SensorState.STREAMING)
            assert sensor.health().last_error is None
            # 2. the device forgets its client (reboot): only a new start request brings the stream back
            starts, n, t_forget = dev.starts, sensor.health().frames, time.monotonic()
            dev.forget()
            dev.restart_sequence()
            # the stall may be short (the start request goes out at once): look for it in the history
            assert wait_for(lambda: any(s is SensorState.STALLED and t >= t_forget for t, s in sensor.state_history()))
            assert wait_for(lambda: sensor.state is SensorState.STREAMING and sensor.health().frames > n + 50)
            c = sensor.rdt_counters()
            assert dev.starts > starts and c["restarts"] >= 1 and c["reconnects"] >= 2
            states = [s for _, s in sensor.state_history()]
            assert states.count(SensorState.STALLED) >= 2
        finally:
            sensor.stop()


def test_a_restarted_sequence_count_is_followed_without_a_stall() -> None:
    with FakeNetFT(signal="counter", rate_hz=500, http=False) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.health().frames > 100)
            dev.rdt_sequence = 2_000_000_000  # far out of the window: confirmed by the next record
            assert wait_for(lambda: sensor.rdt_counters()["sequence_restarts"] >= 1)
            n = sensor.health().frames
            assert wait_for(lambda: sensor.health().frames > n + 100)
            assert sensor.rdt_counters()["restarts"] == 0  # no stall was needed
        finally:
            sensor.stop()


def test_nothing_listening_is_reported_as_refused() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    sensor = NetFT("127.0.0.1", port, calibration=NetFTCalibration(1e6, 1e6), restart_interval=0.1)
    sensor.start()
    try:
        assert wait_for(lambda: sensor.state is SensorState.DISCONNECTED)
        h = sensor.health()
        assert h.error_kind is ErrorKind.REFUSED and "nothing listens on UDP port" in h.last_error
    finally:
        sensor.stop()


def test_unreadable_configuration_is_a_clear_error() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(HardwareError) as ei:
        fetch_calibration("127.0.0.1", port, timeout=5.0)
    assert ei.value.kind is ErrorKind.REFUSED and "cpf=1000000" in str(ei.value)
    sensor = NetFT.from_spec(f"127.0.0.1?http={port}")
    with pytest.raises(HardwareError, match="netftapi2.xml"):
        sensor.start()
    assert sensor.state is SensorState.STOPPED
    with FakeNetFT() as dev:  # a web server without the file: HTTP 404
        dev.serve_config = False
        with pytest.raises(HardwareError, match="HTTP 404") as ei:
            fetch_calibration("127.0.0.1", dev.http_port, timeout=5.0)
        assert ei.value.kind is ErrorKind.NOT_FOUND


# -- the CLI ---------------------------------------------------------------------------------------------
def test_cli_json_samples_from_the_builtin_fake(capsys) -> None:
    from touchreg.app import sensor_cli

    assert sensor_cli.main(["netft:fake", "--samples", "20", "--json"]) == 0
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    assert len(lines) == 21 and "fake netft device" in cap.err
    rows = [json.loads(x) for x in lines[:-1]]
    assert [r["seq"] for r in rows] == list(range(1, 21))
    assert all(abs(r["fz"] - 2.0) < 0.5 for r in rows)  # the demo signal's tool weight, N


def test_cli_live_readings_in_a_subprocess() -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "touchreg.app.sensor_cli", "netft:fake", "--duration", "60",
                             "--direction=-z"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            text = "".join(lines)
            if "streaming" in text and "Hz" in text and "CONTACT" in text:
                break
    finally:
        proc.terminate()
        proc.wait(30)
    text = "".join(lines)
    assert "Net F/T on 127.0.0.1:" in text
    assert "streaming" in text and " N " in text and "lost 0" in text
    assert "CONTACT" in text  # the demo press along +z every 4 s, seen along the approach -z


def test_the_fake_streams_a_simulated_world_contact_force() -> None:
    import trimesh
    from touchreg.core.geometry import MeshModel
    from touchreg.hardware.fake_netft import world_signal
    from touchreg.hardware.sim import SimulatedWorld

    world = SimulatedWorld(MeshModel(trimesh.creation.box(extents=(50.0, 50.0, 20.0)), probe_radius=1.5),
                           np.eye(4), start_position=(0.0, 0.0, 30.0))
    with FakeNetFT(signal=world_signal(world), rate_hz=300, http=False) as dev:
        sensor = NetFT.from_spec(dev.url)
        sensor.start()
        try:
            assert wait_for(lambda: sensor.health().frames > 10)
            assert abs(sensor.latest().fz) < 1e-6  # free
            world.arm.teleport([0.0, 0.0, 10.0 + 1.5 - 0.5])  # 0.5 mm into the top face
            n = sensor.last_seq
            assert wait_for(lambda: sensor.last_seq > n + 5)
            w = sensor.latest()
            k = world.sensor_config.stiffness
            np.testing.assert_allclose(w.force, [0.0, 0.0, k * 0.5], atol=1e-5)
            np.testing.assert_allclose(w.torque, np.cross([0, 0, -0.15], w.force), atol=1e-5)
        finally:
            sensor.stop()
