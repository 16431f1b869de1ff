"""ASCII line sensor: DIY load cells (HX711 + Arduino) and test rigs that print one reading per line.

Line format (terminated by LF, CR or CR LF)::

    fx fy fz tx ty tz          six numbers, N and N·m, separated by commas, semicolons or white space
    f                          one number: the force along the probe axis (``axis``, default +z)
    Load_cell output val: f    an optional leading ``label:`` is ignored (stock HX711_ADC sketches)
    1.0,2.0,3.0,0,0,0*4B       an optional NMEA-style ``*HH`` suffix: XOR of the characters before '*';
                               a mismatch counts as a CRC error and the line is dropped

Anything else — banners (``App Init``, ``Tare complete``), text, lines with another count of numbers, cut
lines — is skipped and counted (``junk_lines``, ``partial_lines``).  The first line after every (re)open is
always dropped as partial: the port may have been opened mid-line, and a cut ``123.4`` would read ``3.4``.
Arduinos reset when the port opens (DTR), hence the generous ``connect_timeout``.
"""

from __future__ import annotations

import re

import numpy as np

from .serial_stream import PortFactory, SerialStreamSensor
from .wrench import REAL_CLOCK, Clock

__all__ = ["LineParser", "AsciiLineSensor", "axis_vector"]

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_SEP = re.compile(r"[,;\s]+")
_LABEL = re.compile(r"[A-Za-z_][\w .\-]*:\s*")
_CHECKSUM = re.compile(r"(.*)\*([0-9A-Fa-f]{2})\Z")
_TERMINATORS = re.compile(rb"[\r\n]")


def axis_vector(axis: str) -> np.ndarray:
    """'z', '-z', 'x', ... -> the (6,) wrench direction a single-number reading is put on."""
    a = axis.strip().lower()
    sign = -1.0 if a.startswith("-") else 1.0
    name = a.lstrip("+-")
    names = ["x", "y", "z", "tx", "ty", "tz"]
    if name not in names:
        raise ValueError(f"axis must be one of x, y, z, tx, ty, tz (optionally with '-'), not {axis!r}")
    v = np.zeros(6)
    v[names.index(name)] = sign
    return v


class LineParser:
    """Incremental parser for the line format above; ``feed(bytes) -> (k,6)`` readings in N and N·m."""

    def __init__(self, axis: str = "z", force_scale: float = 1.0, torque_scale: float = 1.0,
                 max_line: int = 256, drop_first: bool = True) -> None:
        self.axis = axis_vector(axis)
        self.scale = np.array([force_scale] * 3 + [torque_scale] * 3, dtype=float)
        self.max_line = int(max_line)
        self._buf = bytearray()
        self._drop_next = drop_first
        self._discarding = False  # inside an overlong line: skip to its end
        self.lines = 0
        self.junk_lines = 0
        self.partial_lines = 0
        self.crc_errors = 0

    def reset(self) -> None:
        """The port was (re)opened: forget the partial line and drop the next (possibly cut) one."""
        if self._buf:
            self.partial_lines += 1
        self._buf.clear()
        self._drop_next = True
        self._discarding = False

    def parse_line(self, text: str) -> np.ndarray | None:
        """One line (without terminator) -> (6,) reading, or None if it is not one (counters updated)."""
        line = text.strip()
        m = _CHECKSUM.match(line)
        if m:
            body, want = m.group(1), int(m.group(2), 16)
            got = 0
            for ch in body.encode("ascii"):
                got ^= ch
            if got != want:
                self.crc_errors += 1
                return None
            line = body.strip()
        lab = _LABEL.match(line)
        if lab:
            line = line[lab.end():]
        tokens = [tok for tok in _SEP.split(line) if tok]
        if len(tokens) not in (1, 6) or not all(_NUMBER.match(tok) for tok in tokens):
            self.junk_lines += 1
            return None
        nums = np.array([float(tok) for tok in tokens])
        vec = self.axis * nums[0] + 0.0 if len(nums) == 1 else nums  # + 0.0: no -0.0 in the output
        return vec * self.scale

    def feed(self, data: bytes) -> np.ndarray:
        """Bytes -> (k,6) readings of the complete lines.  The result does not depend on how the stream is
        chunked: a line longer than ``max_line`` is rejected whether it arrives whole or in pieces."""
        buf = self._buf
        buf += data
        parts = _TERMINATORS.split(bytes(buf))
        rest = parts.pop()  # after the last terminator: incomplete
        out = []
        for raw in parts:
            if self._discarding:  # the tail of an overlong line, already counted
                self._discarding = False
                continue
            if len(raw) > self.max_line:
                self._reject_overlong()
                continue
            if not raw.strip():
                continue  # the empty piece between CR and LF, or a blank line
            if self._drop_next:
                self._drop_next = False
                self.partial_lines += 1
                continue
            try:
                text = raw.decode("ascii")
            except UnicodeDecodeError:
                self.junk_lines += 1
                continue
            vec = self.parse_line(text)
            if vec is not None:
                out.append(vec)
        if len(rest) > self.max_line:
            if not self._discarding:  # count an overlong line once, however many feeds it spans
                self._reject_overlong()
            self._discarding = True
            rest = b""
        buf[:] = rest
        self.lines += len(out)
        return np.array(out).reshape(-1, 6)

    def _reject_overlong(self) -> None:
        self.partial_lines += 1
        self._drop_next = False  # an overlong first line is the cut line the drop was meant for


class AsciiLineSensor(SerialStreamSensor):
    """A sensor that prints one reading per line (see module docstring for the format).

    ``force_scale`` / ``torque_scale`` convert the printed numbers to N / N·m (e.g. 9.81 for kg);
    ``axis`` says where a single number goes (a load cell along the probe: ``z``; compression positive).
    Health: ``resyncs`` counts skipped lines, ``crc_errors`` lines whose ``*HH`` checksum failed.
    """

    device_name = "ASCII sensor"
    unit_name = "readings"

    def __init__(self, port: str | PortFactory, *, baudrate: int = 115200, axis: str = "z",
                 force_scale: float = 1.0, torque_scale: float = 1.0, stall_timeout: float = 1.0,
                 connect_timeout: float = 3.0, garbage_window: float = 3.0, retry_interval: float = 0.5,
                 read_timeout: float = 0.05, nominal_rate: float = 80.0, capacity: int = 8192,
                 name: str | None = None, clock: Clock = REAL_CLOCK) -> None:
        super().__init__(port, baudrate=baudrate, read_timeout=read_timeout, stall_timeout=stall_timeout,
                         connect_timeout=connect_timeout, garbage_window=garbage_window,
                         retry_interval=retry_interval, restart_interval=1e9, nominal_rate=nominal_rate,
                         capacity=capacity, name=name, clock=clock)
        self._parser = LineParser(axis, force_scale, torque_scale)

    def _parse(self, data: bytes) -> np.ndarray:
        p = self._parser
        vals = p.feed(data)
        c = self._counts
        c["crc_errors"], c["junk_lines"], c["partial_lines"] = p.crc_errors, p.junk_lines, p.partial_lines
        c["resyncs"] = p.crc_errors + p.junk_lines + p.partial_lines
        return vals

    def _bad_units(self) -> int:
        p = self._parser
        return p.crc_errors + p.junk_lines + p.partial_lines

    def _reset_parser(self) -> None:
        self._parser.reset()
