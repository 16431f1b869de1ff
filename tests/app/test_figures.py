"""``touchreg figure``: the parser wiring, a small, fast Fig. 2, and the benchmark figure."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from matplotlib.image import imread
from touchreg.app.experiments import figures


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="touchreg")
    figures.add_parser(parser.add_subparsers(dest="command"))
    return parser


def test_every_figure_has_a_subcommand():
    parser = make_parser()
    for name in figures.FIGURES:
        args = parser.parse_args(["figure", name, "--out", "somewhere"])
        assert args.func is figures._run_figure and args.figure_func is figures.FIGURES[name]
        assert args.seed == 0


def test_fig2_cli_writes_pngs(tmp_path, capsys, monkeypatch):
    original = figures.figure_fig2

    def coarse_fig2(out_dir, seed=0, n_samples=(10000, 4000)):  # 3 points per sweep keeps this fast
        return original(out_dir, seed=seed, n_samples=n_samples, n_points=(3, 3))

    monkeypatch.setitem(figures.FIGURES, "fig2", coarse_fig2)
    out = tmp_path / "figs"
    args = make_parser().parse_args(
        ["figure", "fig2", "--out", str(out), "--seed", "3", "--n-samples", "300", "200"]
    )
    assert args.n_samples == [300, 200]
    assert args.func(args) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(out / "fig2.png"), str(out / "fig2_slopes.png")]
    for p in printed:
        img = imread(p)
        assert img.shape[0] > 400 and img.shape[1] > 800
        assert np.std(img[..., :3]) > 0.05  # not a blank canvas


def test_bench_figure_from_bench_json(tmp_path):
    """`touchreg figure bench --from FILE` draws the per-touch bars and the scaling from a bench JSON."""
    import json

    row = dict(update_ms_p50=5.0, select_ms_p50=7.0, total_ms_p50=12.5)
    doc = {
        "date": "2026-12-14T00:00:00", "settings": {"threads": 2, "particles": 3200},
        "objects": {"A": {"modes": {"auto": {"weight": row, "kde": {**row, "select_ms_p50": 9.0}}}}},
        "scaling": {
            "particles": [dict(row, J=J, total_ms_p50=J / 100) for J in (800, 3200)],
            "faces": [dict(row, faces=f) for f in (1000, 10000)],
        },
    }
    src = tmp_path / "bench.json"
    src.write_text(json.dumps(doc))
    args = make_parser().parse_args(["figure", "bench", "--out", str(tmp_path / "fig"), "--from", str(src)])
    assert args.func(args) == 0
    png = tmp_path / "fig" / "bench.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    with pytest.raises(FileNotFoundError, match="touchreg bench --json"):
        figures.figure_bench(tmp_path / "fig", [tmp_path / "missing.json"])
