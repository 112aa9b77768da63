"""``chddp reproduce`` (chddp_opt.studies): the --fast reproduction checks its own headline (CHDDP
below the KDRRT mean on every map), its numbers agree with its runs table and its write-up, the
figures exist, a re-run reuses the runs, and bad options exit 2 with one line."""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from chddp_opt import studies
from chddp_opt import sweep as sw


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    report = studies.reproduce(studies.FAST, out, out / "data", progress=False)
    return out, report


def test_fast_reproduction_checks_its_headline(fast):
    out, report = fast
    rows = sw.read_table(out / "data" / "runs.parquet")
    assert report.runs["total"] == len(rows) and report.runs["ran"] == len(rows)
    for name in studies.FAST.problems:  # recomputed here from the table, not taken from the report
        ch = [r for r in rows if r["problem"] == name and r["method"] == "chddp"]
        kd = [r for r in rows if r["problem"] == name and r["method"] == "kdrrt"]
        assert len(ch) == 1 and len(kd) == studies.FAST.kdrrt_seeds
        assert ch[0]["success"] and ch[0]["collision_free"] and ch[0]["param.homotopy_classes"] == 1
        kd_mean = np.mean([r["cost"] for r in kd if r["success"]])
        assert ch[0]["cost"] < kd_mean
        row = next(c for c in report.comparison if c["problem"] == name)
        assert row["ratio"] == pytest.approx(ch[0]["cost"] / kd_mean)
        assert row["chddp_switches"] < row["kdrrt_switches_median"]
    assert report.headline
    assert {c["problem"] for c in report.checks if c["name"] == "headline" and c["ok"]} == set(studies.FAST.problems)


def test_refinement_starts_from_the_kdrrt_run_of_its_seed(fast):
    out, report = fast
    rows = sw.read_table(out / "data" / "runs.parquet")
    for name in studies.FAST.refine_problems:
        for r in (r for r in rows if r["problem"] == name and r["method"] == "kdrrt+chddp"):
            kd = next(k for k in rows if k["problem"] == name and k["method"] == "kdrrt" and k["seed"] == r["seed"])
            assert r["start_cost"] == pytest.approx(kd["cost"], rel=1e-9)  # the same KDRRT plan
            assert r["success"] and r["cost"] <= r["start_cost"]
    (ref,) = report.refinement
    assert ref["refined_mean"] < ref["kdrrt_mean"] and ref["own_start_ratio_max"] <= 1.0


def test_write_up_holds_the_numbers_and_figures(fast):
    out, report = fast
    text = (out / "results.md").read_text()
    assert "chddp reproduce --fast" in text and "regenerate" in text
    for c in report.comparison:
        line = next(ln for ln in text.splitlines() if ln.startswith(f"| {c['problem']} | {c['chddp_cost']:.1f} |"))
        assert f"**{c['ratio']:.3f}**" in line
    for f in re.findall(r"!\[[^]]*\]\(([^)]+)\)", text):  # every figure the page shows exists
        path = out / f
        assert path.exists(), f
        with Image.open(path) as im:
            assert im.format == "PNG" and 300 <= im.width <= 2500 and 200 <= im.height <= 1500
        assert path.stat().st_size < 400_000
    names = {p.name for p in (out / "figures").iterdir()}
    assert {"costs.png", "homotopy.png", "scaling.png", "refinement_costs.png"} <= names
    assert {f"{p}_trajectories.png" for p in studies.FAST.problems} <= names
    ex = report.scaling["exponents"]
    assert ex["horizon"]["total"] is not None and f"total {ex['horizon']['total']:.2f}" in text


def test_homotopy_figure_shows_several_classes(fast):
    _, report = fast
    solved = [h for h in report.homotopy if h["success"]]
    assert len(solved) >= 2 and len({tuple(h["signature"]) for h in solved}) == len(solved)
    assert sum(h["returned"] for h in report.homotopy) == 1


def test_rerun_reuses_the_runs(fast):
    out, report = fast
    again = studies.reproduce(replace(studies.FAST, parts=("comparison",)), out, out / "data", progress=False)
    expected = len(studies.FAST.problems) * (1 + studies.FAST.kdrrt_seeds)
    assert again.runs["ran"] == 0 and again.runs["skipped"] == expected
    assert [c["ratio"] for c in again.comparison] == [c["ratio"] for c in report.comparison]


def test_full_run_checks_the_paper_targets():
    """The full configuration's checks fail where they should (fabricated rows, no solving)."""
    rep = studies.ReproduceReport(out="x", data="y")
    rep.comparison = [dict(problem="a", chddp_cost=40.0, chddp_status="solved", kdrrt_mean=100.0, ratio=0.4,
                           chddp_switches=2, kdrrt_switches_median=50.0),
                      dict(problem="b", chddp_cost=60.0, chddp_status="solved", kdrrt_mean=100.0, ratio=0.6,
                           chddp_switches=60, kdrrt_switches_median=50.0),
                      dict(problem="c", chddp_cost=math.nan, chddp_status="not_found", kdrrt_mean=100.0,
                           ratio=math.nan, chddp_switches=None, kdrrt_switches_median=50.0)]
    checks = {(c["name"], c["problem"]): c["ok"] for c in studies._checks(studies.FULL, rep)}
    assert checks[("headline", "a")] and checks[("headline", "b")] and not checks[("headline", "c")]
    assert checks[("ratio", "a")] and not checks[("ratio", "b")] and not checks[("ratio", "c")]
    assert checks[("switches", "a")] and not checks[("switches", "b")]
    assert not studies.ReproduceReport(out="x", data="y", checks=[]).headline


def _cli(argv, capsys):
    parser = argparse.ArgumentParser(prog="chddp")
    studies.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["reproduce", *argv])
    return args.func(args), capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [(["--parts", "comparison,figures"], "chddp: --parts: unknown 'figures'"),
                                            (["--workers", "0"], "chddp: --workers: must be >= 1, got 0")])
def test_bad_options_exit_2(argv, expected, capsys):
    code, err = _cli(argv, capsys)
    assert code == 2 and err.strip().splitlines() == [err.strip()] and err.strip().startswith(expected)
