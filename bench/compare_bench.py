"""Ratio table of two ``touchreg bench --json`` runs (old commit vs new), per object, mode and method.

Run both benches side by side under the same load (e.g. the old commit in a ``git worktree`` with its own venv):

    git worktree add --detach /tmp/old OLD_COMMIT
    (cd /tmp/old && python3 -m venv .venv && .venv/bin/pip install -e . rtree)   # rtree: the trimesh reference
    (cd /tmp/old && .venv/bin/touchreg bench --json /tmp/old.json) &
    .venv/bin/touchreg bench --json /tmp/new.json; wait
    python bench/compare_bench.py /tmp/old.json /tmp/new.json

Columns: median ms per touch of the update, the selection and their sum (new / old), the overhead ratio of
each run (selection / the mesh queries it contains; paper methods only), the closest-point kernel against
trimesh per object, and the load average each run saw.
"""

from __future__ import annotations

import argparse
import json


def _r(new, old) -> str:
    if new is None or old is None or not old:
        return "    -"
    return f"{new / old:5.2f}"


def _f(x, fmt: str = "6.1f") -> str:
    return format(x, fmt) if isinstance(x, (int, float)) else "     -"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    args = ap.parse_args()
    old, new = (json.load(open(p)) for p in (args.old, args.new))
    print(f"old: {old.get('date')} load {old['machine'].get('load_average')}  "
          f"threads {old['machine'].get('numba_threads')}")
    print(f"new: {new.get('date')} load {new['machine'].get('load_average')}  "
          f"threads {new['machine'].get('numba_threads')}")
    print(f"{'object':7} {'mode':5} {'method':16} {'update old/new':>15} {'ratio':>5} {'select old/new':>15} "
          f"{'ratio':>5} {'total old/new':>15} {'ratio':>5} {'overhead old/new':>17}")
    totals = []
    for obj, o_new in new["objects"].items():
        o_old = old["objects"].get(obj)
        if o_old is None:
            continue
        for mode, methods in o_new["modes"].items():
            for method, n in methods.items():
                o = o_old["modes"].get(mode, {}).get(method)
                if o is None:
                    continue
                totals.append(n["total_ms_p50"] / o["total_ms_p50"])
                print(f"{obj:7} {mode:5} {method:16} {_f(o['update_ms_p50'])} {_f(n['update_ms_p50'])}  "
                      f"{_r(n['update_ms_p50'], o['update_ms_p50'])} {_f(o['select_ms_p50'])} "
                      f"{_f(n['select_ms_p50'])}  {_r(n['select_ms_p50'], o['select_ms_p50'])} "
                      f"{_f(o['total_ms_p50'])} {_f(n['total_ms_p50'])}  {_r(n['total_ms_p50'], o['total_ms_p50'])} "
                      f"{_f(o.get('overhead_ratio'), '8.2f')} {_f(n.get('overhead_ratio'), '8.2f')}")
    if totals:
        geo = 1.0
        for t in totals:
            geo *= t
        print(f"total per touch, new / old: geometric mean {geo ** (1 / len(totals)):.2f} over {len(totals)} cases")
    print(f"{'object':7} {'kernel vs trimesh old':>22} {'new':>6} {'queries/s old':>14} {'new':>10}")
    for obj, o_new in new["objects"].items():
        o_old = old["objects"].get(obj, {})
        kn, ko = o_new.get("kernel") or {}, o_old.get("kernel") or {}
        qo, qn = ko.get("kernel_queries_per_s", 0) / 1e6, kn.get("kernel_queries_per_s", 0) / 1e6
        print(f"{obj:7} {_f(ko.get('ratio'), '22.0f')} {_f(kn.get('ratio'), '6.0f')} "
              f"{_f(qo, '13.2f')}M {_f(qn, '9.2f')}M")


if __name__ == "__main__":
    main()
