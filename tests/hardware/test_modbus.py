"""CRC-16/MODBUS, the FT 300 command frames, and the resynchronizing stream parser."""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.hardware.modbus import (
    FRAME_LEN,
    START_STREAM,
    START_STREAM_REPLY,
    STREAM_HEADER,
    StreamFrameParser,
    crc16_modbus,
    decode_stream_frames,
    encode_stream_frames,
    fc03_read_holding,
    frame_crc_ok,
)


def crc_bitwise(data: bytes) -> int:
    """Independent reference: the textbook bit-by-bit CRC-16/MODBUS (reflected 0xA001, init 0xFFFF)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def test_crc_check_value_and_published_frames() -> None:
    assert crc16_modbus(b"123456789") == 0x4B37
    assert START_STREAM == bytes.fromhex("09 10 01 9A 00 01 02 02 00 CD CA")
    assert fc03_read_holding(9, 180, 6) == bytes.fromhex("09 03 00 B4 00 06 84 A6")
    assert START_STREAM_REPLY[:6] == bytes.fromhex("09 10 01 9A 00 01")
    assert crc16_modbus(START_STREAM_REPLY) == 0  # a message followed by its CRC checks to zero


def test_crc_table_matches_bitwise_reference() -> None:
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 14, 100):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16_modbus(data) == crc_bitwise(data)


def test_encode_decode_roundtrip_and_layout() -> None:
    vals = np.array([[1.23, -4.5, 300.0, 0.1, -0.2, 0.003], [0, 0, 0, 0, 0, 0],
                     [-327.68, 327.67, 0, -32.768, 32.767, 0]])
    frames = encode_stream_frames(vals)
    assert len(frames) == 3 * FRAME_LEN
    f0 = frames[:16]
    assert f0[:2] == STREAM_HEADER
    assert int.from_bytes(f0[2:4], "little", signed=True) == 123  # Fx in 0.01 N, little-endian
    assert int.from_bytes(f0[12:14], "little", signed=True) == 3  # Mz in 0.001 N·m
    assert crc_bitwise(f0[:14]) == f0[14] | f0[15] << 8  # CRC low byte first
    split = [frames[i:i + 16] for i in range(0, len(frames), 16)]
    assert all(frame_crc_ok(f) for f in split)
    np.testing.assert_allclose(decode_stream_frames(split), vals, atol=1e-12)


def test_saturates_instead_of_wrapping() -> None:
    out = decode_stream_frames([encode_stream_frames(np.array([1000.0, -1000.0, 0, 50.0, 0, 0]))])
    np.testing.assert_allclose(out[0, :4], [327.67, -327.68, 0, 32.767])


def test_parser_reference_scenario() -> None:
    """A loop:// run: junk, a good frame, a bad-CRC frame, a truncated frame."""
    good = encode_stream_frames(np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]))
    bad = bytearray(encode_stream_frames(np.array([4.0, 5.0, 6.0, 0, 0, 0])))
    bad[5] ^= 0x40
    junk = b"\x00\x13garbage\xff"
    stream = junk + good + bytes(bad) + good[:7]
    p = StreamFrameParser()
    frames = p.feed(stream)
    assert frames == [good]
    assert p.crc_errors == 1
    assert p.bytes_skipped == len(junk) + 16  # the junk, then the bad frame byte by byte
    assert len(p._buf) == 7  # the truncated frame waits for its rest
    frames = p.feed(good[7:])
    assert frames == [good]


def test_corrupted_frame_never_costs_the_next_good_frame() -> None:
    vals = np.arange(60, dtype=float).reshape(10, 6) / 10
    frames = [encode_stream_frames(v) for v in vals]
    stream = bytearray()
    for i, f in enumerate(frames):
        if i % 3 == 1:
            f = bytearray(f)
            f[15 - i % 14] ^= 0x01
            f = bytes(f)
        stream += f
    p = StreamFrameParser()
    got = p.feed(bytes(stream))
    assert got == [f for i, f in enumerate(frames) if i % 3 != 1]
    assert p.crc_errors >= 3


def test_false_header_inside_payload_and_dropped_byte() -> None:
    # Fx = 200.00 N is 20000 = 0x4E20 -> bytes 20 4E inside the payload: a false header when out of sync.
    tricky = encode_stream_frames(np.array([200.0, 200.0, 0.0, 0, 0, 0]))
    assert tricky[2:4] == STREAM_HEADER
    nxt = encode_stream_frames(np.array([1.0, 0, 0, 0, 0, 0]))
    p = StreamFrameParser()
    # a frame missing its first byte puts the parser on the false header first
    assert p.feed(tricky[1:] + nxt + tricky) == [nxt, tricky]


def test_chunking_does_not_change_the_result() -> None:
    rng = np.random.default_rng(3)
    parts = []
    for _ in range(50):
        parts.append(rng.integers(0, 256, int(rng.integers(0, 10)), dtype=np.uint8).tobytes())
        parts.append(encode_stream_frames(rng.normal(0, 50, 6)))
    stream = b"".join(parts)
    whole = StreamFrameParser().feed(stream)
    p = StreamFrameParser()
    byte_by_byte = [f for i in range(len(stream)) for f in p.feed(stream[i:i + 1])]
    assert byte_by_byte == whole
    assert len(whole) >= 50


@pytest.mark.parametrize("n", [0, 1, 15, 16, 17, 1000])
def test_buffer_stays_bounded(n: int) -> None:
    p = StreamFrameParser()
    p.feed(b"\x20\x4e" * n + b"\x20")
    assert len(p._buf) < FRAME_LEN
