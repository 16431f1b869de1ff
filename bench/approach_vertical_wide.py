"""Vertical descents over the whole part: the automatic touch half-width set to half the part's smaller x-y side
instead of the paper's region around the first contact (docs/results/approach.md, "vertical-wide": it separates the
region from the approach direction). Trials as ``touchreg table --stop declared --seed 2026`` (the same seeds), two
worker processes, one numba thread each; the records without their per-contact curves.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/approach_vertical_wide.py A,B,C weight-targeted OUT.json
"""

from __future__ import annotations

import json
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace


def one(job: tuple[str, str, int]) -> dict:
    import numba
    from touchreg.app.catalogue import get_model, get_scenario, make_selector
    from touchreg.core.simulation import TrialSettings, run_trial

    numba.set_num_threads(1)
    obj, method, seed = job
    model = get_model(obj)
    lo, hi = model.bounds
    scenario = replace(get_scenario(obj, model, "auto"), touch_halfwidth=0.5 * float(min(hi[:2] - lo[:2])))
    rec = run_trial(model, scenario, make_selector(method), TrialSettings(stop="declared"), seed)
    rec["object"] = obj
    for k in ("errors_translation", "errors_rotation_deg", "p_within", "n_particles"):
        rec.pop(k)
    return rec


def main() -> None:
    from touchreg.app.experiments.simulate import trial_seeds

    objects, methods, out = sys.argv[1].split(","), sys.argv[2].split(","), sys.argv[3]
    jobs = [(o, me, s) for s in trial_seeds(2026, 20) for o in objects for me in methods]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        trials = list(ex.map(one, jobs))
    with open(out, "w") as f:
        json.dump({"meta": {"approach": "vertical-wide", "max_contacts": 100}, "trials": trials}, f)


if __name__ == "__main__":
    main()
