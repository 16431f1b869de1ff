"""Wrenches, the ``ForceSensor`` protocol, sensor health, and the sample ring buffer all drivers share.

Frames and units
----------------
A :class:`Wrench` is (fx, fy, fz) in newtons and (tx, ty, tz) in newton-metres.  Drivers deliver it **in
the sensor frame**; the app wraps every sensor in :class:`touchreg.hardware.frames.RobotFrameSensor`, whose
wrenches are in robot axes (wrist orientation x mount rotation), so the contact detector can project them
on a robot-frame approach direction.  ``t`` is a ``time.monotonic()`` stamp (the simulated sensor uses its world clock),
``seq`` a per-sensor sample counter starting at 1, so ``samples_since(0)`` returns everything kept.

Threading model
---------------
Drivers run one daemon reader thread that calls :meth:`BufferedSensor._publish`; readers (the app's 30 Hz
display, the contact detector) call :meth:`latest` / :meth:`samples_since` from other threads.  Nothing here
raises out of a reader thread: errors become :class:`SensorState` and ``health().last_error``.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import ErrorKind, HardwareError

__all__ = [
    "Clock",
    "REAL_CLOCK",
    "Wrench",
    "SensorState",
    "SensorHealth",
    "ForceSensor",
    "BufferedSensor",
    "wrenches_to_array",
]


class Clock(Protocol):
    """Time source.  Real hardware: ``time.monotonic``/``time.sleep``; the simulation steps its world."""

    def now(self) -> float: ...

    def sleep(self, dt: float) -> None: ...


class _RealClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        time.sleep(max(0.0, dt))


REAL_CLOCK: Clock = _RealClock()


@dataclasses.dataclass(frozen=True, slots=True)
class Wrench:
    """One force/torque sample: N and N·m in the sensor frame, monotonic time ``t`` [s], sequence ``seq``."""

    t: float
    seq: int
    fx: float
    fy: float
    fz: float
    tx: float
    ty: float
    tz: float

    @property
    def force(self) -> np.ndarray:
        return np.array([self.fx, self.fy, self.fz])

    @property
    def torque(self) -> np.ndarray:
        return np.array([self.tx, self.ty, self.tz])

    @property
    def vector(self) -> np.ndarray:
        """(6,) [fx, fy, fz, tx, ty, tz]."""
        return np.array([self.fx, self.fy, self.fz, self.tx, self.ty, self.tz])

    def as_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_vector(cls, t: float, seq: int, v: Sequence[float]) -> Wrench:
        return cls(float(t), int(seq), *(float(x) for x in v[:6]))


def wrenches_to_array(samples: Sequence[Wrench]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N,), seq (N,), values (N,6)) from a list of wrenches (the frame conversion works on arrays)."""
    if not samples:
        return np.empty(0), np.empty(0, dtype=np.int64), np.empty((0, 6))
    t = np.fromiter((w.t for w in samples), float, len(samples))
    seq = np.fromiter((w.seq for w in samples), np.int64, len(samples))
    vals = np.array([(w.fx, w.fy, w.fz, w.tx, w.ty, w.tz) for w in samples], dtype=float)
    return t, seq, vals


class SensorState(enum.Enum):
    STOPPED = "stopped"  # not started, or stopped by the user
    CONNECTING = "connecting"  # port open (or being opened), waiting for the first valid frame
    STREAMING = "streaming"  # valid frames arriving
    STALLED = "stalled"  # port open but no valid frame for ``stall_timeout`` (silence or garbage)
    DISCONNECTED = "disconnected"  # port lost (unplugged); reopening it periodically
    ERROR = "error"  # an unexpected internal problem; see health().last_error


@dataclasses.dataclass(frozen=True)
class SensorHealth:
    """What the app shows next to the live wrench.  Counters are cumulative since ``start()``."""

    state: SensorState
    rate_hz: float  # delivered samples per second over the last ~1 s
    frames: int  # samples delivered (valid frames / readings)
    crc_errors: int  # frames (or checksummed lines) rejected by their CRC
    resyncs: int  # times the parser lost sync and searched for the next header (ascii: lines skipped)
    bytes_skipped: int  # bytes discarded while searching
    junk_lines: int = 0  # ascii: lines that were not readings (banners, text)
    partial_lines: int = 0  # ascii: cut lines (first line after open, overlong lines)
    reconnects: int = 0  # successful re-opens after a disconnect
    last_error: str | None = None  # the user-facing message of the latest problem (None when healthy)
    error_kind: ErrorKind | None = None
    age_s: float | None = None  # time since the newest sample, None before the first

    def counters(self) -> dict[str, int]:
        """The health line of ``touchreg sensor --json``."""
        return {"frames": self.frames, "crc_errors": self.crc_errors, "resyncs": self.resyncs}


@runtime_checkable
class ForceSensor(Protocol):
    """A force/torque sensor as the app and the contact detector see it (see module docstring for frames)."""

    @property
    def state(self) -> SensorState: ...

    @property
    def last_seq(self) -> int: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def latest(self, raw: bool = False) -> Wrench | None: ...

    def samples_since(self, seq: int, raw: bool = False) -> list[Wrench]: ...

    def read(self, timeout: float = 1.0, raw: bool = False) -> Wrench: ...

    def bias(self, n: int = 50, timeout: float = 2.0) -> np.ndarray: ...

    def clear_bias(self) -> None: ...

    def health(self) -> SensorHealth: ...


class BufferedSensor:
    """Ring buffer + software bias + health bookkeeping shared by all drivers.

    Subclasses call :meth:`_publish` from their reader thread (or simulation step) and :meth:`_set_state`.
    The buffer keeps the last ``capacity`` samples; ``samples_since(seq)`` lets the detector see every
    sample even when it is polled more slowly than the sensor streams.
    """

    def __init__(self, capacity: int = 8192, clock: Clock = REAL_CLOCK) -> None:
        self._clock = clock
        self._cap = int(capacity)
        self._vals = np.zeros((self._cap, 6))
        self._t = np.zeros(self._cap)
        self._next_seq = 1  # seq of the next published sample
        self._cond = threading.Condition()
        self._bias = np.zeros(6)
        self._state = SensorState.STOPPED
        self._state_history: collections.deque[tuple[float, SensorState]] = collections.deque(maxlen=256)
        self._last_error: HardwareError | None = None
        self._counts = collections.Counter()

    # -- publishing (driver side) -------------------------------------------------------------------------
    def _publish(self, t: np.ndarray, values: np.ndarray) -> None:
        """Append samples (times (k,), values (k,6) raw N / N·m); wakes waiting readers."""
        k = len(t)
        if k == 0:
            return
        with self._cond:
            self._counts["frames"] += k
            if k > self._cap:  # more than the buffer holds: keep the newest, their seq stays exact
                t, values = t[-self._cap:], values[-self._cap:]
                self._next_seq += k - self._cap
                k = self._cap
            idx = (self._next_seq - 1 + np.arange(k)) % self._cap
            self._vals[idx] = values
            self._t[idx] = t
            self._next_seq += k
            self._cond.notify_all()

    def _set_state(self, state: SensorState, error: HardwareError | None = None, clear_error: bool = False
                   ) -> None:
        with self._cond:
            if error is not None:
                self._last_error = error
            elif clear_error:
                self._last_error = None
            if state is not self._state:
                self._state = state
                self._state_history.append((time.monotonic(), state))
                self._cond.notify_all()

    # -- reading (app side) ---------------------------------------------------------------------------
    @property
    def state(self) -> SensorState:
        return self._state

    def state_history(self) -> list[tuple[float, SensorState]]:
        """(time.monotonic(), new state) for each state change, oldest first (bounded)."""
        with self._cond:
            return list(self._state_history)

    def _wrench_at(self, seq: int, raw: bool) -> Wrench:
        i = (seq - 1) % self._cap
        v = self._vals[i] if raw else self._vals[i] - self._bias
        return Wrench(float(self._t[i]), seq, *(float(x) for x in v))

    def latest(self, raw: bool = False) -> Wrench | None:
        """The newest sample (bias subtracted unless ``raw``), or None before the first."""
        with self._cond:
            if self._next_seq == 1:
                return None
            return self._wrench_at(self._next_seq - 1, raw)

    @property
    def last_seq(self) -> int:
        """Sequence number of the newest sample (0 before the first)."""
        return self._next_seq - 1

    def arrays_since(self, seq: int, raw: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(seq (N,), t (N,), values (N,6)) of every kept sample with sequence number > ``seq``."""
        with self._cond:
            first = max(int(seq) + 1, self._next_seq - self._cap, 1)
            seqs = np.arange(first, self._next_seq, dtype=np.int64)
            idx = (seqs - 1) % self._cap
            vals = self._vals[idx].copy()
            if not raw:
                vals -= self._bias
            return seqs, self._t[idx].copy(), vals

    def samples_since(self, seq: int, raw: bool = False) -> list[Wrench]:
        """Every kept sample with sequence number > ``seq``, oldest first (the detector's feed)."""
        seqs, t, vals = self.arrays_since(seq, raw)
        return [Wrench(float(ti), int(si), *map(float, vi)) for si, ti, vi in zip(seqs, t, vals, strict=True)]

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` (checked under the lock) or timeout; the simulation overrides this."""
        with self._cond:
            return self._cond.wait_for(predicate, timeout)

    def read(self, timeout: float = 1.0, raw: bool = False) -> Wrench:
        """Wait for the next new sample and return it."""
        after = self._next_seq
        if not self._wait(lambda: self._next_seq > after, timeout):
            raise self._timeout_error(f"no sample within {timeout:g} s")
        got = self.samples_since(after - 1, raw)
        return got[0] if got else self.latest(raw)  # type: ignore[return-value]

    def bias(self, n: int = 50, timeout: float = 2.0) -> np.ndarray:
        """Software tare: average the next ``n`` raw samples and subtract that from now on (returns it)."""
        after = self._next_seq - 1
        if not self._wait(lambda: self._next_seq - 1 - after >= n, timeout):
            raise self._timeout_error(f"only {self._next_seq - 1 - after} of {n} samples for the bias "
                                      f"within {timeout:g} s")
        _, _, vals = self.arrays_since(after, raw=True)
        b = vals[:n].mean(axis=0)
        with self._cond:
            self._bias = b
        return b.copy()

    def set_bias(self, values: Sequence[float]) -> None:
        with self._cond:
            self._bias = np.asarray(values, dtype=float).reshape(6).copy()

    def clear_bias(self) -> None:
        self.set_bias(np.zeros(6))

    @property
    def bias_values(self) -> np.ndarray:
        return self._bias.copy()

    def _timeout_error(self, what: str) -> HardwareError:
        err = self._last_error
        hint = f": {err.message}" if err is not None else f" (sensor state: {self._state.value})"
        return HardwareError(f"sensor timed out — {what}{hint}", ErrorKind.TIMEOUT)

    def _rate(self, window: float = 1.0) -> float:
        """Delivered samples per second over the newest ``window`` seconds of the buffer."""
        n = min(self._next_seq - 1, self._cap)
        if n < 2:
            return 0.0
        last = self._next_seq - 1
        seqs = np.arange(last - n + 1, last + 1)
        t = self._t[(seqs - 1) % self._cap]
        t_end = t[-1]
        recent = t[t >= t_end - window]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return 0.0
        rate = (len(recent) - 1) / (recent[-1] - recent[0])
        # A stream that stopped has no recent rate, whatever the buffer says.
        age = self._clock.now() - t_end
        return 0.0 if age > max(window, 5.0 / rate) else float(rate)

    def health(self) -> SensorHealth:
        with self._cond:
            c = self._counts
            last = self._next_seq - 1
            age = None if last == 0 else self._clock.now() - float(self._t[(last - 1) % self._cap])
            err = self._last_error
            return SensorHealth(
                state=self._state, rate_hz=self._rate(), frames=c["frames"], crc_errors=c["crc_errors"],
                resyncs=c["resyncs"], bytes_skipped=c["bytes_skipped"], junk_lines=c["junk_lines"],
                partial_lines=c["partial_lines"], reconnects=c["reconnects"],
                last_error=None if err is None else err.message, error_kind=None if err is None else err.kind,
                age_s=age)
