"""``touchreg figure``: the parser wiring and a small, fast Fig. 2."""

from __future__ import annotations

import argparse

import numpy as np
from matplotlib.image import imread
from touchreg.app import figures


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
