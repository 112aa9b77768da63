"""``chddp reproduce``: the CHDDP paper's experiments from one command (issue 11, items 1 and 3).

    chddp reproduce [--fast] [--out DIR] [--data DIR] [--workers N] [--parts LIST]

Parts (all by default):

``comparison``
    On the three paper-style box-pushing maps (``box_easy``, ``box_medium``, ``box_hard``), CHDDP
    initialised with the shortest homotopy seed (``homotopy_classes = 1``, as in the paper; seed
    0) against KDRRT over seeds 0..49: a cost bar chart with the KDRRT mean and its standard error,
    and per map the CHDDP trajectory beside the median-cost KDRRT trajectory, coloured by the pushed
    face (the paper's figure layout); mode-switch counts in the table.
``refinement``
    KDRRT alone against KDRRT + CHDDP (the KDRRT plan refined by the pipeline) on ``box_easy`` and
    ``box_hard``, same seeds (so each refined run starts from the KDRRT run of its seed).
``homotopy``
    The default pipeline with four homotopy seeds on ``box_homotopy``: the best CHDDP solution of
    each homotopy class, side by side (``Result.candidates`` keeps every seed's plans).
``scaling``
    :func:`chddp_opt.bench.scaling`: pipeline time and cost against the horizon T (box_easy with T
    fixed, 100 to 1600) and against the number of obstacles (seeded 20 m fields, 5 to 50), with the
    fitted growth exponents (time ~ size^p).

Every solve of the first two parts is a job of :mod:`chddp_opt.sweep` in one table
(``DATA/runs.parquet``): parallel local processes, compiled code warmed once per worker, and a
killed reproduction resumes where it stopped (finished jobs are skipped). ``--out DIR`` gets
``results.md`` (the numbers, the checks, how to regenerate) and ``figures/*.png``; ``--data DIR``
(default ``out/reproduce/data``, or ``out/reproduce-fast/data``) gets the runs table and
``reproduce.json``. ``chddp reproduce --out docs`` regenerates the committed ``docs/results.md``.

``--fast`` (the test suite runs it): 3 KDRRT seeds, one refinement problem with 2 seeds, two
homotopy classes, and small scaling points (obstacle fields timed up to the regions only, two
horizons), with short time limits. It checks its own headline: CHDDP's cost below the KDRRT mean
cost on every map (exit 1 otherwise). The full run also checks the paper's targets: CHDDP / KDRRT
mean <= 0.5 on every map (goal 0.3) and fewer mode switches than the KDRRT median.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import sweep as sw
from .files import jsonable, write_json_atomic, write_text_atomic

__all__ = ["ReproduceConfig", "ReproduceReport", "FULL", "FAST", "PARTS", "reproduce", "add_parser", "run"]

ROOT = Path(__file__).resolve().parent.parent
PARTS = ("comparison", "refinement", "homotopy", "scaling")


@dataclass(frozen=True)
class ReproduceConfig:
    """What ``chddp reproduce`` runs.

    Attributes:
        problems: the comparison maps (problem names in ``problems_dir``).
        kdrrt_seeds: KDRRT runs per map (seeds 0..n-1); CHDDP runs seed 0 once.
        chddp_homotopy_classes: homotopy seeds of the compared CHDDP run (1: the shortest, as in
            the paper).
        refine_problems, refine_seeds: KDRRT + CHDDP maps and seeds (0..n-1, a prefix of the KDRRT
            seeds, so each refined run has its own KDRRT start in the table).
        homotopy_problem, homotopy_classes: the homotopy figure's map and number of seeds.
        chddp_time_limit, kdrrt_time_limit: seconds per run (None: each method's default; the
            KDRRT limit also bounds the KDRRT part of KDRRT + CHDDP).
        scaling_obstacles, scaling_horizons: sizes of the scaling study; scaling_whole: time the
            whole pipeline on the obstacle fields (False: seed paths and regions only);
            scaling_runs: repeats per size (minimum and median kept).
        workers: local processes for the runs (None: CPU count).
        parts: which of :data:`PARTS` to run.
        problems_dir: where the problem files are.
        fast: a label for the write-up (the --fast configuration).
    """

    problems: tuple[str, ...] = ("box_easy", "box_medium", "box_hard")
    kdrrt_seeds: int = 50
    chddp_homotopy_classes: int = 1
    refine_problems: tuple[str, ...] = ("box_easy", "box_hard")
    refine_seeds: int = 50
    homotopy_problem: str = "box_homotopy"
    homotopy_classes: int = 4
    chddp_time_limit: float | None = None
    kdrrt_time_limit: float | None = None
    scaling_obstacles: tuple[int, ...] = (5, 10, 20, 30, 50)
    scaling_horizons: tuple[int, ...] = (100, 200, 400, 800, 1600)
    scaling_whole: bool = True
    scaling_runs: int = 1
    workers: int | None = None
    parts: tuple[str, ...] = PARTS
    problems_dir: str = str(ROOT / "problems")
    fast: bool = False

    def __post_init__(self):
        bad = [p for p in self.parts if p not in PARTS]
        if bad:
            raise ValueError(f"parts: unknown {bad[0]!r} (choose from {', '.join(PARTS)})")
        if self.kdrrt_seeds < 1 or self.refine_seeds < 0 or self.refine_seeds > self.kdrrt_seeds:
            raise ValueError("seeds: need kdrrt_seeds >= 1 and 0 <= refine_seeds <= kdrrt_seeds")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers: must be >= 1, got {self.workers}")


#: the full reproduction (docs/results.md)
FULL = ReproduceConfig()
#: ``--fast``: a few seeds, short limits, small scaling points (the test suite runs it)
FAST = ReproduceConfig(kdrrt_seeds=3, refine_problems=("box_easy",), refine_seeds=2, homotopy_classes=2,
                       chddp_time_limit=40.0, kdrrt_time_limit=30.0, scaling_obstacles=(5, 10),
                       scaling_horizons=(220, 300), scaling_whole=False, fast=True)


@dataclass
class ReproduceReport:
    """What a reproduction found: one dict per table row, the checks, the files written."""

    out: str
    data: str
    comparison: list[dict] = field(default_factory=list)
    refinement: list[dict] = field(default_factory=list)
    homotopy: list[dict] = field(default_factory=list)
    homotopy_run: dict = field(default_factory=dict)  # the solve behind the homotopy figure
    scaling: dict = field(default_factory=dict)
    checks: list[dict] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    markdown: str = ""
    seconds: float = 0.0
    runs: dict = field(default_factory=dict)  # jobs: total, ran, skipped

    @property
    def headline(self) -> bool:
        """CHDDP's cost below the KDRRT mean cost on every map (the check --fast runs)."""
        rows = [c for c in self.checks if c["name"] == "headline"]
        return bool(rows) and all(c["ok"] for c in rows)


# --------------------------------------------------------------------------------------------
# the runs
# --------------------------------------------------------------------------------------------

def _problem(cfg: ReproduceConfig, name: str):
    from .problem import load_problem

    path = Path(cfg.problems_dir) / f"{name}.yaml"
    return str(path), load_problem(path)


def _jobs(cfg: ReproduceConfig) -> list[sw.Job]:
    """The comparison and refinement runs, as sweep jobs (trajectories kept for the figures)."""
    jobs: list[sw.Job] = []
    chddp_params = (("homotopy_classes", (cfg.chddp_homotopy_classes,)),)

    def add(name: str, method: str, seeds, params=(), limit=None):
        path, problem = _problem(cfg, name)
        s = sw.Sweep(name="reproduce", problems=((f"problems/{name}.yaml", path, problem),), methods=(method,),
                     seeds=tuple(seeds), parameters=params, time_limit=limit, trajectories=True)
        jobs.extend(s.jobs())

    if "comparison" in cfg.parts:
        for name in cfg.problems:
            add(name, "chddp", (0,), chddp_params, cfg.chddp_time_limit)
            add(name, "kdrrt", range(cfg.kdrrt_seeds), (), cfg.kdrrt_time_limit)
    if "refinement" in cfg.parts and cfg.refine_seeds:
        for name in cfg.refine_problems:
            if "comparison" not in cfg.parts or name not in cfg.problems:
                add(name, "kdrrt", range(cfg.refine_seeds), (), cfg.kdrrt_time_limit)
            add(name, "kdrrt+chddp", range(cfg.refine_seeds), (), cfg.kdrrt_time_limit)
    return jobs


def _trajectory(row: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    t = row.get("trajectory")
    if not t:
        return None, None
    d = json.loads(t)
    return np.asarray(d["x"], float), np.asarray(d["mode"], int)


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0


def _median_run(rows: list[dict]) -> dict | None:
    """The successful run with the (lower) median cost."""
    ok = sorted((r for r in rows if r["success"]), key=lambda r: (r["cost"], r["seed"]))
    return ok[(len(ok) - 1) // 2] if ok else None


def _comparison(cfg: ReproduceConfig, rows: list[dict]) -> list[dict]:
    out = []
    for name in cfg.problems:
        ch = [r for r in rows if r["problem"] == name and r["method"] == "chddp"]
        kd = [r for r in rows if r["problem"] == name and r["method"] == "kdrrt"]
        kd_ok = [r for r in kd if r["success"]]
        c = ch[0] if ch else None
        mean, se = _mean_se([r["cost"] for r in kd_ok])
        sw_k = [r["mode_switches"] for r in kd_ok]
        out.append(dict(
            problem=name, chddp_status=c["status"] if c else "missing", chddp_cost=c["cost"] if c else math.nan,
            chddp_switches=c["mode_switches"] if c else None, chddp_seconds=c["wall_s"] if c else math.nan,
            chddp_horizon=c["horizon"] if c else None,
            kdrrt_runs=len(kd), kdrrt_successes=len(kd_ok), kdrrt_mean=mean, kdrrt_se=se,
            kdrrt_median=float(np.median([r["cost"] for r in kd_ok])) if kd_ok else math.nan,
            kdrrt_min=float(min(r["cost"] for r in kd_ok)) if kd_ok else math.nan,
            kdrrt_switches_mean=float(np.mean(sw_k)) if sw_k else math.nan,
            kdrrt_switches_median=float(np.median(sw_k)) if sw_k else math.nan,
            kdrrt_seconds_mean=float(np.mean([r["wall_s"] for r in kd])) if kd else math.nan,
            kdrrt_seconds_max=float(np.max([r["wall_s"] for r in kd])) if kd else math.nan,
            ratio=(c["cost"] / mean) if c and c["success"] and np.isfinite(mean) and mean > 0 else math.nan))
    return out


def _refinement(cfg: ReproduceConfig, rows: list[dict]) -> list[dict]:
    out = []
    for name in cfg.refine_problems:
        kd = {r["seed"]: r for r in rows if r["problem"] == name and r["method"] == "kdrrt"
              and r["seed"] < cfg.refine_seeds}
        rf = [r for r in rows if r["problem"] == name and r["method"] == "kdrrt+chddp"]
        kd_ok = [r for r in kd.values() if r["success"]]
        rf_ok = [r for r in rf if r["success"]]
        own = [(r["cost"] / r["start_cost"], r["mode_switches"] < (r["start_switches"] or 0))
               for r in rf_ok if np.isfinite(r.get("start_cost", math.nan)) and r["start_cost"] > 0]
        km, kse = _mean_se([r["cost"] for r in kd_ok])
        rm, rse = _mean_se([r["cost"] for r in rf_ok])
        out.append(dict(
            problem=name, runs=len(rf), kdrrt_successes=len(kd_ok), refined_successes=len(rf_ok),
            kdrrt_mean=km, kdrrt_se=kse, refined_mean=rm, refined_se=rse,
            ratio=rm / km if np.isfinite(km) and km > 0 else math.nan,
            own_start_ratio_mean=float(np.mean([o[0] for o in own])) if own else math.nan,
            own_start_ratio_max=float(np.max([o[0] for o in own])) if own else math.nan,
            fewer_switches=float(np.mean([o[1] for o in own])) if own else math.nan,
            kdrrt_switches_mean=float(np.mean([r["mode_switches"] for r in kd_ok])) if kd_ok else math.nan,
            refined_switches_mean=float(np.mean([r["mode_switches"] for r in rf_ok])) if rf_ok else math.nan,
            refined_from_kdrrt=sum(r.get("origin") == "kdrrt" for r in rf_ok),
            refined_seconds_mean=float(np.mean([r["wall_s"] for r in rf])) if rf else math.nan))
    return out


def _homotopy(cfg: ReproduceConfig) -> tuple[Any, dict, list[dict], list[dict]]:
    """The pipeline with several homotopy seeds; per class (h-signature) its best successful plan
    by objective plus switching cost, as the pipeline chooses."""
    import warnings

    import chddp_opt

    from .compiled import iris_cache
    from .evaluation import mode_switches, switch_matrix, switching
    from .pipeline import SolveOptions

    _path, problem = _problem(cfg, cfg.homotopy_problem)
    options = SolveOptions(seed=0, homotopy_classes=cfg.homotopy_classes, cache_dir=iris_cache())
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = chddp_opt.solve(problem, options, time_limit=cfg.chddp_time_limit)
    seconds = time.perf_counter() - t
    C = switch_matrix(problem.make_system(), problem.mode_switch_cost)
    total = lambda c: c.cost + switching(C, c.modes)  # noqa: E731
    classes: dict[tuple, Any] = {}
    lengths: dict[tuple, float] = {}
    for c in result.candidates:
        sig = tuple(np.round(np.asarray(c.seed_path.signature, float), 2))
        lengths.setdefault(sig, float(c.seed_path.length))
        if c.success and (sig not in classes or total(c) < total(classes[sig])):
            classes[sig] = c
    rows, panels = [], []
    for k, sig in enumerate(lengths, start=1):
        c = classes.get(sig)
        chosen = c is not None and np.array_equal(np.asarray(c.xs), np.asarray(result.xs))
        rows.append(dict(homotopy_class=k, signature=[float(v) for v in sig], seed_length=lengths[sig],
                         success=c is not None, cost=c.cost if c is not None else math.nan,
                         mode_switches=mode_switches(c.modes) if c is not None else None, returned=bool(chosen)))
        if c is not None:
            panels.append(dict(title=f"class {k}{' (returned)' if chosen else ''}: cost {c.cost:.1f}, "
                                     f"{mode_switches(c.modes)} switches\nseed path {lengths[sig]:.1f} m",
                               xs=np.asarray(c.xs), modes=np.asarray(c.modes)))
    return problem, dict(seconds=seconds, status=result.status.value, cost=result.cost), rows, panels


def _scaling(cfg: ReproduceConfig) -> dict:
    from .bench import scaling

    return scaling(obstacles=cfg.scaling_obstacles, horizons=cfg.scaling_horizons, seed=0, runs=cfg.scaling_runs,
                   whole=cfg.scaling_whole)


# --------------------------------------------------------------------------------------------
# figures and the write-up
# --------------------------------------------------------------------------------------------

def _panels(labelled_rows) -> list[dict]:
    """plot_comparison panels, one per (label, run row or None)."""
    panels = []
    for label, r in labelled_rows:
        xs, modes = _trajectory(r) if r else (None, None)
        title = (f"{label}, seed {r['seed']}\ncost {r['cost']:.1f}, {r['mode_switches']} switches"
                 if r and r["success"] else f"{label}: no solution")
        panels.append(dict(title=title, xs=xs, modes=modes))
    return panels


def _figures(cfg: ReproduceConfig, fig_dir: Path, rows: list[dict], comparison: list[dict],
             refinement: list[dict]) -> list[str]:
    from .plotting import plot_comparison, plot_cost_bars

    written = []
    if comparison:
        names = [c["problem"] for c in comparison]
        means = np.array([[c["chddp_cost"], c["kdrrt_mean"]] for c in comparison], float)
        errs = np.array([[0.0, c["kdrrt_se"]] for c in comparison], float)
        written.append(plot_cost_bars(fig_dir / "costs.png", names, ["CHDDP", f"KDRRT (mean of {cfg.kdrrt_seeds})"],
                                      means, errs, ylabel="cost (KDRRT: mean +- standard error)",
                                      title="CHDDP against KDRRT"))
        for name in names:
            _path, problem = _problem(cfg, name)
            ch = next((r for r in rows if r["problem"] == name and r["method"] == "chddp"), None)
            kd = _median_run([r for r in rows if r["problem"] == name and r["method"] == "kdrrt"])
            panels = _panels((("CHDDP", ch), ("KDRRT (median-cost run)", kd)))
            written.append(plot_comparison(fig_dir / f"{name}_trajectories.png", problem.workspace,
                                           list(problem.obstacles), panels, problem.make_system(),
                                           start=problem.start, goal=problem.goal, title=name, panel_size=4.0))
    if refinement:
        names = [r["problem"] for r in refinement]
        means = np.array([[r["kdrrt_mean"], r["refined_mean"]] for r in refinement], float)
        errs = np.array([[r["kdrrt_se"], r["refined_se"]] for r in refinement], float)
        written.append(plot_cost_bars(fig_dir / "refinement_costs.png", names, ["KDRRT", "KDRRT + CHDDP"], means, errs,
                                      ylabel="cost (mean +- standard error)",
                                      title=f"KDRRT plans refined by CHDDP ({cfg.refine_seeds} seeds)"))
        for name in names:
            _path, problem = _problem(cfg, name)
            rf = _median_run([r for r in rows if r["problem"] == name and r["method"] == "kdrrt+chddp"])
            if rf is None:
                continue
            kd = next((r for r in rows if r["problem"] == name and r["method"] == "kdrrt" and r["seed"] == rf["seed"]),
                      None)
            panels = _panels((("KDRRT", kd), ("KDRRT + CHDDP", rf)))
            written.append(plot_comparison(fig_dir / f"{name}_refinement.png", problem.workspace,
                                           list(problem.obstacles), panels, problem.make_system(),
                                           start=problem.start, goal=problem.goal,
                                           title=f"{name}: the median refined run and its KDRRT start", panel_size=4.0))
    return written


def _scaling_figure(fig_dir: Path, scaling: dict) -> str | None:
    from .plotting import plot_scaling

    panels = []
    ex = scaling.get("exponents", {})
    for key, size_key, xlabel in (("obstacles", "obstacles", "obstacles (20 m field)"),
                                  ("horizon", "T", "horizon T (steps, box_easy)")):
        rows = scaling.get(key) or []
        if not rows:
            continue
        sizes = [r[size_key] for r in rows]
        quantities = [q for q in ("total", "stage1", "stage2", "regions", "seed") if f"{q}_min_s" in rows[0]]
        series = {q: [r[f"{q}_min_s"] for r in rows] for q in quantities}
        panels.append(dict(sizes=sizes, series=series, xlabel=xlabel, ylabel="seconds (minimum)",
                           title=f"time against {key}",
                           fit={q: ex.get(key, {}).get(q) for q in quantities if ex.get(key, {}).get(q) is not None}))
        if "cost" in rows[0]:
            panels.append(dict(sizes=sizes, series={"cost": [r["cost"] if r.get("success") else math.nan
                                                              for r in rows]},
                               xlabel=xlabel, ylabel="cost (solved runs)", title=f"cost against {key}", log=False))
    if not panels:
        return None
    return plot_scaling(fig_dir / "scaling.png", panels, title="pipeline scaling")


def _f(v: Any, spec: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _machine() -> str:
    """The load average now (1 / 5 / 15 min)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"


def _markdown(cfg: ReproduceConfig, report: ReproduceReport, version: str, started: str, load_start: str,
              load_end: str, fig_rel: str) -> str:
    cmd = "chddp reproduce" + (" --fast" if cfg.fast else "") + f" --out {report.out}"
    lines = [f"# Reproducing the CHDDP paper's experiments{' (fast mode)' if cfg.fast else ''}", "",
             f"Generated by `{cmd}` (module `chddp_opt.studies`); regenerate with the same command. Runs are "
             f"cached in `{report.data}/runs.parquet` (a re-run reuses finished runs: delete the folder to "
             "start afresh).", "",
             f"* code: chddp_opt {version}; started {started}; {report.seconds / 60:.1f} min wall",
             f"* machine: {os.cpu_count()} CPUs, load average (1 / 5 / 15 min) {load_start} at the start and "
             f"{load_end} at the end; times are wall seconds per run with {cfg.workers or os.cpu_count()} runs "
             "in parallel, so they depend on the load",
             f"* runs: {report.runs.get('total', 0)} solver jobs ({report.runs.get('ran', 0)} run now, "
             f"{report.runs.get('skipped', 0)} reused)", ""]
    if report.checks:
        lines += ["## Checks", "", "| check | problem | value | target | ok |", "|---|---|---|---|---|"]
        for c in report.checks:
            lines.append(f"| {c['name']} | {c['problem']} | {c['value']} | {c['target']} | "
                         f"{'yes' if c['ok'] else '**no**'} |")
        lines.append("")
    if report.comparison:
        lines += ["## CHDDP against KDRRT", "",
                  f"CHDDP from the shortest homotopy seed (`homotopy_classes = {cfg.chddp_homotopy_classes}`, seed 0, "
                  f"one run: it is deterministic) against {cfg.kdrrt_seeds} KDRRT runs "
                  f"(seeds 0..{cfg.kdrrt_seeds - 1}; "
                  "OMPL control RRT, random face and controls per extension). Cost = the objective of SPEC 4 "
                  "(control effort plus goal term; the switching term is separate), the same function for both. "
                  "KDRRT statistics over its successful runs.", "",
                  "| problem | CHDDP cost | KDRRT mean +- s.e. | KDRRT median | CHDDP / KDRRT mean | CHDDP switches "
                  "| KDRRT switches mean (median) | KDRRT success | CHDDP s | KDRRT s mean (max) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for c in report.comparison:
            lines.append(f"| {c['problem']} | {_f(c['chddp_cost'])} | {_f(c['kdrrt_mean'])} +- {_f(c['kdrrt_se'])} | "
                         f"{_f(c['kdrrt_median'])} | **{_f(c['ratio'], '.3f')}** | {c['chddp_switches']} | "
                         f"{_f(c['kdrrt_switches_mean'])} ({_f(c['kdrrt_switches_median'], '.0f')}) | "
                         f"{c['kdrrt_successes']}/{c['kdrrt_runs']} | {_f(c['chddp_seconds'])} | "
                         f"{_f(c['kdrrt_seconds_mean'])} ({_f(c['kdrrt_seconds_max'])}) |")
        lines += ["", f"![costs]({fig_rel}/costs.png)", ""]
        for c in report.comparison:
            lines += [f"![{c['problem']}]({fig_rel}/{c['problem']}_trajectories.png)", ""]
        lines += ["Colours are the pushed face; outlines the box every 10 steps; green the start, red the goal.", ""]
    if report.refinement:
        lines += ["## KDRRT against KDRRT + CHDDP", "",
                  f"The same KDRRT runs (seeds 0..{cfg.refine_seeds - 1}), then each plan refined by the pipeline "
                  "(stage 1 tracking the KDRRT states from its modes, then stage 2; the cheaper valid plan is kept). "
                  "`/start`: a refined run's cost over the cost of the KDRRT plan it started from.", "",
                  "| problem | KDRRT mean +- s.e. | KDRRT + CHDDP mean +- s.e. | ratio of means "
                  "| /start mean (worst) | "
                  "switches KDRRT -> refined (mean) | fewer switches | success KDRRT, refined | refined s mean |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in report.refinement:
            lines.append(f"| {r['problem']} | {_f(r['kdrrt_mean'])} +- {_f(r['kdrrt_se'])} | "
                         f"{_f(r['refined_mean'])} +- "
                         f"{_f(r['refined_se'])} | {_f(r['ratio'], '.3f')} | {_f(r['own_start_ratio_mean'], '.3f')} "
                         f"({_f(r['own_start_ratio_max'], '.3f')}) | {_f(r['kdrrt_switches_mean'])} -> "
                         f"{_f(r['refined_switches_mean'])} | {_f(100 * r['fewer_switches'], '.0f')} % | "
                         f"{r['kdrrt_successes']}, {r['refined_successes']} of {r['runs']} | "
                         f"{_f(r['refined_seconds_mean'])} |")
        lines += ["", f"![refinement costs]({fig_rel}/refinement_costs.png)", ""]
        for r in report.refinement:
            lines += [f"![{r['problem']} refinement]({fig_rel}/{r['problem']}_refinement.png)", ""]
    if report.homotopy:
        lines += ["## Homotopy classes", "",
                  f"The pipeline with {cfg.homotopy_classes} homotopy seeds on `{cfg.homotopy_problem}` (shortest "
                  "visibility-graph paths in distinct classes by h-signature); each class's best successful plan. "
                  "The pipeline returns the cheapest by objective plus switching cost "
                  f"({_f(report.homotopy_run.get('seconds'))} s for the whole solve).", "",
                  "| class | seed length m | solved | cost | switches | returned |", "|---|---|---|---|---|---|"]
        for r in report.homotopy:
            lines.append(f"| {r['homotopy_class']} | {_f(r['seed_length'], '.2f')} | "
                         f"{'yes' if r['success'] else 'no'} | "
                         f"{_f(r['cost'])} | {r['mode_switches'] if r['mode_switches'] is not None else '-'} | "
                         f"{'yes' if r['returned'] else ''} |")
        lines += ["", f"![homotopy]({fig_rel}/homotopy.png)", ""]
    sc = report.scaling
    if sc.get("obstacles") or sc.get("horizon"):
        ex = sc.get("exponents", {})
        lines += ["## Scaling", "",
                  "`chddp_opt.bench.scaling`: minimum wall seconds per size (one run each unless stated), fresh IRIS "
                  "cache per run. Exponent p: least-squares slope of log(time) on log(size), time ~ size^p.", ""]
        if sc.get("obstacles"):
            whole = "whole pipeline" if cfg.scaling_whole else "seed paths and regions only"
            keys = [k for k in ("total", "seed", "regions", "stage1", "stage2") if f"{k}_min_s" in sc["obstacles"][0]]
            extra = cfg.scaling_whole
            lines += [f"Obstacles (seeded 20 m fields, `bench.obstacle_field(0, N)`, {whole}):", "",
                      "| N | " + " | ".join(f"{k} s" for k in keys) + (" | solved | cost | T |" if extra else " |"),
                      "|---|" + "---|" * (len(keys) + (3 if extra else 0))]
            for r in sc["obstacles"]:
                tail = (f" | {r.get('success', '-')} | {_f(r.get('cost'))} | {r.get('horizon', '-')} |" if extra
                        else " |")
                lines.append(f"| {r['obstacles']} | " + " | ".join(_f(r[f'{k}_min_s'], '.2f') for k in keys) + tail)
            lines += ["", "Exponents (obstacles): " + ", ".join(f"{k} {_f(v, '.2f')}" for k, v in
                                                               ex.get("obstacles", {}).items()), ""]
        if sc.get("horizon"):
            keys = [k for k in ("total", "seed", "regions", "stage1", "stage2") if f"{k}_min_s" in sc["horizon"][0]]
            lines += ["Horizon (`box_easy` with T fixed, whole pipeline):", "",
                      "| T | " + " | ".join(f"{k} s" for k in keys) + " | solved | cost |",
                      "|---|" + "---|" * (len(keys) + 2)]
            for r in sc["horizon"]:
                lines.append(f"| {r['T']} | " + " | ".join(_f(r[f'{k}_min_s'], '.2f') for k in keys)
                             + f" | {r.get('success', '-')} | {_f(r.get('cost'))} |")
            lines += ["", "Exponents (horizon): " + ", ".join(f"{k} {_f(v, '.2f')}" for k, v in
                                                             ex.get("horizon", {}).items()), ""]
        lines += [f"![scaling]({fig_rel}/scaling.png)", ""]
    return "\n".join(lines) + "\n"


def _checks(cfg: ReproduceConfig, report: ReproduceReport) -> list[dict]:
    out = []
    for c in report.comparison:
        ok = bool(np.isfinite(c["chddp_cost"]) and np.isfinite(c["kdrrt_mean"]) and c["chddp_status"] == "solved"
                  and c["chddp_cost"] < c["kdrrt_mean"])
        out.append(dict(name="headline", problem=c["problem"], ok=ok, target="CHDDP cost < KDRRT mean",
                        value=f"{_f(c['chddp_cost'])} vs {_f(c['kdrrt_mean'])}"))
    if not cfg.fast:
        for c in report.comparison:
            out.append(dict(name="ratio", problem=c["problem"], ok=bool(c["ratio"] <= 0.5), target="<= 0.5 (goal 0.3)",
                            value=_f(c["ratio"], ".3f")))
            out.append(dict(name="switches", problem=c["problem"],
                            ok=bool(c["chddp_switches"] is not None
                                    and c["chddp_switches"] < c["kdrrt_switches_median"]),
                            target="CHDDP < KDRRT median",
                            value=f"{c['chddp_switches']} vs {_f(c['kdrrt_switches_median'], '.0f')}"))
        for r in report.refinement:
            out.append(dict(name="refinement", problem=r["problem"], ok=bool(r["own_start_ratio_max"] <= 0.7),
                            target="every refined run <= 0.7 x its KDRRT start",
                            value=f"worst {_f(r['own_start_ratio_max'], '.3f')}"))
    return out


# --------------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------------

def reproduce(config: ReproduceConfig = FULL, out: str | os.PathLike | None = None,
              data: str | os.PathLike | None = None, *, progress: bool | None = None) -> ReproduceReport:
    """Run the reproduction; write ``OUT/results.md`` and ``OUT/figures/*.png`` (OUT default
    ``out/reproduce`` or ``out/reproduce-fast``) and ``DATA/runs.parquet`` + ``DATA/reproduce.json``
    (DATA default: ``out/reproduce[-fast]/data``, whatever OUT is). Returns the report (its
    ``headline`` is the --fast check)."""
    t0 = time.perf_counter()
    cfg = config
    default = Path("out") / ("reproduce-fast" if cfg.fast else "reproduce")
    out = Path(out) if out is not None else default
    data = Path(data) if data is not None else default / "data"  # not under OUT: OUT may be docs/
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    data.mkdir(parents=True, exist_ok=True)
    started, load_start = time.strftime("%Y-%m-%d %H:%M %Z"), _machine()
    version = sw._version()
    report = ReproduceReport(out=str(out), data=str(data))

    jobs = _jobs(cfg)
    rows: list[dict] = []
    if jobs:
        res = sw.run_jobs(jobs, data / "runs.parquet", name="reproduce", workers=cfg.workers, progress=progress)
        rows = res.rows
        report.runs = dict(total=res.total, ran=res.ran, skipped=res.skipped)
    if "comparison" in cfg.parts:
        report.comparison = _comparison(cfg, rows)
    if "refinement" in cfg.parts:
        report.refinement = _refinement(cfg, rows)
    report.figures += _figures(cfg, fig_dir, rows, report.comparison, report.refinement)
    if "homotopy" in cfg.parts:
        from .plotting import plot_comparison

        problem, report.homotopy_run, report.homotopy, panels = _homotopy(cfg)
        report.figures.append(plot_comparison(fig_dir / "homotopy.png", problem.workspace, list(problem.obstacles),
                                              panels, problem.make_system(), start=problem.start, goal=problem.goal,
                                              title=f"{problem.name}: CHDDP in {len(panels)} homotopy classes",
                                              panel_size=3.6))
    if "scaling" in cfg.parts:
        report.scaling = _scaling(cfg)
        f = _scaling_figure(fig_dir, report.scaling)
        if f:
            report.figures.append(f)
    report.checks = _checks(cfg, report)
    report.seconds = time.perf_counter() - t0
    fig_rel = os.path.relpath(fig_dir, out)
    text = _markdown(cfg, report, version, started, load_start, _machine(), fig_rel)
    md = out / "results.md"
    write_text_atomic(md, text)
    report.markdown = str(md)
    doc = dict(config=asdict(cfg), version=version, started=started, seconds=report.seconds, runs=report.runs,
               comparison=report.comparison, refinement=report.refinement, homotopy=report.homotopy,
               homotopy_run=report.homotopy_run,
               scaling=report.scaling, checks=report.checks, figures=[os.path.relpath(f, out) for f in report.figures])
    write_json_atomic(data / "reproduce.json", jsonable(doc))
    return report


# --------------------------------------------------------------------------------------------
# command line (wired into ``chddp`` by cli.py: add_parser(subparsers), then run(args))
# --------------------------------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``reproduce`` sub-command to an argparse ``subparsers`` object; returns its parser."""
    p = subparsers.add_parser("reproduce", help="the CHDDP paper's experiments: figures and results.md",
                              description="CHDDP against 50 KDRRT runs on three box-pushing maps, KDRRT against "
                                          "KDRRT + CHDDP, the homotopy figure and the scaling study; writes "
                                          "results.md and figures.")
    p.add_argument("--fast", action="store_true", help="few seeds, short limits, small scaling points (minutes)")
    p.add_argument("--out", default=None, help="folder for results.md and figures/ (default out/reproduce[-fast])")
    p.add_argument("--data", default=None,
                   help="folder for the runs table and reproduce.json (default out/reproduce[-fast]/data)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: CPU count)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated parts (default: {','.join(PARTS)})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``chddp reproduce``: 0 when the headline holds (CHDDP below the KDRRT mean on every
    map), 1 when it does not (one line per failing map on stderr), 2 on bad input."""
    from .problem import ProblemError

    parts = tuple(p.strip() for p in str(args.parts).split(",") if p.strip())
    try:
        cfg = replace(FAST if args.fast else FULL, parts=parts, workers=args.workers)
    except ValueError as e:
        fld, _, rest = str(e).partition(": ")
        print(f"chddp: --{fld}: {rest}" if fld in ("parts", "workers") else f"chddp: {e}", file=sys.stderr)
        return 2
    try:
        report = reproduce(cfg, args.out, args.data, progress=False if args.no_progress else None)
    except (ProblemError, sw.SweepError) as e:
        print(f"chddp: {e}", file=sys.stderr)
        return 2
    for c in report.checks:
        print(f"{'ok ' if c['ok'] else 'NO '} {c['name']:<10} {c['problem']:<12} {c['value']} (target {c['target']})")
    print(f"wrote {report.markdown} and {len(report.figures)} figures ({report.seconds / 60:.1f} min)")
    bad = [c for c in report.checks if c["name"] == "headline" and not c["ok"]]
    for c in bad:
        print(f"chddp: headline not reproduced on {c['problem']}: CHDDP {c['value']} (KDRRT mean)", file=sys.stderr)
    if "comparison" in cfg.parts and not report.headline:
        return 1
    return 0
