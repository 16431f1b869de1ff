"""Where the milliseconds of a touch go: the ``touchreg bench`` loop with a timer around every stage.

    python bench/profile_touch.py --objects A,C,demo --methods kde,weight-targeted [--touches 12] [--J 3200]

Runs the bench's registration loop (``app.experiments.bench.run_case``: J held, one untimed warm-up touch, then
``--touches`` contacts of select -> touch -> update) at one numba thread, with the stages wrapped in
``time.process_time`` timers (CPU time of this process: on a shared machine it moves less with the load than wall
time; the module attributes the filter and the selector call through are wrapped, so nothing else changes).
Prints, per case, the bench's own wall-clock medians of the update and the selection, and the mean CPU ms per touch
of each stage (stages nest: e.g. ``kernel refine`` is inside ``refine_rotations``). Runs on older commits too
(stages they lack are left out): ``cd OLD && .venv/bin/python NEW/bench/profile_touch.py``.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict

import numba
import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.app.experiments import bench as B
from touchreg.core import _entropy_kernels as EK
from touchreg.core import _filter_kernels as FK
from touchreg.core import entropy as EN
from touchreg.core import filter as F
from touchreg.core import selection as S

TIMES: dict[str, float] = defaultdict(float)
ACTIVE = [True]


def _wrap(module, attr: str, label: str) -> None:
    fn = getattr(module, attr, None)
    if fn is None:  # a stage an older commit does not have
        return

    @functools.wraps(fn)
    def timed(*a, **k):
        t0 = time.process_time()
        try:
            return fn(*a, **k)
        finally:
            TIMES[label] += time.process_time() - t0

    setattr(module, attr, timed)


STAGES = [
    # update
    (F.RBPF, "update", "update"),
    (F, "contact_update", "contact_update (IEKF rows)"),
    (F, "refine_rotations", "refine_rotations"),
    (F.RBPF, "_resample", "resample-move"),
    (F.RBPF, "_move", "resample-move"),
    (F, "move_anchors", "move_anchors"),
    (F, "roughen", "roughen"),
    (FK, "refine_serial", "kernel refine"),
    (FK, "move_serial", "kernel move"),
    (FK, "iekf_rows_serial", "kernel iekf_rows"),
    (FK, "first_pass_codes", "kernel first_pass_codes"),
    (F.RBPF, "consistency", "consistency"),
    # selection
    (S.EntropySelector, "select_with_scores", "select"),
    (S, "random_candidates", "random_candidates"),
    (S.EntropySelector, "information_gain", "prescreen (information_gain)"),
    (S.EntropySelector, "score", "score (Algorithm 1)"),
    (FK, "prescreen_rows_serial", "kernel prescreen_rows"),
    (S, "top_particles", "top_particles"),
    (S, "expected_displacements", "expected_displacements (rays)"),
    (S, "expected_approaches", "expected_approaches"),
    (S, "hypothetical_entropies", "hypothetical_entropies"),
    (S, "rbpf_entropy", "rbpf_entropy"),
    (EN, "kde_entropy", "kde_entropy"),
    (EK, "kde_inner_serial", "kernel kde_inner"),
    (EK, "weighted_logdet3", "kernel weighted_logdet3"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="A,C,demo")
    ap.add_argument("--methods", default="kde,weight-targeted")
    ap.add_argument("--mode", default="auto")
    ap.add_argument("--touches", type=int, default=12)
    ap.add_argument("--J", type=int, default=3200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    numba.set_num_threads(1)
    # the model's query methods too: which part of a stage is mesh queries
    model_cls = type(get_model("A"))
    stages = STAGES + [(model_cls, "query", "MeshModel.query"), (model_cls, "raycast", "MeshModel.raycast")]
    for module, attr, label in stages:
        _wrap(module, attr, label)
    order = [label for _, _, label in stages]
    for obj in args.objects.split(","):
        model = get_model(obj)
        scenario = get_scenario(obj, model, args.mode)
        for method in args.methods.split(","):
            # warm-up run (compilation), then the timed one from zero
            B.run_case(model, scenario, method, args.J, 1, args.seed, obj, kernel=False)
            TIMES.clear()
            res = B.run_case(model, scenario, method, args.J, args.touches, args.seed, obj, kernel=False)
            n = args.touches + 1  # the run's untimed warm-up touch is in the stage sums
            upd, sel = np.array(res.update_s) * 1e3, np.array(res.select_s) * 1e3
            print(f"\n{obj} {args.mode} {method}: J={args.J}, {args.touches} touches, {res.resamples} resampled; "
                  f"update median {np.median(upd):.1f} ms (mean {upd.mean():.1f}), "
                  f"select median {np.median(sel):.1f} ms (mean {sel.mean():.1f})")
            for label in order:
                if TIMES.get(label):
                    print(f"  {label:34} {1e3 * TIMES[label] / n:8.2f} ms/touch")


if __name__ == "__main__":
    main()
