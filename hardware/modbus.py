"""CRC-16/MODBUS, the few Modbus RTU frames the FT 300 needs, and the resynchronizing stream-frame parser.

Robotiq FT 300 / FT 300-S stream frame (docs/design.md, "Hardware"; Robotiq's ``rq_sensor_com.cpp``)::

    offset 0   2 bytes   header 0x20 0x4E
    offset 2  12 bytes   Fx, Fy, Fz, Mx, My, Mz as int16 little-endian; forces /100 -> N, torques /1000 -> N·m
    offset 14  2 bytes   CRC-16/MODBUS over bytes 0..13, low byte first

The parser follows Robotiq's driver, not ``read_until(header)``: find the header, check the CRC, and on a
failure drop **one** byte and search again, so a corrupted frame never costs the good frame after it and a
frame whose CRC fails is never delivered.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "crc16_modbus",
    "with_crc",
    "fc16_write_registers",
    "fc03_read_holding",
    "START_STREAM",
    "START_STREAM_REPLY",
    "STOP_JAM",
    "STREAM_HEADER",
    "FRAME_LEN",
    "FORCE_SCALE",
    "TORQUE_SCALE",
    "encode_stream_frames",
    "decode_stream_frames",
    "frame_crc_ok",
    "StreamFrameParser",
]

FT300_SLAVE_ID = 9
REG_STREAM = 410  # output select; writing 0x0200 starts the stream
STREAM_HEADER = b"\x20\x4e"
FRAME_LEN = 16
FORCE_SCALE = 100.0  # counts per newton
TORQUE_SCALE = 1000.0  # counts per newton-metre


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _make_table()


def crc16_modbus(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MODBUS: reflected polynomial 0xA001, init 0xFFFF, no final XOR (check value 0x4B37)."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for b in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def with_crc(payload: bytes) -> bytes:
    """Append the Modbus CRC, low byte first."""
    crc = crc16_modbus(payload)
    return bytes(payload) + bytes((crc & 0xFF, crc >> 8))


def fc16_write_registers(slave: int, address: int, values: list[int]) -> bytes:
    """Modbus RTU function 16 (write multiple holding registers), values big-endian."""
    body = bytearray((slave, 0x10, address >> 8, address & 0xFF, 0, len(values), 2 * len(values)))
    for v in values:
        body += bytes((v >> 8 & 0xFF, v & 0xFF))
    return with_crc(bytes(body))


def fc03_read_holding(slave: int, address: int, count: int) -> bytes:
    """Modbus RTU function 3 (read holding registers)."""
    return with_crc(bytes((slave, 0x03, address >> 8, address & 0xFF, count >> 8, count & 0xFF)))


#: ``09 10 01 9A 00 01 02 02 00 CD CA``: write 0x0200 to register 410 of slave 9.
START_STREAM = fc16_write_registers(FT300_SLAVE_ID, REG_STREAM, [0x0200])
#: The sensor's echo of the write: slave, function, address, count + CRC.
START_STREAM_REPLY = with_crc(START_STREAM[:6])
#: The "jam" that makes the sensor leave stream mode (Robotiq's driver sends 50 x 0xFF, repeatedly).
STOP_JAM = b"\xff" * 50


def encode_stream_frames(values: np.ndarray) -> bytes:
    """(k,6) [N, N, N, N·m, N·m, N·m] -> k concatenated 16-byte stream frames (saturating at int16)."""
    v = np.atleast_2d(np.asarray(values, dtype=float))
    scale = np.array([FORCE_SCALE] * 3 + [TORQUE_SCALE] * 3)
    counts = np.clip(np.rint(v * scale), -32768, 32767).astype("<i2")
    out = bytearray()
    for row in counts:
        out += with_crc(STREAM_HEADER + row.tobytes())
    return bytes(out)


def decode_stream_frames(frames: list[bytes]) -> np.ndarray:
    """Valid 16-byte frames -> (k,6) values in N and N·m (vectorized over the frames)."""
    if not frames:
        return np.empty((0, 6))
    raw = np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(len(frames), FRAME_LEN)
    counts = raw[:, 2:14].copy().view("<i2").astype(float)
    return counts / np.array([FORCE_SCALE] * 3 + [TORQUE_SCALE] * 3)


def frame_crc_ok(frame: bytes) -> bool:
    return len(frame) == FRAME_LEN and frame[:2] == STREAM_HEADER and \
        crc16_modbus(frame[:14]) == (frame[14] | frame[15] << 8)


class StreamFrameParser:
    """Incremental, resynchronizing parser for FT 300 stream frames.

    ``feed(bytes)`` returns the complete frames whose CRC checks, in stream order.  Counters:
    ``frames``, ``crc_errors`` (header found, CRC wrong), ``resyncs`` (times sync was lost after a valid
    frame and bytes had to be skipped to reach the next one; the alignment to the very first frame, e.g.
    past the start command's echo, does not count), ``bytes_skipped``.  The internal buffer never exceeds one
    frame, whatever is fed.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._synced = False  # until the first valid frame: skipping to it (echo, half frame) is no resync
        self.frames = 0
        self.crc_errors = 0
        self.resyncs = 0
        self.bytes_skipped = 0

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        self.bytes_skipped += n
        if self._synced:
            self.resyncs += 1
            self._synced = False

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect the stream restarts somewhere else)."""
        self._skip(len(self._buf))
        self._buf.clear()
        self._synced = False

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out: list[bytes] = []
        pos, n = 0, len(buf)
        while True:
            i = buf.find(STREAM_HEADER, pos)
            if i < 0:
                # Keep a trailing 0x20: it may be the first half of the next header.
                keep = n - 1 if n > pos and buf[-1] == STREAM_HEADER[0] else n
                self._skip(keep - pos)
                pos = keep
                break
            self._skip(i - pos)
            pos = i
            if n - i < FRAME_LEN:
                break  # wait for the rest of this frame
            frame = bytes(buf[i:i + FRAME_LEN])
            if crc16_modbus(frame[:14]) == (frame[14] | frame[15] << 8):
                out.append(frame)
                pos = i + FRAME_LEN
                self._synced = True
            else:
                self.crc_errors += 1
                self._skip(1)  # drop only the false/corrupt header byte: the next frame may start inside
                pos = i + 1
        del buf[:pos]
        self.frames += len(out)
        return out
