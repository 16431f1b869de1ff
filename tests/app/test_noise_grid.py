"""bench/noise_grid.py, the calibration table docs/results/noise.md quotes: its pooling of a cell's groups and its
labels, against the committed trial records read directly."""

from __future__ import annotations

import gzip
import importlib.util
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results" / "noise"


def _noise_grid():
    spec = importlib.util.spec_from_file_location("noise_grid", ROOT / "bench" / "noise_grid.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_cells_groups_pool_into_one_row_per_object_and_mode():
    grid = _noise_grid()
    path = RESULTS / "floor" / "cellprior_trials.json.gz"
    with gzip.open(path, "rt") as f:
        runs = json.load(f)["runs"]
    by_cell: dict[tuple, list[dict]] = {}
    for run in runs:
        for t in run["trials"]:
            by_cell.setdefault((t["object"], t["mode"]), []).append(t)

    pooled = grid.cells([path], pool_priors=True)
    assert {(k[0], k[1]) for k in pooled} == set(by_cell)  # one row per (object, mode): the groups merged
    for key, trials in pooled.items():
        assert key[5] == "scaled (cell priors), no cap" and key[6] is None  # a prior given, the model noise pooled over
        direct = by_cell[(key[0], key[1])]
        assert len(trials) == len(direct) == 120  # four groups of 30
        mean = np.mean([t["measurements_declared"] for t in direct if t["declared"]])
        assert np.mean([t["measurements_declared"] for t in trials if t["declared"]]) == mean

    separate = grid.cells([path])  # without pooling: a row per group's prior
    assert len(separate) == len(runs)


def test_a_scaled_run_from_before_the_floor_or_the_cap_is_labelled_so():
    grid = _noise_grid()
    old = grid.cells([RESULTS / "scaled" / "h_n0.3_b0_trials.json.gz"])
    floor = grid.cells([RESULTS / "floor" / "h_n0.05_b0_trials.json.gz"])
    assert {k[5] for k in old} == {"scaled, floor 0, no cap"}
    assert {k[5] for k in floor} == {"scaled, no cap"}
    assert {k[5] for k in grid.cells([RESULTS / "cap" / "h_n0.05_b0_trials.json.gz"])} == {"scaled, cap at any rms"}
