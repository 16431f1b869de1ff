"""Contact detection on a force/torque stream (docs/design.md, "Hardware"; CMM / Klipper practice).

Signal.  With the rest bias ``F0`` (mean of ``bias_samples`` samples taken at rest, right before the
approach, in the final probe orientation) and the approach direction ``d`` (unit, in the frame of the
wrenches fed: robot axes when the sensor is a :class:`~touchreg.hardware.frames.RobotFrameSensor`, as in the app):

    s = -(F - F0) · d          (the surface pushes back against the motion, so s > 0 in contact)
    s = |F - F0|               (``direction=None``: any direction, more sensitive to cable tugs)

Thresholds.  ``F_on = max(k_sigma · sigma, f_min)`` with ``sigma`` the noise of ``s`` during the bias
(for the magnitude, the per-axis sigma); ``F_off = release_ratio · F_on`` (hysteresis).

Events.  ONSET after ``debounce`` consecutive samples with ``s >= F_on``; its time ``t`` is the threshold
crossing interpolated linearly between the last sample below and the first above (``t_detected`` is the
sample that completed the debounce).  RELEASE after ``debounce`` samples below ``F_off``.  Aborts:
OVERFORCE when ``|F - F0| > f_max``; STALE when two samples are more than ``stale_timeout`` apart or
:meth:`check_stale` finds the newest sample too old.  After an abort the detector stays ABORTED until
:meth:`rebias`.

Drift.  While armed and far from contact (``|s| < F_off``) the bias follows the signal with a first-order
low-pass of time constant ``drift_tau`` (thermal drift of strain-gauge sensors is slow, a touch is fast);
``drift_tau=None`` freezes the bias.

Filtering adds delay: an N-tap moving average (``filter_taps``) delays the signal by (N-1)/2 samples.
"""

from __future__ import annotations

import dataclasses
import enum
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from .wrench import ForceSensor, Wrench

__all__ = ["ContactConfig", "ContactDetector", "ContactEvent", "ContactEventKind", "DetectorState"]


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """Detector parameters (forces in N, times in s)."""

    direction: tuple[float, float, float] | None = (0.0, 0.0, -1.0)  # approach, frame of the wrenches fed
    k_sigma: float = 5.0
    f_min: float = 0.5
    f_max: float = 40.0
    debounce: int = 2
    release_ratio: float = 0.5
    stale_timeout: float = 0.1
    bias_samples: int = 50
    drift_tau: float | None = 5.0
    filter_taps: int = 1

    def with_direction(self, direction: Sequence[float] | None) -> ContactConfig:
        d = None if direction is None else tuple(map(float, direction))
        return dataclasses.replace(self, direction=d)


class ContactEventKind(enum.Enum):
    ONSET = "onset"
    RELEASE = "release"
    OVERFORCE = "overforce"
    STALE = "stale"


@dataclasses.dataclass(frozen=True)
class ContactEvent:
    kind: ContactEventKind
    t: float  # onset/release: interpolated threshold crossing; aborts: time of the offending sample / check
    t_detected: float  # time of the sample (or check) that produced the event
    seq: int  # sequence number of that sample (-1 for a stale check)
    force: float  # the signal s at detection [N]
    wrench: np.ndarray  # (6,) bias-subtracted wrench at detection

    @property
    def is_abort(self) -> bool:
        return self.kind in (ContactEventKind.OVERFORCE, ContactEventKind.STALE)


class DetectorState(enum.Enum):
    BIASING = "biasing"  # collecting rest samples
    ARMED = "armed"  # waiting for a contact
    CONTACT = "contact"  # in contact; waiting for the release
    ABORTED = "aborted"  # over-force or stale data; call rebias()


class ContactDetector:
    """Stateful per-sample contact detector (see the module docstring for the rules)."""

    def __init__(self, config: ContactConfig | None = None) -> None:
        self.config = config or ContactConfig()
        d = self.config.direction
        if d is None:
            self._dir = None
        else:
            v = np.asarray(d, dtype=float)
            n = np.linalg.norm(v)
            if not n > 0:
                raise ValueError("approach direction must be non-zero")
            self._dir = v / n
        self.last_seq = 0  # newest sequence number fed (kept across rebias: it is a stream position)
        self.rebias()

    # -- state ------------------------------------------------------------------------------------------
    def rebias(self) -> None:
        """Start over: the next ``bias_samples`` samples (taken at rest!) become the bias."""
        self.state = DetectorState.BIASING
        self._bias_buf: list[np.ndarray] = []
        self.baseline = np.zeros(6)
        self.sigma = float("nan")
        self.f_on = float("nan")
        self.f_off = float("nan")
        self._run = 0
        self._first_above: tuple[float, float] | None = None
        self._before: tuple[float, float] | None = None  # the sample before the first one above F_on
        self._prev: tuple[float, float] | None = None  # (t, s) of the previous sample
        self._last_t: float | None = None
        self._filt: deque[float] = deque(maxlen=max(1, self.config.filter_taps))
        self.peak_force = 0.0
        self.peak_wrench = np.zeros(6)  # the bias-subtracted wrench of the peak_force sample (its direction)
        self.onset: ContactEvent | None = None
        self.abort: ContactEvent | None = None  # what put the detector in ABORTED (overforce or stale)

    def skip_to(self, seq: int) -> None:
        """Ignore samples up to ``seq`` (e.g. ``sensor.last_seq`` when a new approach starts)."""
        self.last_seq = max(self.last_seq, int(seq))

    def set_bias(self, samples: Sequence[Wrench] | np.ndarray) -> None:
        """Bias from given rest samples ((N,6) array or wrenches) instead of the next ones."""
        self.rebias()
        if len(samples) and isinstance(samples[0], Wrench):
            vals = np.asarray([w.vector for w in samples])
        else:
            vals = np.asarray(samples, dtype=float).reshape(-1, 6)
        self._finish_bias(vals)

    def _signal(self, dv: np.ndarray) -> np.ndarray:
        """s for bias-subtracted rows (N,6) -> (N,)."""
        if self._dir is None:
            return np.linalg.norm(dv[:, :3], axis=1)
        return -(dv[:, :3] @ self._dir)

    def _finish_bias(self, vals: np.ndarray) -> None:
        if len(vals) < 2:
            raise ValueError("need at least 2 rest samples for the bias")
        cfg = self.config
        self.baseline = vals.mean(axis=0)
        dv = vals - self.baseline
        if self._dir is None:
            sigma = float(np.sqrt(np.mean(np.sum(dv[:, :3] ** 2, axis=1)) / 3.0))  # per-axis noise
        else:
            sigma = float(np.std(self._signal(dv), ddof=1))
        self.sigma = sigma
        self.f_on = max(cfg.k_sigma * sigma, cfg.f_min)
        self.f_off = cfg.release_ratio * self.f_on
        self.state = DetectorState.ARMED

    @property
    def in_contact(self) -> bool:
        return self.state is DetectorState.CONTACT

    # -- feeding ----------------------------------------------------------------------------------------
    def update(self, w: Wrench) -> list[ContactEvent]:
        """Feed one sample; returns the events it caused (usually none)."""
        return self.update_many([w])

    def update_many(self, samples: Iterable[Wrench]) -> list[ContactEvent]:
        """Feed samples in order (already-seen sequence numbers are ignored)."""
        samples = [w for w in samples if w.seq > self.last_seq]
        if not samples:
            return []
        events: list[ContactEvent] = []
        vals = np.array([(w.fx, w.fy, w.fz, w.tx, w.ty, w.tz) for w in samples])
        cfg = self.config
        for w, v in zip(samples, vals, strict=True):
            self.last_seq = w.seq
            if self.state is DetectorState.ABORTED:
                continue
            gap = None if self._last_t is None else w.t - self._last_t
            self._last_t = w.t
            if self.state is DetectorState.BIASING:
                self._bias_buf.append(v)
                if len(self._bias_buf) >= cfg.bias_samples:
                    self._finish_bias(np.array(self._bias_buf))
                    self._bias_buf = []
                continue
            dv = v - self.baseline
            s_raw = float(self._signal(dv[None])[0])
            self._filt.append(s_raw)
            s = float(np.mean(self._filt)) if len(self._filt) > 1 else s_raw
            if gap is not None and gap > cfg.stale_timeout:
                events.append(self._abort(ContactEventKind.STALE, w, s, dv))
                continue
            if float(np.linalg.norm(dv[:3])) > cfg.f_max:
                events.append(self._abort(ContactEventKind.OVERFORCE, w, s, dv))
                continue
            if self.state is DetectorState.ARMED:
                ev = self._armed_step(w, s, dv)
            else:
                ev = self._contact_step(w, s, dv)
            if ev is not None:
                events.append(ev)
            self._prev = (w.t, s)
        return events

    def _crossing(self, level: float) -> float:
        """Interpolated time at which s crossed ``level`` between ``_before`` and ``_first_above``."""
        t1, s1 = self._first_above  # type: ignore[misc]
        if self._before is None:
            return t1
        t0, s0 = self._before
        if s1 == s0:
            return t1
        a = min(max((level - s0) / (s1 - s0), 0.0), 1.0)
        return t0 + a * (t1 - t0)

    def _armed_step(self, w: Wrench, s: float, dv: np.ndarray) -> ContactEvent | None:
        cfg = self.config
        if s >= self.f_on:
            if self._run == 0:
                self._first_above, self._before = (w.t, s), self._prev
            self._run += 1
            if self._run >= cfg.debounce:
                self.state = DetectorState.CONTACT
                self._run = 0
                self.peak_force, self.peak_wrench = s, dv.copy()
                ev = ContactEvent(ContactEventKind.ONSET, self._crossing(self.f_on), w.t, w.seq, s, dv.copy())
                self.onset = ev
                return ev
            return None
        self._run = 0
        if cfg.drift_tau is not None and abs(s) < self.f_off and self._prev is not None:
            dt = max(0.0, w.t - self._prev[0])
            alpha = min(1.0, dt / cfg.drift_tau)
            self.baseline = self.baseline + alpha * dv  # follow slow drift only, far from contact
        return None

    def _contact_step(self, w: Wrench, s: float, dv: np.ndarray) -> ContactEvent | None:
        if s > self.peak_force:
            self.peak_force, self.peak_wrench = s, dv.copy()
        if s < self.f_off:
            if self._run == 0:
                # interpolate the release crossing of F_off (signal falling): reuse _crossing on -s
                self._first_above, self._before = (w.t, -s), None if self._prev is None else \
                    (self._prev[0], -self._prev[1])
            self._run += 1
            if self._run >= self.config.debounce:
                self.state = DetectorState.ARMED
                self._run = 0
                return ContactEvent(ContactEventKind.RELEASE, self._crossing(-self.f_off), w.t, w.seq, s,
                                    dv.copy())
            return None
        self._run = 0
        return None

    def _abort(self, kind: ContactEventKind, w: Wrench, s: float, dv: np.ndarray) -> ContactEvent:
        self.state = DetectorState.ABORTED
        self.abort = ContactEvent(kind, w.t, w.t, w.seq, s, dv.copy())
        return self.abort

    def check_stale(self, now: float) -> ContactEvent | None:
        """STALE abort if the newest sample fed is older than ``stale_timeout`` at time ``now``."""
        if self.state is DetectorState.ABORTED or self._last_t is None:
            return None
        if now - self._last_t > self.config.stale_timeout:
            self.state = DetectorState.ABORTED
            self.abort = ContactEvent(ContactEventKind.STALE, now, now, -1, float("nan"), np.full(6, np.nan))
            return self.abort
        return None

    def poll(self, sensor: ForceSensor, now: float | None = None) -> list[ContactEvent]:
        """Feed every raw sample the sensor has delivered since the last call, then check staleness.

        Raw samples (no software tare): a ``sensor.bias()`` by someone else mid-approach must not look like
        a force step.  ``now`` defaults to the newest sample's time (no stale check against a clock).
        """
        events = self.update_many(sensor.samples_since(self.last_seq, raw=True))
        if now is not None:
            ev = self.check_stale(now)
            if ev is not None:
                events.append(ev)
        return events
