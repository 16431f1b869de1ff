"""The force-normal term under a simulated friction other than the one it was measured with (robustness).

Run: .venv/bin/python bench/force_normal_friction.py MU OFF/table1_trials.json OUT.json [--model-mu 0.4]
     [--model-width 0.035]

Re-runs every trial of a ``touchreg table`` run (made without ``--force-normal``: its trials do not depend on the
friction) with the term on, ``World.friction = MU`` in the simulation and the model's cone ``--model-mu``,
``--model-width`` (rad), the rest as ``touchreg table`` (its default settings); writes the trials as a
``table1_trials.json`` for ``bench/paired_cells.py OFF/table1_trials.json OUT.json``.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # (as touchreg's cli: one BLAS thread per trial)

from touchreg.app.catalogue import get_model, get_scenario, make_selector  # noqa: E402
from touchreg.app.experiments.simulate import _one_thread  # noqa: E402
from touchreg.core.filter import FilterConfig, MeasurementModel  # noqa: E402
from touchreg.core.simulation import TrialSettings, draw_world, run_trial  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mu", type=float, help="the simulated friction coefficient")
    ap.add_argument("off", help="table1_trials.json of a run without --force-normal")
    ap.add_argument("out")
    ap.add_argument("--model-mu", type=float, default=MeasurementModel().force_normal_friction)
    ap.add_argument("--model-width", type=float, default=MeasurementModel().force_normal_width)
    args = ap.parse_args()
    _one_thread()
    off = json.load(open(args.off))

    def world_factory(model, scenario, rng):
        world, prior, c0 = draw_world(model, scenario, rng)
        world.friction = args.mu
        return world, prior, c0

    measurement = MeasurementModel(force_normal_friction=args.model_mu, force_normal_width=args.model_width)
    trials = []
    for t in off["trials"]:
        model = get_model(t["object"])
        settings = TrialSettings(stop=off["meta"]["stop"], config=FilterConfig(measurement=measurement,
                                                                               force_normal=True))
        record = run_trial(model, get_scenario(t["object"], model, t["mode"]), make_selector(t["method"], {}),
                           settings, t["seed"], world_factory=world_factory)
        trials.append(record | {"object": t["object"]})
        meta = {"friction": args.mu, "model_friction": args.model_mu, "model_width": args.model_width,
                "off": args.off}
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "trials": trials}, f)
        print(f"{len(trials)}/{len(off['trials'])}", flush=True)


if __name__ == "__main__":
    main()
