"""Property-based tests: arbitrary byte streams into every parser and into a running driver thread.

Properties: no exception ever; nothing delivered that fails its CRC (FT 300) or is not a complete valid
line (ASCII); the result does not depend on how the stream is chunked; buffers stay bounded; and valid
frames embedded in arbitrary junk are all delivered, in order.
"""

from __future__ import annotations

import re

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_modbus import crc_bitwise  # the independent bit-by-bit reference
from touchreg.hardware.ascii_sensor import LineParser
from touchreg.hardware.fake_ft300 import FaultyLink
from touchreg.hardware.modbus import STREAM_HEADER, StreamFrameParser, encode_stream_frames
from touchreg.hardware.robotiq import RobotiqFT300
from touchreg.hardware.wrench import SensorState
from waiting import wait_for

# Streams that actually exercise the parser: random bytes with headers, real frames and line pieces mixed in.
frame_values = st.lists(st.floats(-300, 300, allow_nan=False), min_size=6, max_size=6)
ft_piece = st.one_of(
    st.binary(max_size=40),
    st.just(STREAM_HEADER),
    frame_values.map(lambda v: encode_stream_frames(np.array(v))),
    frame_values.map(lambda v: encode_stream_frames(np.array(v))[: len(v) + 3]),  # truncated frame
)
ft_stream = st.lists(ft_piece, max_size=30).map(b"".join)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    idx = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0, *idx], [*idx, len(data)], strict=True)]


@settings(max_examples=300, deadline=None)
@given(stream=ft_stream, cuts=st.lists(st.integers(0, 10_000), max_size=20))
def test_ft300_parser_never_raises_and_never_delivers_a_bad_frame(stream: bytes, cuts: list[int]) -> None:
    p = StreamFrameParser()
    frames = []
    for chunk in chunked(stream, cuts):
        frames += p.feed(chunk)
        assert len(p._buf) < 16
    for f in frames:
        assert len(f) == 16 and f[:2] == STREAM_HEADER
        assert crc_bitwise(f[:14]) == f[14] | f[15] << 8  # independent CRC
        assert f in stream
    assert frames == StreamFrameParser().feed(stream)  # chunking does not matter


@settings(max_examples=200, deadline=None)
@given(junk=st.lists(st.binary(max_size=24), min_size=1, max_size=15),
       values=st.lists(frame_values, min_size=1, max_size=15), cuts=st.lists(st.integers(0, 5000), max_size=10))
def test_every_good_frame_between_junk_is_delivered_in_order(junk: list[bytes], values: list[list[float]],
                                                             cuts: list[int]) -> None:
    good = [encode_stream_frames(np.array(v)) for v in values]
    stream = b"".join(j + g for j, g in zip(junk, good, strict=False)) + b"".join(good[len(junk):])
    p = StreamFrameParser()
    got = [f for c in chunked(stream, cuts) for f in p.feed(c)]
    if all(f in good for f in got):  # unless junk itself formed a CRC-valid frame (p ~ 1/65536 per header)
        assert got == good


line_piece = st.one_of(
    st.binary(max_size=30),
    st.sampled_from([b"\r\n", b"\n", b"\r", b"App Init", b"Tare complete", b"Load_cell output val: ", b","]),
    st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=7).map(
        lambda v: (",".join(f"{x:.3f}" for x in v) + "\r\n").encode()),
)
line_stream = st.lists(line_piece, max_size=40).map(b"".join)
_NUM = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


@settings(max_examples=300, deadline=None)
@given(stream=line_stream, cuts=st.lists(st.integers(0, 10_000), max_size=20))
def test_line_parser_never_raises_and_only_delivers_complete_lines(stream: bytes, cuts: list[int]) -> None:
    p = LineParser(max_line=64)
    rows = [r for c in chunked(stream, cuts) for r in p.feed(c)]
    assert len(p._buf) <= 64
    np.testing.assert_array_equal(np.reshape(rows, (-1, 6)), LineParser(max_line=64).feed(stream))
    # independent check: each reading is the numbers of one complete line of the stream
    complete = re.split(rb"[\r\n]", stream)[:-1]
    candidates = set()
    for line in complete:
        # the whole line, the part after a 'label:', the part before a '*HH' checksum
        for part in (line, line.rsplit(b":", 1)[-1], line.split(b"*", 1)[0], line.rsplit(b":", 1)[-1].split(b"*")[0]):
            nums = [float(x) for x in _NUM.findall(part)]
            if len(nums) == 6:
                candidates.add(tuple(nums))
            elif len(nums) == 1:
                candidates.add((0.0, 0.0, nums[0], 0.0, 0.0, 0.0))
    for r in rows:
        assert np.all(np.isfinite(r))
        assert tuple(float(x) for x in r) in candidates


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=ft_stream)
def test_driver_thread_survives_arbitrary_bytes(stream: bytes) -> None:
    """The real reader thread on a loop:// link with split reads: alive, no ERROR, only CRC-valid frames."""
    link = FaultyLink(split_reads=True, seed=len(stream))
    sensor = RobotiqFT300(link.open, retry_interval=0.05, jam_on_stop=False)
    sensor.start()
    try:
        sentinel = encode_stream_frames(np.array([-1.11, 2.22, -3.33, 0.444, -0.555, 0.666]))
        link.write(stream + sentinel)

        def sentinel_arrived():
            got = sensor.samples_since(0, raw=True)
            return got if got and np.allclose(got[-1].vector, [-1.11, 2.22, -3.33, 0.444, -0.555, 0.666]) else None

        got = wait_for(sentinel_arrived, what="the sentinel frame", step=0.005)
        assert sensor._thread is not None and sensor._thread.is_alive()
        assert sensor.state is not SensorState.ERROR
        fed = stream + sentinel
        for w in got:
            assert encode_stream_frames(w.vector) in fed  # re-encoded, it is a CRC-valid frame of the input
        assert np.allclose(got[-1].vector, [-1.11, 2.22, -3.33, 0.444, -0.555, 0.666])
    finally:
        sensor.stop()
