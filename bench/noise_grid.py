"""Calibration under a wrong noise model: contacts at declaration and the share of declarations within tolerance,
per cell of ``touchreg table`` runs made with ``--contact-noise``, ``--contact-bias`` and ``--noise-model``.

Run: .venv/bin/python bench/noise_grid.py DIR [DIR ...]   (each DIR a ``touchreg table --out``; finished or not:
the journal ``table1_trials.jsonl`` is read)

Prints one markdown row per (object, mode, method, contact noise, bias, noise model): trials, declared, contacts at
declaration (mean ± s.e.), declarations within tolerance, and the learned noise's posterior mean of sigma at
declaration (mean over trials).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def cells(dirs: list[Path]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for d in dirs:
        settings = json.loads((d / "table1_run.json").read_text())["settings"]
        knobs = (settings.get("contact_noise", 0.1), settings.get("contact_bias", 0.0),
                 settings.get("noise_model", "fixed"))
        for line in (d / "table1_trials.jsonl").read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:  # a torn last line of a running table
                continue
            t = entry["trial"]
            out.setdefault((t["object"], t["mode"], t["method"], *knobs), []).append(t)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    print("| object | mode | method | contact noise | bias | noise model | trials | declared | contacts at "
          "declaration | within tolerance | learned sigma |")
    print("|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for key, trials in sorted(cells(args.dirs).items()):
        dec = [t for t in trials if t["declared"]]
        md = np.array([t["measurements_declared"] for t in dec], float)
        ok = sum(not t["false_convergence"] for t in dec)
        se = f" ± {md.std(ddof=1) / np.sqrt(len(md)):.1f}" if len(md) > 1 else ""
        sig = [t["noise_sigma_mean"] for t in dec if "noise_sigma_mean" in t]
        print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {key[4]:g} | {key[5]} | {len(trials)} | {len(dec)} | "
              + (f"{md.mean():.1f}{se}" if len(md) else "—") + f" | {ok}/{len(dec)} | "
              + (f"{np.mean(sig):.3f}" if sig else "—") + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
