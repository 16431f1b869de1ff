"""ContactDetector against recorded-style traces.

The traces imitate an FT 300 log at 100 Hz: 0.01 N quantization, white noise (sigma 0.05 N per axis),
a bias that drifts (linear thermal drift plus a random walk), isolated one-sample spikes, cable tugs across
the approach direction, and touches with ramp rates of 10-200 N/s (fine approach on a stiff part up to a
coarse one).  The true threshold crossing of each touch is known analytically.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from touchreg.hardware.contact import ContactConfig, ContactDetector, ContactEventKind, DetectorState
from touchreg.hardware.wrench import Wrench

RATE = 100.0
DT = 1.0 / RATE


@dataclasses.dataclass
class Touch:
    start: float  # s, contact begins (force starts rising)
    rate: float  # N/s ramp
    peak: float  # N
    hold: float  # s at the peak
    release_rate: float = 300.0


def make_trace(duration: float, touches: list[Touch], seed: int, *, noise: float = 0.05,
               drift=(0.004, -0.003, 0.005), walk: float = 0.003, spikes: int = 0,
               tugs: list[tuple[float, float, float]] = ()) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), raw wrench (N,6)); touches push along +z (probe approaching along -z)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, DT) + 1000.0  # monotonic-looking times
    n = len(t)
    f = np.zeros((n, 6))
    tau = t - t[0]
    for k in touches:
        up = np.clip((tau - k.start) * k.rate, 0, k.peak)
        t_down = k.start + k.peak / k.rate + k.hold
        down = np.clip(k.peak - (tau - t_down) * k.release_rate, 0, k.peak)
        m = np.where(tau < t_down, up, down)
        f[:, 2] += m
        f[:, 0] += 0.08 * m  # a little friction / misalignment
    for start, dur, amp in tugs:  # cable tug: lateral force, nothing along the approach
        on = (tau >= start) & (tau < start + dur)
        f[on, 0] += amp
    bias = np.array([0.4, -0.3, 2.0]) + np.outer(tau, drift) + np.cumsum(rng.normal(0, walk * np.sqrt(DT), (n, 3)), 0)
    f[:, :3] += bias + rng.normal(0, noise, (n, 3))
    f[:, 3:] += np.cross([0, 0, -0.15], f[:, :3]) + rng.normal(0, 0.002, (n, 3))
    if spikes:
        idx = rng.choice(np.arange(200, n), spikes, replace=False)
        f[idx, 2] += rng.choice([-1, 1], spikes) * rng.uniform(1.0, 3.0, spikes)
    f[:, :3] = np.round(f[:, :3] / 0.01) * 0.01  # FT 300 resolution
    return t, f


def to_wrenches(t: np.ndarray, f: np.ndarray) -> list[Wrench]:
    return [Wrench(float(ti), i + 1, *map(float, fi)) for i, (ti, fi) in enumerate(zip(t, f, strict=True))]


def random_touches(rng: np.random.Generator, n: int, t0: float = 2.0) -> list[Touch]:
    out, t = [], t0
    for _ in range(n):
        k = Touch(t, rate=float(rng.uniform(10, 200)), peak=float(rng.uniform(1.5, 15)),
                  hold=float(rng.uniform(0.2, 1.5)))
        out.append(k)
        t += k.peak / k.rate + k.hold + k.peak / k.release_rate + float(rng.uniform(1.0, 4.0))
    return out


def run(det: ContactDetector, samples: list[Wrench], batch: int = 7):
    events = []
    for i in range(0, len(samples), batch):  # fed in polls of a few samples, like the app does
        events += det.update_many(samples[i:i + batch])
    return events


def test_no_false_triggers_at_rest_with_noise_drift_and_spikes() -> None:
    """Ten minutes at rest: noise, 0.3 N/min drift, random walk, 30 one-sample spikes of 1-3 N."""
    t, f = make_trace(600.0, [], seed=1, spikes=30)
    samples = to_wrenches(t, f)
    det = ContactDetector(ContactConfig())
    assert run(det, samples) == []
    assert det.state is DetectorState.ARMED
    assert 0.04 < det.sigma < 0.07 and det.f_on == pytest.approx(max(5 * det.sigma, 0.5))
    # the test can fail: without drift tracking the same trace triggers (drift 3 N over the run)
    frozen = ContactDetector(ContactConfig(drift_tau=None))
    assert any(e.kind is ContactEventKind.ONSET for e in run(frozen, samples))
    # ... and without debounce the spikes trigger
    jumpy = ContactDetector(ContactConfig(debounce=1))
    assert any(e.kind is ContactEventKind.ONSET for e in run(jumpy, samples))


def test_one_onset_per_touch_within_two_samples_of_the_true_crossing() -> None:
    rng = np.random.default_rng(5)
    touches = random_touches(rng, 40)
    duration = touches[-1].start + 5.0
    t, f = make_trace(duration, touches, seed=2, spikes=10)
    det = ContactDetector(ContactConfig())
    events = run(det, to_wrenches(t, f))
    onsets = [e for e in events if e.kind is ContactEventKind.ONSET]
    releases = [e for e in events if e.kind is ContactEventKind.RELEASE]
    assert len(onsets) == len(touches) and len(releases) == len(touches)
    kinds = [e.kind for e in events]
    assert kinds == [ContactEventKind.ONSET, ContactEventKind.RELEASE] * len(touches)  # strictly alternating
    f_on = det.f_on
    err = np.array([ev.t - (t[0] + k.start + f_on / k.rate) for ev, k in zip(onsets, touches, strict=True)])
    lag = np.array([ev.t_detected - ev.t for ev in onsets])
    print(f"onset error vs true crossing [samples]: mean {err.mean() / DT:+.2f}, max |err| "
          f"{np.abs(err).max() / DT:.2f}; detection lag [samples] mean {lag.mean() / DT:.2f} max {lag.max() / DT:.2f}")
    assert np.all(np.abs(err) <= 2 * DT)
    assert np.all(lag <= 2 * DT + 1e-9) and np.all(lag >= 0)  # debounce 2: confirmed on the 2nd sample above
    rel_true = [t[0] + k.start + k.peak / k.rate + k.hold + (k.peak - det.f_off) / k.release_rate for k in touches]
    assert np.all(np.abs(np.array([e.t for e in releases]) - rel_true) <= 2 * DT)


def test_projection_ignores_cable_tugs_but_magnitude_does_not() -> None:
    t, f = make_trace(30.0, [], seed=3, tugs=[(5.0, 0.5, 1.5), (12.0, 1.0, -2.0), (20.0, 0.3, 3.0)])
    samples = to_wrenches(t, f)
    assert run(ContactDetector(ContactConfig(direction=(0, 0, -1))), samples) == []
    mag = run(ContactDetector(ContactConfig(direction=None)), samples)
    assert sum(e.kind is ContactEventKind.ONSET for e in mag) == 3


def test_hysteresis_prevents_chatter() -> None:
    """A press that hovers right at the threshold for 3 s gives one onset, not dozens."""
    touch = Touch(2.0, rate=20.0, peak=0.5, hold=3.0)  # peak = F_on (f_min 0.5 N > 5 sigma)
    t, f = make_trace(8.0, [touch], seed=4, drift=(0, 0, 0), walk=0.0)
    samples = to_wrenches(t, f)
    ev = run(ContactDetector(ContactConfig()), samples)
    assert [e.kind for e in ev] == [ContactEventKind.ONSET, ContactEventKind.RELEASE]
    no_hyst = run(ContactDetector(ContactConfig(release_ratio=1.0, debounce=1)), samples)
    assert sum(e.kind is ContactEventKind.ONSET for e in no_hyst) > 5


def test_overforce_and_stale_aborts() -> None:
    t, f = make_trace(10.0, [Touch(2.0, 200.0, 80.0, 0.5), Touch(6.0, 50.0, 5.0, 0.5)], seed=5)
    det = ContactDetector(ContactConfig(f_max=40.0))
    ev = run(det, to_wrenches(t, f))
    assert [e.kind for e in ev] == [ContactEventKind.ONSET, ContactEventKind.OVERFORCE]
    over = ev[1]
    assert over.t == pytest.approx(t[0] + 2.0 + 40.0 / 200.0, abs=2 * DT) and np.linalg.norm(over.wrench[:3]) > 40
    assert det.state is DetectorState.ABORTED  # the second touch is ignored until rebias

    # stale: a gap in the stream, and a stream that stops (checked against the clock)
    t, f = make_trace(5.0, [], seed=6)
    keep = (t < t[0] + 2.0) | (t > t[0] + 2.3)
    w = [Wrench(float(ti), i + 1, *fi) for i, (ti, fi) in enumerate(zip(t[keep], f[keep], strict=True))]
    det = ContactDetector(ContactConfig(stale_timeout=0.1))
    ev = run(det, w)
    assert [e.kind for e in ev] == [ContactEventKind.STALE] and ev[0].t == pytest.approx(t[0] + 2.3, abs=DT)
    det = ContactDetector(ContactConfig(stale_timeout=0.1))
    run(det, w[:150])
    assert det.check_stale(w[149].t + 0.05) is None
    stale = det.check_stale(w[149].t + 0.2)
    assert stale is not None and stale.kind is ContactEventKind.STALE and det.state is DetectorState.ABORTED
    det.rebias()
    assert det.state is DetectorState.BIASING


def test_bias_is_the_rest_mean_and_thresholds_follow_the_noise() -> None:
    t, f = make_trace(2.0, [], seed=7, noise=0.2, drift=(0, 0, 0), walk=0.0)
    det = ContactDetector(ContactConfig(bias_samples=100, k_sigma=6.0))
    run(det, to_wrenches(t, f))
    np.testing.assert_allclose(det.baseline[:3], f[:100, :3].mean(axis=0), atol=0.05)  # then drift-tracked
    assert det.sigma == pytest.approx(0.2, rel=0.2)
    assert det.f_on == pytest.approx(6 * det.sigma) and det.f_off == pytest.approx(0.5 * det.f_on)
    det2 = ContactDetector()
    det2.set_bias(f[:100])
    assert det2.state is DetectorState.ARMED and det2.sigma == pytest.approx(0.2, rel=0.2)


def test_feeding_in_batches_or_one_by_one_is_the_same() -> None:
    rng = np.random.default_rng(8)
    touches = random_touches(rng, 5)
    t, f = make_trace(touches[-1].start + 3, touches, seed=8)
    s = to_wrenches(t, f)
    a = run(ContactDetector(), s, batch=1)
    b = run(ContactDetector(), s, batch=53)
    assert [(e.kind, e.seq, e.t) for e in a] == [(e.kind, e.seq, e.t) for e in b]
    det = ContactDetector()
    det.update_many(s[:300])
    assert det.update_many(s[:300]) == []  # already-seen samples are ignored


def test_filter_delay_is_half_the_taps() -> None:
    """On a ramp established for longer than the filter (slow presses, 4-8 N/s), an N-tap moving average
    delays the crossing by (N-1)/2 samples."""
    rng = np.random.default_rng(9)
    touches = [dataclasses.replace(k, rate=float(rng.uniform(4, 8))) for k in random_touches(rng, 20)]
    for a, b in zip(touches, touches[1:], strict=False):
        b.start = max(b.start, a.start + a.peak / a.rate + a.hold + 2.0)
    t, f = make_trace(touches[-1].start + 3, touches, seed=9)
    s = to_wrenches(t, f)
    on1 = [e.t for e in run(ContactDetector(), s) if e.kind is ContactEventKind.ONSET]
    on5 = [e.t for e in run(ContactDetector(ContactConfig(filter_taps=5)), s) if e.kind is ContactEventKind.ONSET]
    assert len(on1) == len(on5) == 20
    assert np.mean(np.subtract(on5, on1)) / DT == pytest.approx(2.0, abs=0.5)  # (N-1)/2 samples


def test_the_peak_wrench_is_the_bias_subtracted_sample_of_the_largest_signal() -> None:
    """The force-normal term reads the contact's direction from ``peak_wrench`` (the onset's, at the threshold, is
    mostly noise): the sample with the largest signal since the onset, bias subtracted, kept through the release and
    cleared by a re-bias."""
    touch = Touch(2.0, rate=40.0, peak=6.0, hold=0.5)
    t, f = make_trace(5.0, [touch], seed=11)
    det = ContactDetector(ContactConfig(direction=(0.0, 0.0, -1.0)))
    events = run(det, to_wrenches(t, f))
    assert [e.kind for e in events] == [ContactEventKind.ONSET, ContactEventKind.RELEASE]
    onset, release = events
    i_on = int(np.flatnonzero(t == onset.t_detected)[0])
    dv = f - (f[i_on] - onset.wrench)  # against the bias at the onset (held through a contact)
    s = -dv[:, :3] @ np.array([0.0, 0.0, -1.0])  # the projection signal, sample by sample
    span = (t >= onset.t_detected) & (t <= release.t_detected)  # from the onset's sample to the release's
    k = int(np.flatnonzero(span)[np.argmax(s[span])])
    np.testing.assert_array_equal(det.peak_wrench, dv[k])
    assert det.peak_force == pytest.approx(s[k])
    # its direction: the trace's push (+z with 8% along x), within the noise at 6 N
    true = np.array([0.08, 0.0, 1.0]) / np.hypot(0.08, 1.0)
    assert np.degrees(np.arccos(det.peak_wrench[:3] @ true / np.linalg.norm(det.peak_wrench[:3]))) < 2.0
    assert np.linalg.norm(onset.wrench[:3]) < 0.3 * np.linalg.norm(det.peak_wrench[:3])  # the onset is weak
    det.rebias()
    assert not det.peak_wrench.any() and det.peak_force == 0.0
