"""``touchreg demo``: one simulated registration of the demo part, printed step by step.

No browser, no hardware: a human-guided registration (the operator's first touch within +-3 mm of the
indicated point, yaw unknown over +-180 deg) with simulated contacts, ending with the object-in-robot
transform, its 95% bounds, and where the demo part's validation holes are in robot coordinates.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ...core.estimate import contact_residuals, estimate_pose, true_errors, uncertainty
from ...core.prior import initialize
from ...core.simulation import draw_world
from ..catalogue import add_units_argument


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="one simulated registration, printed step by step (no browser)",
                       description=__doc__)
    p.add_argument("--object", default="demo", help="A, B, C, demo or a mesh file")
    p.add_argument("--mode", choices=("auto", "human"), default="human")
    p.add_argument("--method", default="random", help="touch selection method")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--tol-translation", type=float, default=1.0)
    p.add_argument("--tol-rotation", type=float, default=1.0, help="degrees")
    p.add_argument("--max-contacts", type=int, default=60)
    add_units_argument(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from ..catalogue import get_model, get_scenario, make_selector
    from ..meshes import MeshLoadError, load_features

    try:
        model = get_model(args.object, units=args.units)
    except MeshLoadError as e:
        print(f"touchreg demo: {e}", file=sys.stderr)
        return 2
    scenario = get_scenario(args.object, model, args.mode)
    selector = make_selector(args.method)
    rng = np.random.default_rng(args.seed)
    world, prior, c0 = draw_world(model, scenario, rng)
    filt = initialize(model, prior, c0, rng=rng, first_approach=world.first_approach)
    tol_t, tol_r = args.tol_translation, args.tol_rotation
    print(f"touchreg: simulated {args.mode} registration of '{args.object}' "
          f"({model.n_faces} faces), {len(filt.particles)} particles, tolerance {tol_t:g} / {tol_r:g} deg")
    print(f"  first touch at robot ({c0[0]:.2f}, {c0[1]:.2f}, {c0[2]:.2f})")
    print(f"  {'#':>3}  {'contact (robot)':>28}  {'95% trans':>9}  {'95% rot':>8}  {'P(in tol)':>9}  "
          f"{'true err':>16}  {'ms':>5}")
    t_all = t0 = time.perf_counter()
    while True:
        est = estimate_pose(filt, tol_t, tol_r)
        unc = uncertainty(filt, est, tol_t, tol_r)
        et, er = true_errors(est, world.truth.R, world.truth.b, model.reference_point)
        c = filt.contacts[-1]
        ms = 1000 * (time.perf_counter() - t0) if filt.n_contacts > 1 else 0.0
        print(f"  {filt.n_contacts:3d}  ({c[0]:8.2f}, {c[1]:8.2f}, {c[2]:8.2f})  {unc.translation_95:9.3f}  "
              f"{unc.rotation_95_deg:8.3f}  {unc.p_within:9.3f}  {et:7.3f} / {er:6.3f}  {ms:5.0f}")
        if unc.converged or filt.n_contacts >= args.max_contacts:
            break
        contact = None
        while contact is None:
            touch = selector.select(filt, scenario, rng)
            contact = world.touch(touch)
        t0 = time.perf_counter()
        filt.update(contact, world.approach(touch))
    res = contact_residuals(filt, est)
    T = est.T_robot_object
    status = "converged" if unc.converged else "NOT converged (contact cap reached)"
    print(f"\n{status} after {filt.n_contacts} contacts ({time.perf_counter() - t_all:.1f} s)")
    print("object-in-robot transform T_robot_object (x_robot = T x_object):")
    for row in T:
        print("   " + "  ".join(f"{v:10.4f}" for v in row))
    print(f"95% bounds: translation {unc.translation_95:.3f}, rotation {unc.rotation_95_deg:.3f} deg; "
          f"P(within tolerance) = {unc.p_within:.3f}")
    print(f"true error (simulation): translation {et:.3f}, rotation {er:.3f} deg")
    print(f"contact residuals: max |d| = {np.abs(res.distance).max():.3f}, outliers flagged: {int(res.outlier.sum())}")
    if str(args.object).lower() == "demo":
        holes = load_features("demo")["holes"]
        print("validation holes in robot coordinates (estimated | true):")
        for h in holes:
            p = np.asarray(h["position"], float)
            pe, pt = est.to_robot(p), world.truth.to_robot(p)
            print(f"   {h['name']:>3}  ({pe[0]:8.2f}, {pe[1]:8.2f}, {pe[2]:8.2f})  |  "
                  f"({pt[0]:8.2f}, {pt[1]:8.2f}, {pt[2]:8.2f})  off by {np.linalg.norm(pe - pt):.3f}")
    return 0 if unc.converged else 1
