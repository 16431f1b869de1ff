"""``touchreg sensor``: JSON samples against a fake FT 300 / ASCII device, live mode, error messages."""

from __future__ import annotations

import argparse
import errno
import io
import json

import numpy as np
import pytest
import serial
from touchreg.app import sensor_cli
from touchreg.hardware.fake_ft300 import FakeAsciiDevice, FakeFT300, PtyTransport, SocketTransport, counter_index


def test_json_samples_from_a_fake_ft300_on_a_pty(tmp_path, capsys) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "ttyUSB0")), signal="counter", corrupt_fraction=0.05,
                    junk_fraction=0.05, seed=1).start()
    try:
        rc = sensor_cli.main([f"robotiq:{dev.url}", "--samples", "60", "--json"])
    finally:
        dev.stop()
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 61
    rows = [json.loads(line) for line in out[:-1]]
    assert [r["seq"] for r in rows] == list(range(1, 61))
    assert all(set(r) == {"t", "seq", "fx", "fy", "fz", "tx", "ty", "tz"} for r in rows)
    assert all(b["t"] > a["t"] for a, b in zip(rows, rows[1:], strict=False))
    vals = np.array([[r[k] for k in ("fx", "fy", "fz", "tx", "ty", "tz")] for r in rows])
    sent = dict(dev.sent)
    idx = counter_index(vals)
    for i, v in zip(idx, vals, strict=True):  # exactly the frames the device sent, raw (no bias)
        np.testing.assert_allclose(v, sent[int(i)], atol=1e-12)
    health = json.loads(out[-1])
    assert set(health) == {"frames", "crc_errors", "resyncs"} and health["frames"] >= 60


def test_json_samples_ascii_over_socket(capsys) -> None:
    dev = FakeAsciiDevice(SocketTransport(), rate_hz=100, signal="counter", junk_fraction=0.1, seed=2).start()
    try:
        rc = sensor_cli.main([f"ascii:{dev.url}", "--samples", "20", "--json"])
    finally:
        dev.stop()
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 21
    fx = [json.loads(line)["fx"] for line in out[:-1]]
    assert fx == sorted(fx) and all(float(x).is_integer() for x in fx)
    assert json.loads(out[-1])["resyncs"] >= 1  # the banner and the first (cut) line were skipped


def test_builtin_fake_device(capsys) -> None:
    assert sensor_cli.main(["robotiq:fake", "--samples", "5", "--json"]) == 0
    cap = capsys.readouterr()
    assert len(cap.out.strip().splitlines()) == 6 and "fake robotiq device" in cap.err


def _live_until(args, out, predicate, what, timeout=120.0) -> int:
    """Run the live view in a thread until ``predicate(text)`` holds (generous deadline; the machine may be
    loaded), then stop it. Returns its exit code."""
    import threading
    import time

    args.stop_event = threading.Event()
    rc = {}
    t = threading.Thread(target=lambda: rc.setdefault("rc", args.func(args, out=out, err=io.StringIO())))
    t.start()
    end = time.monotonic() + timeout
    try:
        while not predicate(out.getvalue()):
            assert time.monotonic() < end and t.is_alive(), f"no {what} in the live view:\n{out.getvalue()}"
            time.sleep(0.05)
    finally:
        args.stop_event.set()
        t.join(60)
    return rc["rc"]


def test_live_mode_shows_state_and_contact(tmp_path) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "tty")), seed=3).start()  # demo signal: a press every 4 s
    out = io.StringIO()
    parser = argparse.ArgumentParser()
    sensor_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["sensor", f"robotiq:{dev.url}", "--duration", "600", "--direction=-z"])
    try:
        rc = _live_until(args, out, lambda t: "armed (F_on" in t and "CONTACT" in t, "contact")
    finally:
        dev.stop()
    text = out.getvalue()
    assert rc == 0
    assert "streaming" in text and "Hz" in text and "crc 0" in text
    assert "armed (F_on" in text and "CONTACT" in text  # the demo press at t = 2..3 s (of every 4 s)


def test_live_mode_reports_an_unplugged_cable(tmp_path) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "tty")), seed=4).start()
    out = io.StringIO()
    parser = argparse.ArgumentParser()
    sensor_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["sensor", f"robotiq:{dev.url}", "--duration", "600"])
    import threading

    # unplug once the live view shows the stream (not at a fixed time: the open may take longer than that)
    def unplug_when_streaming():
        import time

        end = time.monotonic() + 120
        while "streaming" not in out.getvalue() and time.monotonic() < end:
            time.sleep(0.05)
        dev.unplug()

    threading.Thread(target=unplug_when_streaming, daemon=True).start()
    try:
        assert _live_until(args, out, lambda t: "[disconnected]" in t, "disconnect report") == 0
    finally:
        dev.stop()
    # the read that fails says "check the USB cable"; a moment later the reconnect attempts say "no such device
    # — check the cable": the live view (10 Hz) shows whichever is current, both name the cable
    text = out.getvalue()
    assert "[disconnected]" in text and ("check the USB cable" in text or "check the cable" in text), text


def test_ctrl_c_exits_cleanly(tmp_path, monkeypatch) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "tty")), seed=5).start()
    calls = {"n": 0}
    real_sleep = sensor_cli.time.sleep

    def sleep(dt):
        calls["n"] += 1
        if calls["n"] > 8:
            raise KeyboardInterrupt
        real_sleep(dt)

    monkeypatch.setattr(sensor_cli.time, "sleep", sleep)
    out = io.StringIO()
    parser = argparse.ArgumentParser()
    sensor_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["sensor", f"robotiq:{dev.url}"])
    try:
        assert args.func(args, out=out, err=io.StringIO()) == 0
    finally:
        dev.stop()
    assert "stopped:" in out.getvalue() and "frames" in out.getvalue()
    assert dev.jams >= 1  # the driver stopped the stream on the way out


@pytest.mark.parametrize("spec, expect", [
    ("robotiq:/dev/ttyUSB_touchreg_none", "no such device — check the cable and the port name (ls /dev/serial/by-id)"),
    ("ascii:socket://127.0.0.1:1", "connection refused"),
    ("robotiq:nope://x", "not a port URL"),
    ("ft900:/dev/ttyUSB0", "sensor must be robotiq:URL or ascii:URL"),
])
def test_errors_give_one_clear_message(spec: str, expect: str, capsys) -> None:
    assert sensor_cli.main([spec, "--samples", "1", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and expect in err[0]


def test_permission_denied_message(monkeypatch, capsys) -> None:
    def deny(url, **kw):
        raise serial.SerialException(errno.EACCES, f"could not open port {url}: [Errno 13] Permission denied")
    monkeypatch.setattr(serial, "serial_for_url", deny)
    assert sensor_cli.main(["robotiq:/dev/ttyUSB0"]) == 2
    assert "add your user to the dialout group" in capsys.readouterr().err


def test_wrong_baud_garbage_times_out_with_the_baud_hint(tmp_path, capsys) -> None:
    dev = FakeFT300(PtyTransport(str(tmp_path / "tty")), seed=6)
    dev.garbage = True
    dev.start()
    try:
        rc = sensor_cli.main([f"robotiq:{dev.url}", "--samples", "5", "--json", "--timeout", "2.6"])
    finally:
        dev.stop()
    cap = capsys.readouterr()
    assert rc == 1
    assert json.loads(cap.out.strip().splitlines()[-1])["frames"] == 0
    assert "only 0 of 5 samples" in cap.err and "check the baud rate (19200)" in cap.err
