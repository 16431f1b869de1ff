"""The reader thread every serial sensor driver shares: open, read, parse, supervise, reconnect.

Port handling (docs/design.md, "Hardware"):

* ports come from ``serial.serial_for_url`` (device path, pty, ``loop://``, ``socket://``) or from a
  factory callable (tests pass ``loop://`` objects and fault-injecting wrappers);
* reads take ``max(1, in_waiting)`` bytes, never a large fixed block, because a disconnect inside
  ``read(n)`` loses every byte that call had already received;
* a read/write exception means the port is gone: state ``DISCONNECTED`` at once, the port is closed and
  re-opened every ``retry_interval`` until it comes back (a USB adapter re-plugged, a server restarted);
* no valid frame for ``stall_timeout``: state ``STALLED``, with a message that tells silence (power,
  wiring) from garbage (baud rate, wrong device); the driver may re-send its start command meanwhile.

The thread never raises: every problem becomes a state plus ``health().last_error``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import serial

from .errors import (
    ErrorKind,
    HardwareError,
    explain_open_error,
    explain_read_error,
    no_frames_error,
    silent_error,
)
from .wrench import REAL_CLOCK, BufferedSensor, Clock, SensorState

__all__ = ["PortFactory", "SerialStreamSensor", "open_port"]

PortFactory = Callable[[], serial.SerialBase]


def open_port(url: str, baudrate: int, timeout: float) -> serial.SerialBase:
    """``serial_for_url`` with the settings the drivers want; device paths are locked exclusively."""
    kwargs: dict = {"baudrate": baudrate, "timeout": timeout, "write_timeout": 0.5}
    if "://" not in url:
        kwargs["exclusive"] = True
    return serial.serial_for_url(url, **kwargs)


class SerialStreamSensor(BufferedSensor):
    """Base class: subclasses provide the parser and the device dialogue (start/stall/stop hooks)."""

    device_name = "sensor"
    unit_name = "frames"

    def __init__(self, port: str | PortFactory, *, baudrate: int, read_timeout: float = 0.05,
                 stall_timeout: float = 0.2, connect_timeout: float | None = None,
                 garbage_window: float = 2.0,
                 retry_interval: float = 0.5, restart_interval: float = 1.0, nominal_rate: float = 100.0,
                 capacity: int = 8192, name: str | None = None, clock: Clock = REAL_CLOCK) -> None:
        super().__init__(capacity=capacity, clock=clock)
        self.baudrate = int(baudrate)
        self.read_timeout = float(read_timeout)
        self.stall_timeout = float(stall_timeout)
        self.connect_timeout = float(stall_timeout if connect_timeout is None else connect_timeout)
        self.garbage_window = float(garbage_window)
        self.retry_interval = float(retry_interval)
        self.restart_interval = float(restart_interval)
        self.nominal_rate = float(nominal_rate)
        if isinstance(port, str):
            self.url = port
            self._factory: PortFactory = lambda: open_port(port, self.baudrate, self.read_timeout)
        else:
            self.url = name or "the port"
            self._factory = port
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: serial.SerialBase | None = None

    # -- hooks ------------------------------------------------------------------------------------------
    def _parse(self, data: bytes) -> np.ndarray:
        """Bytes -> (k,6) raw values of the complete valid frames; update self._counts."""
        raise NotImplementedError

    def _reset_parser(self) -> None:
        """Forget a partial frame/line (the port was re-opened)."""

    def _bad_units(self) -> int:
        """Cumulative count of rejected frames/lines, for the garbage message."""
        return self._counts["crc_errors"]

    def _on_open(self, port: serial.SerialBase) -> None:
        """Start the device streaming (called after every successful open)."""

    def _on_stall(self, port: serial.SerialBase) -> None:
        """Called every ``restart_interval`` while stalled (e.g. re-send the start command)."""

    def _on_stop(self, port: serial.SerialBase) -> None:
        """Called once before the port is closed by ``stop()``."""

    # -- lifecycle --------------------------------------------------------------------------------------
    def _open(self) -> serial.SerialBase:
        try:
            port = self._factory()
        except Exception as exc:  # noqa: BLE001 - every open failure becomes one clear message
            raise explain_open_error(self.url, exc, self.device_name) from exc
        if port.timeout is None or port.timeout > self.read_timeout:
            port.timeout = self.read_timeout  # a blocking read would make stop() hang
        return port

    def start(self, retry: bool = False) -> None:
        """Open the port and start the reader thread.

        With ``retry=False`` (the default) a port that cannot be opened raises :class:`HardwareError` with
        the message to show; with ``retry=True`` the thread keeps trying (state ``DISCONNECTED``).
        """
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_evt.clear()
        self._set_state(SensorState.CONNECTING, clear_error=True)
        port = None
        try:
            port = self._open()
        except HardwareError as err:
            if not retry:
                self._set_state(SensorState.STOPPED, err)
                raise
            self._set_state(SensorState.DISCONNECTED, err)
        self._thread = threading.Thread(target=self._run, args=(port,), name=f"{self.device_name} reader",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop streaming (device stop command), close the port, join the thread."""
        self._stop_evt.set()
        th = self._thread
        if th is not None:
            th.join(timeout)
        self._thread = None
        self._set_state(SensorState.STOPPED)

    def __enter__(self) -> SerialStreamSensor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @staticmethod
    def _close_quietly(port: serial.SerialBase | None) -> None:
        if port is None:
            return
        try:
            port.close()
        except Exception:  # noqa: BLE001 - closing a dead port may fail; nothing left to do
            pass

    # -- the reader thread ------------------------------------------------------------------------------
    def _run(self, port: serial.SerialBase | None) -> None:
        clock = self._clock
        ever_opened = port is not None
        last_frame_t = last_restart_t = clock.now()
        bad_at_last_frame = self._bad_units()
        bytes_since_frame = 0
        garbage_reported = False
        last_pub_t = -np.inf
        if port is not None:
            self._safe_hook(self._on_open, port)
        while not self._stop_evt.is_set():
            try:
                if port is None:
                    try:
                        port = self._open()
                    except HardwareError as err:
                        self._set_state(SensorState.DISCONNECTED, err)
                        self._stop_evt.wait(self.retry_interval)
                        continue
                    if ever_opened:
                        self._counts["reconnects"] += 1
                    ever_opened = True
                    self._reset_parser()
                    self._set_state(SensorState.CONNECTING)
                    self._safe_hook(self._on_open, port)
                    last_frame_t = last_restart_t = clock.now()
                    bad_at_last_frame, bytes_since_frame, garbage_reported = self._bad_units(), 0, False
                try:
                    waiting = port.in_waiting
                    data = port.read(max(1, waiting))
                except Exception as exc:  # noqa: BLE001 - SerialException, OSError, TypeError on a dead fd
                    err = explain_read_error(self.url, exc, self.device_name)
                    self._set_state(SensorState.DISCONNECTED, err)
                    self._close_quietly(port)
                    port = None
                    self._stop_evt.wait(min(self.retry_interval, 0.05))
                    continue
                now = clock.now()
                if data:
                    vals = self._parse(data)
                    k = len(vals)
                    if k:
                        # Frames read together arrived over the last k periods (USB latency batches them).
                        t = now - (k - 1 - np.arange(k)) / self.nominal_rate
                        t = np.maximum(t, last_pub_t + 1e-6 * (1 + np.arange(k)))
                        last_pub_t = float(t[-1])
                        self._publish(t, vals)
                        last_frame_t = now
                        bad_at_last_frame, bytes_since_frame, garbage_reported = self._bad_units(), 0, False
                        if self._state is not SensorState.STREAMING:
                            self._set_state(SensorState.STREAMING, clear_error=True)
                    else:
                        bytes_since_frame += len(data)
                garbage_reported = self._supervise(now, last_frame_t, bytes_since_frame, bad_at_last_frame,
                                                   garbage_reported)
                if self._state is SensorState.STALLED and now - last_restart_t >= self.restart_interval:
                    last_restart_t = now
                    self._safe_hook(self._on_stall, port)
            except Exception as exc:  # noqa: BLE001 - the reader thread must never die
                self._set_state(SensorState.ERROR, HardwareError(
                    f"internal error in the {self.device_name} reader ({type(exc).__name__}: {exc}) — "
                    f"please report it; restarting the connection", ErrorKind.OTHER, self.url, exc))
                self._close_quietly(port)
                port = None
                self._stop_evt.wait(self.retry_interval)
        if port is not None:
            self._safe_hook(self._on_stop, port)
            self._close_quietly(port)

    def _supervise(self, now: float, last_frame_t: float, bytes_since_frame: int,
                   bad_at_last_frame: int, garbage_reported: bool) -> bool:
        """Turn "no valid frame for a while" into STALLED with the right hint (silence vs. garbage).

        Returns whether the long-window diagnosis has been reported (it is reported once per outage)."""
        quiet = now - last_frame_t
        limit = self.connect_timeout if self._state is SensorState.CONNECTING else self.stall_timeout
        if quiet < limit:
            return garbage_reported
        n_bad = self._bad_units() - bad_at_last_frame
        if quiet >= self.garbage_window and not garbage_reported:
            err = (no_frames_error(self.url, self.garbage_window, n_bad, self.device_name, self.baudrate,
                                   self.unit_name, bytes_since_frame) if bytes_since_frame else
                   silent_error(self.url, self.garbage_window, self.device_name))
            self._set_state(SensorState.STALLED, err)
            return True
        elif self._state in (SensorState.STREAMING, SensorState.CONNECTING):
            if bytes_since_frame:
                msg = (f"{self.device_name} on {self.url}: {bytes_since_frame} bytes but no valid "
                       f"{self.unit_name} for {quiet:.1f} s — wrong baud rate ({self.baudrate}) or not an "
                       f"{self.device_name}? Still trying")
                kind = ErrorKind.GARBAGE
            else:
                msg = (f"{self.device_name} stream on {self.url} stalled: no data for {quiet:.1f} s — check "
                       f"the sensor's power and cable; waiting for it to resume")
                kind = ErrorKind.SILENT
            self._set_state(SensorState.STALLED, HardwareError(msg, kind, self.url))
        return garbage_reported

    def _safe_hook(self, hook: Callable[[serial.SerialBase], None], port: serial.SerialBase) -> None:
        """Device dialogue writes may fail on a dying port; the next read reports the disconnect."""
        try:
            hook(port)
        except Exception:  # noqa: BLE001
            pass
