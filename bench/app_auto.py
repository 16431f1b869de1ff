"""The app's registration end to end, over seeds (automatic by default; ``--mode human``: the scripted operator):
the Session, the scripted operator and the simulated rig (arm, F/T sensor, contact detector, guarded moves), as
``touchreg serve`` runs it without a browser.

    python bench/app_auto.py --seeds 0-15 [--object demo] [--mode auto|human] [--approach normal-wide]
                             [--set free_space=false] [--rig-friction 0.3] [--workers 2] [--json out.json]

Per seed: declared or not (and why not), contacts, guarded moves that found nothing, suggestions skipped, the true
errors at the end, and the wall time. ``--set KEY=VALUE`` overrides a session setting (e.g. ``free_space=false``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor


def _value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def run_seed(seed: int, obj: str, approach: str, overrides: dict, max_contacts: int, mode: str = "auto",
             rig_friction: float = 0.0) -> dict:
    from touchreg.app.operator import register
    from touchreg.app.rig import simulated_rig
    from touchreg.app.session import Session, SessionSettings
    from touchreg.core.estimate import true_errors
    from touchreg.hardware.sim import SimSensorConfig

    settings = SessionSettings(object=obj, mode=mode, seed=seed, probe_radius=1.0, approach=approach, **overrides)
    sess = Session(settings)
    rig = simulated_rig(sess.model, sess.scenario, seed=seed, realtime=False,
                        sensor=SimSensorConfig(friction=rig_friction)).start()
    t0 = time.perf_counter()
    error = None
    op = None
    try:
        view, op = register(sess, rig, max_contacts=max_contacts)
    except Exception as exc:  # the registration's own failure is the result here
        error = f"{type(exc).__name__}: {exc}"
        view = sess.view
    finally:
        rig.stop()
    out = {"seed": seed, "declared": bool(view.converged), "contacts": view.n_contacts, "error": error,
           "seconds": time.perf_counter() - t0, "misses": len(getattr(sess, "misses", []))}
    if op is not None:
        out.update(touches=op.stats.touches, missed_moves=op.stats.misses, skipped=op.stats.skipped)
    if view.estimate is not None:
        T = rig.world.T_robot_object
        R = T[:3, :3].T
        et, er = true_errors(view.estimate, R, -R @ T[:3, 3], sess.model.reference_point)
        out.update(error_translation=float(et), error_rotation_deg=float(er),
                   within=bool(et <= settings.tol_translation and er <= settings.tol_rotation_deg))
    return out


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0-7")
    p.add_argument("--object", default="demo")
    p.add_argument("--approach", default="normal-wide")
    p.add_argument("--mode", default="auto", choices=("auto", "human"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--max-contacts", type=int, default=60)
    p.add_argument("--rig-friction", type=float, default=0.0, metavar="MU",
                   help="the simulated contact's Coulomb friction against sliding (default 0: the force is normal)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, val = item.partition("=")
        if not sep:
            p.error(f"--set takes KEY=VALUE, got {item!r}")
        overrides[key] = _value(val)
    seeds = _seeds(args.seeds)
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futs = [pool.submit(run_seed, s, args.object, args.approach, overrides, args.max_contacts, args.mode,
                            args.rig_friction)
                for s in seeds]
        for f in futs:
            r = f.result()
            rows.append(r)
            print(f"seed {r['seed']:3d}: {'declared' if r['declared'] else 'NOT declared'} at {r['contacts']} contacts"
                  f", {r.get('missed_moves', '-')} missed moves, {r.get('skipped', '-')} skipped, "
                  f"within {r.get('within')}, {r['seconds']:.0f} s" + (f" — {r['error']}" if r["error"] else ""),
                  file=sys.stderr, flush=True)
    declared = [r for r in rows if r["declared"]]
    summary = {"seeds": len(rows), "declared": len(declared),
               "false": sum(1 for r in declared if not r.get("within")),
               "mean_contacts_declared": (sum(r["contacts"] for r in declared) / len(declared)) if declared else None,
               "mean_missed_moves": sum(r.get("missed_moves", 0) for r in rows) / len(rows)}
    print(json.dumps(summary))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"settings": {"object": args.object, "mode": args.mode, "approach": args.approach,
                                    "rig_friction": args.rig_friction, **overrides},
                       "summary": summary, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
