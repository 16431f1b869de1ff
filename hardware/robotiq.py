"""Robotiq FT 300 / FT 300-S driver (RS-485 behind a USB FTDI adapter, 19200 8N1, Modbus slave 9).

Dialogue (docs/design.md, "Hardware"; after Robotiq's ``rq_sensor_com.cpp``):

1. open the port and write ``START_STREAM`` (Modbus function 16: 0x0200 to register 410); the sensor echoes
   the write and then streams 16-byte frames at about 100 Hz.  Writing it while already streaming is
   harmless, so the driver also re-sends it while the stream is stalled (a sensor that lost power comes
   back in Modbus mode);
2. parse with :class:`~touchreg.hardware.modbus.StreamFrameParser` (header + CRC, one-byte resync);
3. stop with the 0xFF "jam", repeated until the line is quiet.

Zeroing is software only (``bias()``), as in Robotiq's driver.
"""

from __future__ import annotations

import time

import numpy as np
import serial

from .modbus import START_STREAM, STOP_JAM, StreamFrameParser, decode_stream_frames
from .serial_stream import PortFactory, SerialStreamSensor
from .wrench import REAL_CLOCK, Clock

__all__ = ["RobotiqFT300", "FT300_BAUD"]

FT300_BAUD = 19200


class RobotiqFT300(SerialStreamSensor):
    """FT 300 stream reader.  ``port`` is anything ``serial_for_url`` accepts, or a factory callable.

    Timing defaults follow Robotiq's driver: 80 ms without bytes means "stream stopped", 160 ms without a
    valid frame "bad communication"; here ``stall_timeout=0.2`` s without a valid frame gives ``STALLED``,
    and 2 s of bytes without a valid frame gives the baud-rate hint.
    """

    device_name = "FT 300"
    unit_name = "frames"

    def __init__(self, port: str | PortFactory, *, baudrate: int = FT300_BAUD, stall_timeout: float = 0.2,
                 connect_timeout: float = 0.5, garbage_window: float = 2.0, retry_interval: float = 0.5,
                 restart_interval: float = 1.0, read_timeout: float = 0.05, capacity: int = 8192,
                 jam_on_stop: bool = True, name: str | None = None, clock: Clock = REAL_CLOCK) -> None:
        super().__init__(port, baudrate=baudrate, read_timeout=read_timeout, stall_timeout=stall_timeout,
                         connect_timeout=connect_timeout, garbage_window=garbage_window,
                         retry_interval=retry_interval, restart_interval=restart_interval, nominal_rate=100.0,
                         capacity=capacity, name=name, clock=clock)
        self.jam_on_stop = jam_on_stop
        self._parser = StreamFrameParser()

    def _parse(self, data: bytes) -> np.ndarray:
        p = self._parser
        frames = p.feed(data)
        c = self._counts
        c["crc_errors"], c["resyncs"], c["bytes_skipped"] = p.crc_errors, p.resyncs, p.bytes_skipped
        return decode_stream_frames(frames)

    def _reset_parser(self) -> None:
        self._parser.reset()

    def _on_open(self, port: serial.SerialBase) -> None:
        port.write(START_STREAM)
        port.flush()

    def _on_stall(self, port: serial.SerialBase) -> None:
        port.write(START_STREAM)

    def _on_stop(self, port: serial.SerialBase) -> None:
        if not self.jam_on_stop:
            return
        # Robotiq's driver jams until no byte arrives for a while; bound it so stop() stays quick.
        for _ in range(3):
            port.write(STOP_JAM)
            port.flush()
            deadline = time.monotonic() + 0.1
            got = 0
            while time.monotonic() < deadline:
                # Our own jam may come back (loop://, echoing adapters): only other bytes mean "streaming".
                got += len(port.read(max(1, port.in_waiting)).replace(b"\xff", b""))
            if got == 0:
                break
