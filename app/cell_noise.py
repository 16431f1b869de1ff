"""``touchreg cell-noise``: a cell's contact noise from its past registrations, and the model noise to run with.

The filter is only as calibrated as its noise model: with contacts noisier than the model it declares too early
(docs/results/noise.md: 0.5 against the default 0.32 puts 64-75% of declarations within tolerance), with cleaner
ones it asks for more touches than it needs. One registration's residuals cannot settle the noise (6 pose
parameters fitted to 8-15 contacts), but a cell's registrations pool: each one's residuals at its estimate give
a chi-square estimate of the contacts' noise (``touchreg.core.noise.pooled_noise``, docs/design.md, "Cell noise").

Input: registration exports of ``touchreg serve`` (``--export`` or the *Export* button; a directory is searched
for them) and ``touchreg table``/``simulate`` output directories (their trial journals). Output: the pooled noise
with its bounds and the ``--sigma-f`` to give ``touchreg serve`` (the upper bound: a model that claims less noise
than the contacts have declares falsely; one that claims more only costs touches).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..core.filter import MeasurementModel
from ..core.noise import PooledNoise, pooled_noise_of
from .experiments.table import JOURNAL, RUN_FILE
from .session.model import mode_feature_sigma

N_PARAMS = 6  # the pose: anchor (3) and rotation (3)


class CellNoiseError(ValueError):
    """The inputs hold no usable registration; the message says what was found."""


class Setup(NamedTuple):
    """What a registration ran with, as far as it says (None: not said): what ``--simulate`` simulates."""

    object: str
    mode: str | None
    method: str | None
    sigma_f: float | None
    sigma_z: float | None
    approach: str
    probe_radius: float
    units: str | None


@dataclass(frozen=True)
class Registration:
    source: str  # file (and trial) it came from
    object: str
    residuals: np.ndarray  # of its contacts at its estimate (signed distances, mesh units)
    setup: Setup
    seed: int | None = None  # a table trial's seed
    # degrees between each contact's force direction and the surface normal at its estimate (those with a direction)
    force_angles: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def sigma_z(self) -> float | None:
        z = self.setup.sigma_z
        return float(z) if isinstance(z, (int, float)) else None

    @property
    def model_sigma(self) -> float | None:
        """``sqrt(sigma_f^2 + sigma_z^2)`` it ran with, if known."""
        f = self.setup.sigma_f
        return float(np.hypot(f, self.sigma_z)) if isinstance(f, (int, float)) and self.sigma_z is not None else None

    @property
    def n(self) -> int:
        return len(self.residuals)

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if self.n else float("nan")


def from_export(path: Path, doc: dict) -> Registration:
    rows = doc.get("contacts")
    if not isinstance(rows, list):
        raise CellNoiseError(f"{path}: not a registration export (no contact list)")
    r = []
    for i, c in enumerate(rows):
        if not isinstance(c, dict) or not isinstance(c.get("residual"), (int, float)):
            raise CellNoiseError(f"{path}: contact {i} has no numeric residual")
        r.append(float(c["residual"]))  # (its "outlier" flag is against the model's noise: pooled_noise_of cuts)
    r = np.asarray(r, float)
    if not np.all(np.isfinite(r)):
        raise CellNoiseError(f"{path}: a contact residual is not finite")
    a = np.array([c["force_angle_deg"] for c in rows if isinstance(c.get("force_angle_deg"), (int, float))], float)
    a = a[np.isfinite(a)]
    s = doc.get("settings") or {}
    obj = (doc.get("object") or {}).get("spec") or s.get("object") or "?"
    sigma_f = mode_feature_sigma(s.get("mode"), s.get("sigma_f"), s.get("sigma_f_human"))  # (the noise it ran with)
    setup = Setup(s.get("object", obj), s.get("mode"), s.get("method"), sigma_f, s.get("sigma_z"),
                  s.get("approach", "vertical"), s.get("probe_radius", 0.0), s.get("units"))
    return Registration(str(path), str(obj), r, setup, force_angles=a)


def from_table(directory: Path) -> list[Registration]:
    """The trials of a ``touchreg table`` (journal) or ``simulate --out`` directory that recorded residuals."""
    settings = {}
    run = directory / RUN_FILE
    if run.exists():
        settings = json.loads(run.read_text()).get("settings", {})
    model_noise = settings.get("model_noise", MeasurementModel().sigma_f)
    sigma_z = MeasurementModel().sigma_z
    out = []
    journal = directory / JOURNAL
    lines = journal.read_text().splitlines() if journal.exists() else []
    for k, line in enumerate(lines):
        try:
            t = json.loads(line)["trial"]
        except (ValueError, KeyError, TypeError):  # a torn last line of a running table
            continue
        if "residuals" not in t:
            continue
        obj = str(t.get("object", "?"))
        setup = Setup(obj, t.get("mode"), t.get("method"), model_noise, sigma_z, settings.get("approach", "vertical"),
                      0.0, settings.get("units"))
        out.append(Registration(f"{journal}:{k + 1}", obj, np.asarray(t["residuals"], float), setup,
                                int(t["seed"]) if "seed" in t else None))
    return out


def collect(paths: list[Path]) -> tuple[list[Registration], list[str]]:
    """Registrations from files and directories, and a line for each file that was skipped."""
    regs, skipped = [], []
    for p in paths:
        if p.is_dir():
            if (p / JOURNAL).exists():
                regs += from_table(p)
                continue
            files = sorted(f for f in p.rglob("*.json") if f.is_file())
        elif p.is_file():
            files = [p]
        else:
            raise CellNoiseError(f"{p}: no such file or directory")
        for f in files:
            try:
                doc = json.loads(f.read_text())
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                skipped.append(f"{f}: not readable JSON ({exc})")
                continue
            if not isinstance(doc, dict) or "contacts" not in doc or "T_robot_object" not in doc:
                if p.is_file():
                    skipped.append(f"{f}: not a registration export")
                continue
            try:
                regs.append(from_export(f, doc))
            except CellNoiseError as exc:
                skipped.append(str(exc))
    return regs, skipped


def estimate(regs: list[Registration], confidence: float = 0.95) -> PooledNoise:
    if not regs:
        raise CellNoiseError("no registration found (give exports of touchreg serve, or table output directories)")
    try:
        return pooled_noise_of([r.residuals for r in regs], N_PARAMS, confidence)
    except ValueError as exc:
        raise CellNoiseError(f"{len(regs)} registrations, but {exc}") from exc


def model_noise(paths: list[Path], obj: str | None, sigma_z: float,
                confidence: float = 0.95) -> tuple[float, PooledNoise, list[Registration]]:
    """The ``sigma_f`` to run with beside ``sigma_z``, from the registrations of part ``obj`` (None: all) in ``paths``:
    the one-sided upper bound of their pooled noise, as ``touchreg cell-noise`` prints it (at least 0.01, the app's
    smallest). Raises :class:`CellNoiseError` when there is none to pool."""
    regs, _ = collect(paths)
    if obj is not None:
        regs = [r for r in regs if r.object == obj]
        if not regs:
            raise CellNoiseError(f"no registration of {obj!r} in {', '.join(str(p) for p in paths)}")
    est = estimate(regs, confidence)
    return feature_sigma(est, sigma_z, est.upper), est, regs


def friction_from_angles(angles: np.ndarray, step: float = 0.05) -> float:
    """The friction coefficient whose cone holds every measured force angle (degrees): ``tan`` of the largest, rounded
    up to ``step``. The force lies within ``atan(mu)`` of the normal wherever the tip slid or not, so the cell's
    largest angle (with the sensor's noise and the estimate's error in it) is the cone the term must allow; one a
    little narrower gave false declarations in simulation (docs/results/force-normal.md)."""
    a = np.asarray(angles, float)
    if a.size == 0:
        raise CellNoiseError("no contact with a force direction (exports of registrations whose wrenches were logged)")
    return float(np.ceil(np.tan(np.radians(min(float(a.max()), 89.0))) / step - 1e-9) * step)


def feature_sigma(est: PooledNoise, sigma_z: float, total: float) -> float:
    """The ``sigma_f`` that with ``sigma_z`` makes the model's noise ``total``; at least 0.01 (the app's settings take
    no less; below it only the total matters, and 0.01 adds 0.5% to it at 0.1)."""
    return max(est.feature_sigma(sigma_z, total), 0.01)


def simulated_bias(regs: list[Registration], sigma_hat: float, n: int, workers: int, seed: int = 0,
                   progress: bool = True, iterations: int = 3) -> tuple[float, PooledNoise]:
    """The estimate's bias ``b`` by simulation, and the last simulated estimate: the noise ``sigma`` whose simulated
    registrations (``n`` of the registrations' part and settings, the most common set-up among them) give the
    observed estimate ``sigma_hat`` on average, found by the fixed point ``sigma <- sigma_hat / b(sigma)``,
    ``b(sigma) = sigma_hat_sim(sigma) / sigma``, from ``sigma = sigma_hat`` (indirect inference; the same seeds
    at every step, so that the steps differ by the noise level alone). ``iterations = 1``: the bias at ``sigma_hat``.

    The bias depends on the part and on the noise itself: where the touches the selection picks lie near edges, a
    contact pushed into the part is nearer the adjacent face than its own and residuals understate the noise (object
    C at 0.5: b = 0.79, at 0.4 about 0.93); with contacts much cleaner than the model the estimate's own error adds
    (A, C at 0.1: b = 1.2-1.3)."""
    from collections import Counter

    from ..core.filter import FilterConfig
    from ..core.simulation import TrialSettings
    from .experiments.simulate import Experiment, run_trials, trial_seeds

    setups = [r.setup for r in regs if r.setup.mode in ("human", "auto") and r.setup.method]
    if not setups:
        raise CellNoiseError("the registrations do not say their part, mode and method: cannot simulate them")
    obj, mode, method, sf, sz, approach, radius, units = Counter(setups).most_common(1)[0][0]
    meas = MeasurementModel(sigma_f=float(sf), sigma_z=float(sz))
    seeds = trial_seeds(seed, n)
    sigma = float(sigma_hat)
    for _ in range(max(1, int(iterations))):
        exp = Experiment(obj, mode, method, TrialSettings(config=FilterConfig(measurement=meas)),
                         probe_radius=float(radius or 0.0), units=units, contact_noise=sigma,
                         approach=approach or "vertical")
        recs = run_trials([(exp, s) for s in seeds], workers, label=f"simulating {obj} at {sigma:.3f}",
                          progress=progress)
        sim = pooled_noise_of([np.asarray(r["residuals"], float) for r in recs], N_PARAMS)
        b = sim.sigma / sigma
        sigma = float(sigma_hat) / b
    return b, sim


def add_parser(sub) -> None:
    p = sub.add_parser("cell-noise", help="a cell's contact noise from its past registrations",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", type=Path, help="registration exports, directories of them, or table dirs")
    p.add_argument("--object", default=None, help="only the registrations of this part (its spec as exported)")
    p.add_argument("--confidence", type=float, default=0.95, help="of the one-sided bounds (default 0.95)")
    p.add_argument("--sigma-z", type=float, default=None,
                   help="the contact noise the model keeps apart from sigma_f (default: the registrations', else 0.1)")
    p.add_argument("--simulate", type=int, default=0, metavar="N",
                   help="also measure the estimate's bias on N simulated registrations of the same part and settings "
                        "at the estimated noise, and correct for it (e.g. 20; docs/results/noise.md)")
    p.add_argument("--iterations", type=int, default=3,
                   help="--simulate: fixed-point steps, each N simulated registrations (default 3)")
    p.add_argument("--workers", type=int, default=2, help="processes for --simulate (default 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the estimate here")
    p.add_argument("--verbose", action="store_true", help="one line per registration")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        regs, skipped = collect(args.paths)
        for s in skipped:
            print(f"skipped {s}", file=sys.stderr)
        if args.object is not None:
            regs = [r for r in regs if r.object == args.object]
        est = estimate(regs, args.confidence)
    except CellNoiseError as exc:
        print(f"touchreg cell-noise: {exc}", file=sys.stderr)
        return 2
    if args.verbose:
        for r in regs:
            print(f"  {r.source}  {r.object}  {r.n} contacts  rms {r.rms:.3f}")
    known_z = {r.sigma_z for r in regs if r.sigma_z is not None}
    sigma_z = args.sigma_z if args.sigma_z is not None else (known_z.pop() if len(known_z) == 1
                                                              else MeasurementModel().sigma_z)
    c = 100 * est.confidence
    print(f"{len(regs)} registrations ({est.n_registrations} with more than {N_PARAMS} contacts), "
          f"{est.n_contacts} residuals, {est.dof} degrees of freedom")
    print(f"contact noise sigma {est.sigma:.3f} (one-sided {c:g}% bounds {est.lower:.3f} .. {est.upper:.3f})")
    models = sorted({round(r.model_sigma, 6) for r in regs if r.model_sigma is not None})
    if len(models) == 1:
        m = models[0]
        verdict = ("noisier than the model: its declarations may be over-confident" if est.lower > m else
                   "cleaner than the model: it asks for more touches than needed" if est.upper < m else
                   "consistent with the model")
        print(f"the registrations ran with a model noise of {m:.3f}: the contacts are {verdict}")
    upper, extra = est.upper, {}
    if args.simulate:
        if args.simulate < 5:
            print("touchreg cell-noise: --simulate needs at least 5 registrations to measure a bias", file=sys.stderr)
            return 2
        try:
            b, sim = simulated_bias(regs, est.sigma, args.simulate, args.workers, iterations=args.iterations)
        except CellNoiseError as exc:
            print(f"touchreg cell-noise: {exc}", file=sys.stderr)
            return 2
        upper = est.upper / b
        extra = {"bias": b, "sigma_corrected": est.sigma / b, "upper_corrected": upper, "simulated": sim.to_dict()}
        print(f"simulated {args.simulate} registrations per step, {args.iterations} steps: the estimate reads {b:.2f}x "
              f"the noise; corrected sigma {est.sigma / b:.3f}, upper bound {upper:.3f}")
    sf = feature_sigma(est, sigma_z, upper)
    print(f"run with: touchreg serve --sigma-f {sf:.3f} --sigma-z {sigma_z:g}  (total {upper:.3f}, the "
          f"{'corrected ' if args.simulate else ''}upper bound)")
    paths = " ".join(str(x) for x in args.paths)
    print(f"or: touchreg serve --noise-from {paths}  (that for human-guided registrations, the model's noise for "
          f"automatic ones; the stopping rule's prior {est.sigma:.3f} worth {est.dof} residuals)")
    if est.dof < 20:
        print(f"few degrees of freedom ({est.dof}): the bounds are wide; more registrations narrow them")
    angles = np.concatenate([r.force_angles for r in regs])
    if angles.size:
        mu = friction_from_angles(angles)
        extra["force_angles"] = {"n": int(angles.size), "median_deg": float(np.median(angles)),
                                 "p95_deg": float(np.percentile(angles, 95)), "max_deg": float(angles.max()),
                                 "friction": mu}
        print(f"force directions: {angles.size} contacts, angle to the estimated normal median "
              f"{np.median(angles):.1f}°, 95th percentile {np.percentile(angles, 95):.1f}°, largest "
              f"{angles.max():.1f}° -> touchreg serve --force-normal --friction {mu:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps({**est.to_dict(), "sigma_z": sigma_z, "sigma_f": sf,
                                         "registrations": len(regs), **extra}, indent=1) + "\n")
    return 0
