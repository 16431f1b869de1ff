"""CPU cost of the per-contact stages a trial adds to the update: the stopping rule's outlier probabilities, the
pose estimate and its uncertainty (with the fixed and the scaled noise model), the scaled model's re-run of the
registration from its prior, and the batch re-linearization with and without its evidence pass.

    python bench/trial_stages.py [--cases A:6,B:40,B:80] [--repeats 7]

Per case ``OBJECT:T``: a registration with random touches (automatic mode, the default filter: J falls from 3200
to 1000) run to T contacts, then each stage timed on that state with ``time.process_time`` (CPU time of this
process, one numba and one BLAS thread), best of ``--repeats``: ``RBPF.outlier_probabilities`` compiled and its
numpy form (``tests/core/reference_filter.py``), ``estimate_pose``, ``uncertainty`` (4000 posterior samples, the
outlier probabilities included; the scaled noise's adds the residuals' noise posterior and scales each draw),
``rerun_at_noise`` (the whole registration re-run from its prior at 1.5 times the noise), and ``refine_rotations`` on
the last contact's update with the evidence (an update that resamples) and without (one that does not). Prints
milliseconds per call.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from touchreg.app.catalogue import get_model, get_scenario  # noqa: E402
from touchreg.core import estimate as E  # noqa: E402
from touchreg.core import filter as F  # noqa: E402
from touchreg.core.prior import initialize  # noqa: E402
from touchreg.core.simulation import RandomSelector, TrialSettings, draw_world  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "core"))
from reference_filter import outlier_probabilities_reference  # noqa: E402


def best_ms(fn, repeats: int, setup=tuple) -> float:
    """Best CPU time of ``fn(*setup())`` (ms), ``setup`` untimed."""
    fn(*setup())
    best = np.inf
    for _ in range(repeats):
        a = setup()
        t0 = time.process_time()
        fn(*a)
        best = min(best, time.process_time() - t0)
    return 1e3 * best


def state_after(obj: str, contacts: int, seed: int = 3):
    """The filter after ``contacts - 1`` random contacts, and the last contact's update applied up to (not
    including) its re-linearization: ``(filter, particles to re-linearize)``."""
    model = get_model(obj)
    sc = get_scenario(obj, model, "auto")
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, TrialSettings().config, rng, first_approach=world.first_approach)
    while True:
        t = RandomSelector().select(filt, sc, rng)
        c = world.touch(t)
        if c is None:
            continue
        if filt.n_contacts == contacts - 1:
            break
        filt.update(c, world.approach(t))
    snap, cfg, approach = filt.snapshot(), filt.config, world.approach(t)
    ps = snap.particles
    up = F.contact_update(ps.anchor, ps.rotation, ps.cov, np.broadcast_to(c - snap.c0, ps.anchor.shape), model,
                          cfg.measurement, cfg.iekf_passes, approach)
    ps.rotation, ps.cov = up.rotation, up.cov
    ps.append_plane(up.plane_normal, up.plane_offset, up.lin_point, up.noise)
    snap.contacts.append(c)
    snap.approaches.append(approach)
    snap.starts.append(np.full(3, np.nan))
    return filt, snap, prior


def time_case(obj: str, contacts: int, repeats: int) -> None:
    from dataclasses import replace

    from touchreg.core.prior import rerun_at_noise

    filt, snap, prior = state_after(obj, contacts)
    est = E.estimate_pose(filt)
    scaled = filt.snapshot()
    scaled.config = replace(filt.config, residual_noise_dof=2.0)
    sigma = float(np.sqrt(filt.config.measurement.variance))
    ps, cfg = snap.particles, snap.config
    refine_args = (snap.displacements, snap.prior_info_rotation, snap.prior_info_anchor, cfg.measurement, snap.model,
                   cfg.refine_iterations, snap.reassociate_distance, snap.approach_array, cfg.refine_tol)

    def copy():
        return (ps.take(np.arange(len(ps))),)

    rows = {
        "outlier probabilities, compiled": (lambda: filt.outlier_probabilities(), tuple),
        "outlier probabilities, numpy form": (lambda: outlier_probabilities_reference(filt), tuple),
        "estimate_pose": (lambda: E.estimate_pose(filt), tuple),
        "uncertainty (4000 samples)": (lambda: E.uncertainty(filt, est), tuple),
        "uncertainty, scaled noise": (lambda: E.uncertainty(scaled, est), tuple),
        "re-run from the prior at 1.5x noise": (lambda: rerun_at_noise(filt, prior, 1.5 * sigma,
                                                                       np.random.default_rng(0)), tuple),
        "refine_rotations with evidence": (lambda q: F.refine_rotations(q, *refine_args), copy),
        "refine_rotations without evidence": (lambda q: F.refine_rotations(q, *refine_args, evidence=False), copy),
    }
    print(f"{obj}, T = {snap.n_contacts}, J = {len(ps)} (CPU ms per call, best of {repeats})")
    for name, (fn, setup) in rows.items():
        print(f"  {name:36} {best_ms(fn, repeats, setup):8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="A:6,B:40,B:80")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    numba.set_num_threads(1)
    for case in args.cases.split(","):
        obj, T = case.split(":")
        time_case(obj, int(T), args.repeats)


if __name__ == "__main__":
    main()
