"""How a residual (the distance to the nearest surface) reads a contact's noise at the true pose: random touches of
the scenario's mode on each object, isotropic Gaussian contact noise, the rms residual at the hidden pose over the
noise's std. Below 1 where touches lie near edges (a contact pushed into the part is nearer the adjacent face).

Run: .venv/bin/python bench/residual_at_truth.py [--objects A,C] [--noise 0.5] [--worlds 30] [--touches 40]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.core import simulation as S


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="A,C")
    ap.add_argument("--mode", default="human", choices=("human", "auto"))
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--worlds", type=int, default=30)
    ap.add_argument("--touches", type=int, default=40)
    args = ap.parse_args(argv)
    for obj in args.objects.split(","):
        model = get_model(obj, 0.0, None)
        sc = replace(get_scenario(obj, model, args.mode, "vertical", None), noise=args.noise)
        r = []
        for seed in range(args.worlds):
            rng = np.random.default_rng(seed)
            world, _, _ = S.draw_world(model, sc, rng)
            for t in S.random_candidates(model, sc, args.touches, rng):
                c = world.touch(t)
                if c is not None:
                    r.append(model.query(world.truth.to_object(c)[None]).distance[0])
        rms = float(np.sqrt(np.mean(np.square(r))))
        print(f"{obj} {args.mode}: {len(r)} touches at noise {args.noise:g}: rms residual at the true pose {rms:.3f}, "
              f"{rms / args.noise:.2f} of the noise")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
