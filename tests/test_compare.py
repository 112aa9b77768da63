"""``chddp compare`` (chddp_opt.compare): statistics against runs recomputed here, figures on pixels,
the same numbers with one or two worker processes, skipped methods, crashing runs, bad input."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import yaml
from PIL import Image

import chddp_opt
from chddp_opt import compare as cmp
from chddp_opt.baselines import kdrrt
from chddp_opt.pipeline import SolveOptions
from chddp_opt.plotting import mode_color, plot_comparison, plot_cost_bars
from chddp_opt.problem import load_problem

SMALL = dict(name="cmp_small", system="hybrid_integrator", workspace=[[0, 0], [4, 4]], start=[0.5, 0.5],
             goal=[3.5, 3.5], horizon=60,
             obstacles=[[[1.5, 1.5], [2.5, 1.5], [2.5, 2.5], [1.5, 2.5]]])


@pytest.fixture(scope="module")
def small_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("problems") / "cmp_small.yaml"
    path.write_text(yaml.safe_dump(SMALL))
    return str(path)


@pytest.fixture(scope="module")
def serial(small_path, tmp_path_factory):
    """One comparison of chddp and kdrrt over 3 seeds, run in this process."""
    out = tmp_path_factory.mktemp("cmp_out")
    notes: list[str] = []
    rows = cmp.compare([small_path], ["chddp", "kdrrt"], 3, workers=1, out=out, progress=False,
                       notes=notes)
    return rows, out, notes


def _row(rows, method):
    return next(r for r in rows if r["method"] == method)


def test_rows_match_runs_recomputed_here(serial, small_path):
    rows, _, notes = serial
    assert notes == []
    problem = load_problem(small_path)
    costs, switches = [], []
    for s in range(3):
        r = kdrrt.solve(problem, SolveOptions(seed=s))
        assert r.success
        costs.append(r.cost)
        switches.append(r.mode_switches)
    kd = _row(rows, "kdrrt")
    assert (kd["runs"], kd["successes"], kd["success_rate"]) == (3, 3, 1.0)
    assert kd["cost_mean"] == pytest.approx(np.mean(costs), rel=1e-9)
    assert kd["cost_se"] == pytest.approx(np.std(costs, ddof=1) / math.sqrt(3), rel=1e-9)
    assert kd["cost_median"] == pytest.approx(np.median(costs), rel=1e-9)
    assert kd["switches_median"] == np.median(switches)
    assert math.isnan(kd["cost_over_kdrrt_mean"])
    ch = _row(rows, "chddp")
    assert ch["runs"] == 1  # optimisation methods run the first seed only
    # the same options as compare's runs (its IRIS cache included)
    from chddp_opt.compiled import cache_dir
    direct = chddp_opt.solve(problem, SolveOptions(seed=0, cache_dir=str(cache_dir() / "iris")))
    assert ch["cost_mean"] == pytest.approx(direct.cost, rel=1e-6)
    assert ch["cost_over_kdrrt_mean"] == pytest.approx(direct.cost / np.mean(costs), rel=1e-6)


def test_outputs_written(serial):
    rows, out, _ = serial
    doc = json.loads((out / "compare.json").read_text())
    assert doc["methods"] == ["chddp", "kdrrt"] and doc["seeds"] == [0, 1, 2]
    assert len(doc["runs"]) == 4 and {r["method"] for r in doc["runs"]} == {"chddp", "kdrrt"}
    assert [r["cost_mean"] for r in doc["rows"]] == pytest.approx([r["cost_mean"] for r in rows])
    for name in ("costs.png", "cmp_small_trajectories.png"):
        img = Image.open(out / name)
        assert img.size[0] > 300 and img.size[1] > 200
    # the bar chart shows one colour per method
    px = np.asarray(Image.open(out / "costs.png").convert("RGB")).reshape(-1, 3)
    for j in range(2):
        c = np.round(np.array(_rgb(mode_color(j))) * 255)
        assert np.any(np.all(np.abs(px - c) <= 2, axis=1)), f"method {j} bar missing"


def _rgb(color: str):
    from matplotlib.colors import to_rgb
    return to_rgb(color)


def test_table_lists_every_row(serial):
    rows, _, _ = serial
    text = cmp.format_table(rows)
    lines = text.splitlines()
    assert len(lines) == 2 + len(rows)
    assert "cmp_small" in lines[2] and "chddp" in lines[2] and "kdrrt" in lines[3]


def test_two_workers_give_the_same_numbers(serial, small_path):
    rows, _, _ = serial
    par = cmp.compare([small_path], ["chddp", "kdrrt"], 3, workers=2, progress=False)
    for a, b in zip(rows, par):
        assert (a["method"], a["runs"], a["successes"]) == (b["method"], b["runs"], b["successes"])
        assert a["cost_mean"] == pytest.approx(b["cost_mean"], rel=1e-9)


def test_unavailable_method_is_skipped_with_a_note(small_path, monkeypatch):
    monkeypatch.setitem(cmp.METHOD_MODULES, "miqp", "chddp_opt.baselines.no_such_module")
    notes: list[str] = []
    rows = cmp.compare([small_path], ["kdrrt", "miqp"], 1, workers=1, progress=False, notes=notes)
    assert [r["method"] for r in rows] == ["kdrrt"]
    assert len(notes) == 1 and notes[0].startswith("miqp: skipped") and "\n" not in notes[0]


def test_a_crashing_run_is_a_recorded_failure(small_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("solver exploded\nsecond line")

    monkeypatch.setattr(chddp_opt, "solve", boom)
    rows = cmp.compare([small_path], ["kdrrt"], 2, workers=1, progress=False)
    r = rows[0]
    assert r["runs"] == 2 and r["successes"] == 0 and math.isnan(r["cost_mean"])
    assert r["failures"] == ["error: RuntimeError: solver exploded"]


def _args(*argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    cmp.add_parser(sub)
    return p.parse_args(["compare", *argv])


@pytest.mark.parametrize("argv, needle", [
    (["--methods", "chddp,nope"], "--methods: unknown 'nope'"),
    (["--seeds", "0"], "--seeds:"),
    (["--workers", "0"], "--workers:"),
    (["--time-limit", "-1"], "--time-limit:"),
])
def test_bad_options_exit_2_with_one_line(small_path, capsys, argv, needle):
    assert cmp.run(_args(small_path, *argv)) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_bad_problem_files_exit_2(small_path, tmp_path, capsys):
    assert cmp.run(_args(str(tmp_path / "missing.yaml"), "--seeds", "1")) == 2
    assert "\n" not in capsys.readouterr().err.strip()
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(dict(SMALL, start=[0.5])))
    assert cmp.run(_args(str(bad), "--seeds", "1")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("chddp: start:") and "\n" not in err
    f = tmp_path / "file"
    f.write_text("x")
    assert cmp.run(_args(small_path, "--out", str(f))) == 2
    assert "--out:" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# the two figures on their own
# ------------------------------------------------------------------------------------------

def test_comparison_figure_colours_modes_and_marks_missing(tmp_path):
    problem = load_problem_from(SMALL)
    system = problem.make_system()
    xs = np.array([[0.5, 0.5], [1.0, 0.5], [1.0, 1.0], [3.5, 3.5]])
    path = plot_comparison(tmp_path / "cmp.png", problem.workspace, list(problem.obstacles),
                           [dict(title="a", xs=xs, modes=np.array([0, 2, 1])),
                            dict(title="b", xs=None, modes=None)], system,
                           start=problem.start, goal=problem.goal)
    px = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3)
    for a in (0, 1, 2):
        c = np.round(np.array(_rgb(mode_color(a))) * 255)
        assert np.any(np.all(np.abs(px - c) <= 3, axis=1)), f"mode {a} colour missing"


def test_cost_bars_skip_missing_values(tmp_path):
    path = plot_cost_bars(tmp_path / "bars.png", ["p1", "p2"], ["m1", "m2"],
                          np.array([[1.0, 2.0], [np.nan, 3.0]]), np.array([[0.1, 0.2], [np.nan, 0.3]]))
    img = Image.open(path)
    assert img.size[0] >= 500


def load_problem_from(d):
    from chddp_opt.problem import parse_problem
    return parse_problem(d)
