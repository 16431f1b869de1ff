"""ASCII line sensor: the line format, and the driver over a pty with banners, junk and cut lines."""

from __future__ import annotations

import time

import numpy as np
import pytest
from touchreg.hardware.ascii_sensor import AsciiLineSensor, LineParser, axis_vector
from touchreg.hardware.errors import ErrorKind
from touchreg.hardware.fake_ft300 import FakeAsciiDevice, FaultyLink, PtyTransport
from touchreg.hardware.wrench import SensorState
from waiting import wait_for


def xor(body: str) -> str:
    x = 0
    for ch in body.encode():
        x ^= ch
    return f"{body}*{x:02X}"


def test_line_formats() -> None:
    p = LineParser(drop_first=False)
    data = ("1,2,3,4,5,6\r\n"
            "  -1.5e-1 2.5\t3 .5 -0.25 +7  \n"
            "1;2;3;4;5;6\r"
            "12.5\r\n"
            "Load_cell output val: -3.25\r\n"
            f"{xor('0.1,0.2,0.3,0.01,0.02,0.03')}\r\n")
    out = p.feed(data.encode())
    np.testing.assert_allclose(out, [[1, 2, 3, 4, 5, 6], [-0.15, 2.5, 3, 0.5, -0.25, 7], [1, 2, 3, 4, 5, 6],
                                     [0, 0, 12.5, 0, 0, 0], [0, 0, -3.25, 0, 0, 0],
                                     [0.1, 0.2, 0.3, 0.01, 0.02, 0.03]])
    assert p.junk_lines == 0 and p.crc_errors == 0


def test_junk_banners_partial_and_bad_checksums_are_skipped_and_counted() -> None:
    p = LineParser()  # drops the first line after open: it may be cut
    data = ("3.4\r\n"  # the cut first line (really "123.4")
            "App Init\r\n"
            "Tare complete\r\n"
            "1,2,3\r\n"  # wrong count
            "1,2,3,4,5,6,7\r\n"
            "nan\r\n"
            "1,2,x,4,5,6\r\n"
            "\x00\xff\xfe\r\n"
            f"{xor('1,1,1,1,1,1')[:-1]}0\r\n"  # checksum off by one digit
            "\r\n\r\n"
            "9.0\r\n")
    out = p.feed(data.encode("latin-1"))
    np.testing.assert_allclose(out, [[0, 0, 9.0, 0, 0, 0]])
    assert p.partial_lines == 1
    assert p.junk_lines == 7
    assert p.crc_errors == 1


def test_overlong_lines_and_chunking() -> None:
    long_line = b"1" * 300 + b"\r\n"
    stream = b"skip\r\n5\r\n" + long_line + b"6\r\n"
    whole = LineParser(max_line=64).feed(stream)
    p = LineParser(max_line=64)
    pieces = [p.feed(stream[i:i + 7]) for i in range(0, len(stream), 7)]
    np.testing.assert_allclose(np.concatenate(pieces), whole)
    np.testing.assert_allclose(whole[:, 2], [5.0, 6.0])
    assert p.partial_lines == 2 and len(p._buf) <= 64


def test_axis_and_scale() -> None:
    p = LineParser(axis="-x", force_scale=9.81, drop_first=False)
    np.testing.assert_allclose(p.feed(b"2\n1,2,3,4,5,6\n"), [[-19.62, 0, 0, 0, 0, 0], [9.81, 19.62, 29.43, 4, 5, 6]])
    np.testing.assert_allclose(axis_vector("tz"), [0, 0, 0, 0, 0, 1])
    with pytest.raises(ValueError):
        axis_vector("w")


def test_driver_over_pty_with_banner_junk_and_cut_lines(tmp_path) -> None:
    dev = FakeAsciiDevice(PtyTransport(str(tmp_path / "ttyACM")), rate_hz=100, signal="counter", six=True,
                          junk_fraction=0.05, partial_fraction=0.02, seed=4).start()
    sensor = AsciiLineSensor(dev.url)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.health().frames >= 200)
        dev.pause()
        time.sleep(0.15)
        got = sensor.samples_since(0, raw=True)
        vals = np.array([w.vector for w in got])
        idx = vals[:, 0].astype(int)
        sent = dict(dev.sent)
        assert np.all(np.diff(idx) > 0)
        assert set(idx.tolist()) <= set(sent)  # nothing from a junk or cut line
        for i, v in zip(idx, vals, strict=True):
            np.testing.assert_allclose(v, sent[i])
        expected = [i for i in sent if i > idx[0]]  # everything after the first delivered line
        assert len(set(expected) - set(idx.tolist())) <= 0.01 * len(expected)
        h = sensor.health()
        assert h.junk_lines >= dev.n_junk - 1 and h.junk_lines >= 3  # banner + junk + merged cut lines
        assert h.partial_lines >= 1 and h.resyncs == h.junk_lines + h.partial_lines + h.crc_errors
        assert h.state is SensorState.STREAMING or sensor.state is SensorState.STALLED
    finally:
        sensor.stop()
        dev.stop()


def test_driver_single_value_with_checksums_rejects_corrupted_lines() -> None:
    link = FaultyLink(split_reads=True, seed=2)
    dev = FakeAsciiDevice(link, rate_hz=200, signal="counter", six=False, checksum=True, corrupt_fraction=0.05,
                          seed=9).start()
    sensor = AsciiLineSensor(link.open)
    try:
        sensor.start()
        assert wait_for(lambda: sensor.health().frames >= 150)
        dev.pause()
        time.sleep(0.1)
        vals = np.array([w.vector for w in sensor.samples_since(0, raw=True)])
        assert np.all(vals[:, [0, 1, 3, 4, 5]] == 0)
        sent = {round(float(v[2]), 4) for _, v in dev.sent}
        assert {round(float(z), 4) for z in vals[:, 2]} <= sent  # no corrupted line got through
        assert dev.n_corrupt >= 3 and sensor.health().crc_errors >= dev.n_corrupt - 1
    finally:
        sensor.stop()
        dev.stop()


def test_ascii_stall_and_garbage_messages() -> None:
    link = FaultyLink(split_reads=False)
    sensor = AsciiLineSensor(link.open, stall_timeout=0.2, connect_timeout=0.2, garbage_window=0.5)
    try:
        sensor.start()
        for _ in range(40):
            link.write(b"\x8f\x13garbage at the wrong baud rate\r\n")
            time.sleep(0.02)
        assert wait_for(lambda: "in the last 0.5 s" in (sensor.health().last_error or ""))
        h = sensor.health()
        assert h.error_kind is ErrorKind.GARBAGE and "baud rate (115200)" in h.last_error
        assert "ASCII sensor" in h.last_error and h.junk_lines > 10
    finally:
        sensor.stop()
