"""The FT 300 driver against fake devices on loop://, pseudo-terminals and sockets — no hardware.

Timing margins: the fakes run in real time on a shared machine, so waits poll with generous deadlines;
the stated requirement (disconnect reported within 200 ms) is asserted as measured from the driver's own
state-change timestamps.
"""

from __future__ import annotations

import errno
import os
import threading
import time

import numpy as np
import pytest
import serial
from touchreg.hardware.errors import ErrorKind, HardwareError, explain_open_error
from touchreg.hardware.fake_ft300 import FakeFT300, FaultyLink, PtyTransport, SocketTransport, counter_index
from touchreg.hardware.modbus import START_STREAM, encode_stream_frames
from touchreg.hardware.robotiq import RobotiqFT300
from touchreg.hardware.wrench import ForceSensor, SensorState
from waiting import wait_for


def transition_time(sensor: RobotiqFT300, state: SensorState, after: float) -> float | None:
    for t, s in sensor.state_history():
        if s is state and t >= after:
            return t
    return None


def delivered_indices(sensor: RobotiqFT300) -> tuple[np.ndarray, np.ndarray]:
    got = sensor.samples_since(0, raw=True)
    vals = np.array([w.vector for w in got]).reshape(-1, 6)
    return counter_index(vals), vals


def check_delivery(dev: FakeFT300, sensor: RobotiqFT300, min_fraction: float = 0.99) -> dict:
    """Delivered frames: all good, in order, and at least ``min_fraction`` of the good frames sent."""
    idx, vals = delivered_indices(sensor)
    sent = dict(dev.sent)
    assert np.all(np.diff(idx) > 0), "frames out of order or duplicated"
    assert set(idx.tolist()) <= set(sent), "a frame that was corrupted (or never sent) was delivered"
    for i, v in zip(idx, vals, strict=True):
        np.testing.assert_allclose(v, sent[int(i)], atol=1e-9)
    frac = len(idx) / len(sent)
    assert frac >= min_fraction, f"only {frac:.3%} of good frames delivered"
    return {"sent_good": len(sent), "delivered": len(idx), "corrupt": dev.n_corrupt, "fraction": frac}


def test_driver_satisfies_the_force_sensor_protocol() -> None:
    assert isinstance(RobotiqFT300("loop://"), ForceSensor)


def test_loop_backlog_with_faults_delivers_every_good_frame_in_order() -> None:
    """5000 frames through loop:// with 1% corrupted frames, junk bytes and random split reads."""
    rng = np.random.default_rng(7)
    link = FaultyLink(split_reads=True, seed=1)
    sensor = RobotiqFT300(link.open, jam_on_stop=False)
    sensor.start()
    good, n_corrupt, chunks = [], 0, []
    for i in range(5000):
        vals = np.array([(i % 20000) / 100, (i // 20000) / 100, *rng.normal(0, 20, 4)])
        frame = bytearray(encode_stream_frames(vals))
        if rng.random() < 0.02:
            chunks.append(rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes() + b"\x20\x4e")
        if rng.random() < 0.01:
            frame[int(rng.integers(0, 16))] ^= int(rng.integers(1, 256))
            n_corrupt += 1
        else:
            good.append(i)
        chunks.append(bytes(frame))
    feeder = threading.Thread(target=link.write, args=(b"".join(chunks),), daemon=True)
    feeder.start()  # loop:// holds 4 KB: the writer blocks until the driver reads
    try:
        # the health when the last good frame is in: the feed then ends, and 0.2 s later the sensor rightly reports
        # a stall (read after the checks below it could say STALLED on a busy machine)
        def all_in():
            h = sensor.health()
            return h if h.frames >= len(good) else None

        h = wait_for(all_in)
        idx, _ = delivered_indices(sensor)
        assert idx.tolist() == good  # every good frame, nothing else, in order
        assert n_corrupt >= 30 and h.crc_errors >= n_corrupt
        assert h.state is SensorState.STREAMING
    finally:
        sensor.stop()


def test_pty_100hz_with_corruption_junk_and_split_reads(tmp_path) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "ttyFT")), signal="counter", corrupt_fraction=0.01,
                    junk_fraction=0.03, split_fraction=0.3, seed=9).start()
    sensor = RobotiqFT300(dev.url)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.health().frames >= 300)
        dev.pause()
        time.sleep(0.15)  # let the driver drain what is in flight
        stats = check_delivery(dev, sensor)
        h = sensor.health()
        assert dev.n_corrupt >= 2 and h.crc_errors >= 1 and h.resyncs >= 1
        assert 80 < np.median(np.diff([w.t for w in sensor.samples_since(0)[-200:]])) ** -1 < 125
        print("pty 100 Hz:", stats, "crc_errors", h.crc_errors, "resyncs", h.resyncs)
    finally:
        sensor.stop()
        dev.stop()
    assert dev.jams >= 1 and not dev.streaming  # stop() jammed the stream


def test_pty_unplug_is_reported_within_200ms_and_the_driver_recovers(tmp_path) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "ttyFT")), signal="counter", seed=2).start()
    sensor = RobotiqFT300(dev.url, retry_interval=0.1)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.state is SensorState.STREAMING)
        latencies = []
        for _ in range(3):
            t_unplug = time.monotonic()
            dev.unplug()
            assert wait_for(lambda: sensor.state is SensorState.DISCONNECTED)
            t_seen = transition_time(sensor, SensorState.DISCONNECTED, t_unplug)
            latencies.append(t_seen - t_unplug)
            h = sensor.health()
            assert h.error_kind in (ErrorKind.DISCONNECTED, ErrorKind.NOT_FOUND)
            assert "check" in h.last_error
            time.sleep(0.3)  # stays unplugged a while: re-open attempts fail with "no such device"
            assert sensor.state is SensorState.DISCONNECTED
            assert "no such device" in sensor.health().last_error
            dev.reset()  # the sensor lost power with the cable: it comes back in Modbus mode
            frames = sensor.health().frames
            dev.replug()
            assert wait_for(lambda f=frames: sensor.state is SensorState.STREAMING
                            and sensor.health().frames > f + 20, 5.0)
        print("disconnect report latency [ms]:", np.round(np.array(latencies) * 1e3, 2))
        assert max(latencies) < 0.2
        assert sensor.health().reconnects == 3 and dev.starts == 4  # the driver re-sent the start command
        assert sensor.health().last_error is None
    finally:
        sensor.stop()
        dev.stop()


def test_socket_server_going_away_and_coming_back() -> None:
    dev = FakeFT300(SocketTransport(), signal="counter", seed=3).start()
    sensor = RobotiqFT300(dev.url, retry_interval=0.1)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.state is SensorState.STREAMING)
        t0 = time.monotonic()
        dev.unplug()
        assert wait_for(lambda: sensor.state is SensorState.DISCONNECTED)
        assert transition_time(sensor, SensorState.DISCONNECTED, t0) - t0 < 0.2
        assert wait_for(lambda: "connection refused" in sensor.health().last_error)
        frames = sensor.health().frames
        dev.replug()
        assert wait_for(lambda: sensor.health().frames > frames + 20)
        assert sensor.health().reconnects >= 1
    finally:
        sensor.stop()
        dev.stop()


def test_faulty_link_unplug_and_replug() -> None:
    link = FaultyLink(split_reads=True, seed=5)
    dev = FakeFT300(link, signal="counter", seed=4).start()
    sensor = RobotiqFT300(link.open, retry_interval=0.05)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.health().frames > 20)
        t0 = time.monotonic()
        link.unplug()
        assert wait_for(lambda: sensor.state is SensorState.DISCONNECTED)
        assert transition_time(sensor, SensorState.DISCONNECTED, t0) - t0 < 0.2
        dev.reset()
        link.replug()
        frames = sensor.health().frames
        assert wait_for(lambda: sensor.health().frames > frames + 20)
        assert link.opens >= 2
    finally:
        sensor.stop()
        dev.stop()


def test_stall_is_reported_and_clears(tmp_path) -> None:
    # generous deadlines: the waits are conditions (a loaded machine delays the reader thread, not the stall
    # time the driver records)
    dev = FakeFT300(PtyTransport(str(tmp_path / "ttyFT")), signal="counter", seed=6).start()
    sensor = RobotiqFT300(dev.url, restart_interval=0.3)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.state is SensorState.STREAMING, 30.0)
        t0 = time.monotonic()
        dev.pause()
        assert wait_for(lambda: sensor.state is SensorState.STALLED, 30.0)
        t_stall = transition_time(sensor, SensorState.STALLED, t0)
        assert 0.15 < t_stall - t0 < 0.6  # stall_timeout 0.2 s after the last frame
        h = sensor.health()
        assert h.error_kind is ErrorKind.SILENT and "stalled" in h.last_error and "power" in h.last_error
        assert h.rate_hz == 0.0 or h.age_s > 0.15
        dev.resume()
        assert wait_for(lambda: sensor.state is SensorState.STREAMING, 30.0)
        # a power glitch: the sensor falls back to Modbus mode; the driver re-sends the start command (the
        # stall in between can be shorter than a poll: looked up in the driver's state history)
        t1 = time.monotonic()
        dev.reset()
        assert wait_for(lambda: transition_time(sensor, SensorState.STALLED, t1) is not None, 30.0)
        assert wait_for(lambda: sensor.state is SensorState.STREAMING and dev.starts == 2, 30.0)
        assert dev.starts == 2
    finally:
        sensor.stop()
        dev.stop()


def test_garbage_gives_the_baud_rate_hint(tmp_path) -> None:
    """A port at the wrong baud rate shows bytes but never a frame (a pty ignores baud, so the fake emits noise)."""
    dev = FakeFT300(PtyTransport(str(tmp_path / "ttyFT")), signal="counter", seed=8)
    dev.garbage = True
    dev.start()
    sensor = RobotiqFT300(dev.url, garbage_window=0.6)
    try:
        sensor.start()
        assert wait_for(lambda: "in the last" in (sensor.health().last_error or ""))
        msg = sensor.health().last_error
        assert msg.startswith(f"no valid FT 300 frames from {dev.url} in the last 0.6 s (")
        assert "that the device is an FT 300" in msg
        assert sensor.state is SensorState.STALLED and sensor.health().frames == 0
    finally:
        sensor.stop()
        dev.stop()


def test_silent_port_gives_the_power_and_wiring_hint() -> None:
    link = FaultyLink()
    sensor = RobotiqFT300(link.open, garbage_window=0.4)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.health().error_kind is ErrorKind.SILENT
                        and "0.4 s" in (sensor.health().last_error or ""), 3.0)
        assert "power and wiring" in sensor.health().last_error
        assert START_STREAM in link.read()  # it did ask the sensor to stream
    finally:
        sensor.stop()


# -- opening errors: one clear message each -----------------------------------------------------------------
def test_wrong_port_name() -> None:
    with pytest.raises(HardwareError) as ei:
        RobotiqFT300("/dev/ttyUSB_touchreg_missing").start()
    assert str(ei.value) == ("could not open /dev/ttyUSB_touchreg_missing: no such device — check the cable and "
                             "the port name (ls /dev/serial/by-id)")
    assert ei.value.kind is ErrorKind.NOT_FOUND


def test_permission_denied_message(monkeypatch) -> None:
    def deny(url, **kw):  # what pyserial raises for a port owned by group dialout
        raise serial.SerialException(errno.EACCES, f"could not open port {url}: [Errno 13] Permission denied: "
                                                   f"'{url}'")
    monkeypatch.setattr(serial, "serial_for_url", deny)
    with pytest.raises(HardwareError) as ei:
        RobotiqFT300("/dev/ttyUSB0").start()
    assert "permission denied" in str(ei.value) and "dialout group" in str(ei.value)
    assert ei.value.kind is ErrorKind.PERMISSION


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions (the mocked test above covers it)")
def test_permission_denied_on_a_real_node(tmp_path) -> None:
    t = PtyTransport()
    try:
        os.chmod(t.slave_path, 0o000)
        with pytest.raises(HardwareError, match="dialout"):
            RobotiqFT300(t.slave_path).start()
    finally:
        t.close()


def test_busy_bad_url_not_a_tty_and_refused(tmp_path) -> None:
    t = PtyTransport()
    first = RobotiqFT300(t.slave_path)
    try:
        first.start()
        with pytest.raises(HardwareError) as ei:  # the driver locks device paths exclusively
            RobotiqFT300(t.slave_path).start()
        assert ei.value.kind is ErrorKind.BUSY and "busy" in str(ei.value)
    finally:
        first.stop()
        t.close()
    with pytest.raises(HardwareError, match="not a port URL"):
        RobotiqFT300("ftp://example").start()
    plain = tmp_path / "file"
    plain.write_text("x")
    with pytest.raises(HardwareError, match="not a serial port"):
        RobotiqFT300(str(plain)).start()
    with pytest.raises(HardwareError, match="connection refused"):
        RobotiqFT300("socket://127.0.0.1:1").start()


def test_open_error_mapping_covers_pyserial_texts() -> None:
    cases = {
        serial.SerialException(2, "could not open port /dev/x: [Errno 2] No such file or directory: '/dev/x'"):
            ErrorKind.NOT_FOUND,
        serial.SerialException("could not open port /dev/x: [Errno 13] Permission denied: '/dev/x'"):
            ErrorKind.PERMISSION,
        serial.SerialException("Could not exclusively lock port /dev/x: [Errno 11] Resource temporarily "
                               "unavailable"): ErrorKind.BUSY,
        serial.SerialException("Could not open port socket://h:1: [Errno 111] Connection refused"):
            ErrorKind.REFUSED,
        ValueError("invalid URL, protocol 'ftp' not known"): ErrorKind.BAD_URL,
    }
    for exc, kind in cases.items():
        err = explain_open_error("/dev/x", exc)
        assert err.kind is kind, (exc, err)
        assert " — " in err.message  # what happened — what to check


def test_retry_mode_waits_for_a_port_that_appears_later(tmp_path) -> None:
    link = str(tmp_path / "ttyLATE")
    sensor = RobotiqFT300(link, retry_interval=0.05)
    sensor.start(retry=True)
    dev = None
    try:
        assert wait_for(lambda: sensor.state is SensorState.DISCONNECTED)
        assert "no such device" in sensor.health().last_error
        dev = FakeFT300(PtyTransport(link), signal="counter").start()
        assert wait_for(lambda: sensor.state is SensorState.STREAMING)
    finally:
        sensor.stop()
        if dev:
            dev.stop()


def test_bias_read_and_samples_since() -> None:
    link = FaultyLink(split_reads=False)
    sensor = RobotiqFT300(link.open, jam_on_stop=False)
    sensor.start()
    try:
        ramp = np.linspace(0, 0.59, 60)[:, None] * [1, 0, 0, 0, 0, 0]
        vals = np.array([[1.0, -2.0, 3.0, 0.1, 0.2, -0.3]] * 60) + ramp
        threading.Timer(0.05, link.write, args=(encode_stream_frames(vals),)).start()
        b = sensor.bias(n=50, timeout=3.0)
        np.testing.assert_allclose(b, vals[:50].mean(axis=0), atol=1e-9)
        assert wait_for(lambda: sensor.last_seq == 60)
        w = sensor.latest()
        np.testing.assert_allclose(w.vector, vals[-1] - b, atol=1e-9)
        np.testing.assert_allclose(sensor.latest(raw=True).vector, vals[-1], atol=1e-9)
        tail = sensor.samples_since(55)
        assert [s.seq for s in tail] == [56, 57, 58, 59, 60]
        assert all(a.t < c.t for a, c in zip(tail, tail[1:], strict=False))
        threading.Timer(0.05, link.write, args=(encode_stream_frames(vals[0]),)).start()
        assert sensor.read(timeout=2.0).seq == 61
        with pytest.raises(HardwareError, match="timed out"):
            sensor.read(timeout=0.1)
    finally:
        sensor.stop()
