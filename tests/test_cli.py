"""The ``chddp solve`` command (SPEC 7): exit codes, one-line errors, result.json and figures.

Every check of a solved run is made against independent truth: the trajectory in result.json is
re-simulated with ``system.rollout``, checked with the exact collision check, and its controls are
compared with the mode's bounds.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from chddp_opt.cli import main
from chddp_opt.environment import check_trajectory
from chddp_opt.objective import evaluate
from chddp_opt.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
BOX_EASY = PROBLEMS / "box_easy.yaml"

TOP_FIELDS = ("problem", "method", "seed", "status", "success", "cost", "cost_terms", "reached_goal",
              "goal_error", "collision_free", "min_clearance", "mode_switches", "shortest_segment",
              "horizon", "dt", "stages", "timings", "iterations", "trajectory")
TIMING_FIELDS = ("regions", "seed", "stage1", "stage2", "total")


def _strict_json(path: Path) -> dict:
    """Load JSON rejecting NaN/Infinity literals (not JSON; other tools choke on them)."""
    def bad(c):
        raise ValueError(f"non-JSON constant {c} in {path}")
    return json.loads(path.read_text(), parse_constant=bad)


def _cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """Run ``chddp`` in-process; argparse errors raise SystemExit, turn them into a code."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code if isinstance(e.code, int) else 1
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _chddp_command() -> list[str]:
    exe = Path(sys.executable).parent / "chddp"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "chddp_opt.cli"]


# ------------------------------------------------------------------------------------------
# a solved run: result.json, figures, independent re-check of the trajectory
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def subprocess_run(tmp_path_factory):
    """``chddp solve problems/box_easy.yaml --out DIR --plot --animate`` as a real subprocess."""
    out = tmp_path_factory.mktemp("cli_box_easy")
    proc = subprocess.run(_chddp_command() + ["solve", str(BOX_EASY), "--out", str(out), "--plot",
                                              "--animate"],
                          capture_output=True, text=True, timeout=300, cwd=str(ROOT))
    return proc, out


@pytest.fixture(scope="module")
def inprocess_run(tmp_path_factory):
    """``chddp_opt.cli.main`` on a Dubins problem with a non-default seed (fast)."""
    out = tmp_path_factory.mktemp("cli_dubins")
    mp = pytest.MonkeyPatch()
    import io
    o, e = io.StringIO(), io.StringIO()
    mp.setattr(sys, "stdout", o)
    mp.setattr(sys, "stderr", e)
    try:
        rc = main(["solve", str(PROBLEMS / "dubins_parking.yaml"), "--seed", "3", "--out", str(out),
                   "--plot", "--animate"])
    finally:
        mp.undo()
    return rc, o.getvalue(), e.getvalue(), out, PROBLEMS / "dubins_parking.yaml", 3


def test_subprocess_solve_exit_0(subprocess_run):
    proc, out = subprocess_run
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert (out / "result.json").is_file()
    assert "solved" in proc.stdout


def test_inprocess_solve_exit_0(inprocess_run):
    rc, stdout, stderr, out, _, _ = inprocess_run
    assert rc == 0, stderr
    assert "Traceback" not in stderr
    assert "dubins_parking" in stdout


@pytest.fixture(params=["subprocess_run", "inprocess_run"])
def run_record(request):
    """(result.json as dict, out dir, problem path, seed) for each solved run."""
    r = request.getfixturevalue(request.param)
    if request.param == "subprocess_run":
        proc, out = r
        assert proc.returncode == 0, proc.stderr
        return _strict_json(out / "result.json"), out, BOX_EASY, 0
    rc, _, stderr, out, path, seed = r
    assert rc == 0, stderr
    return _strict_json(out / "result.json"), out, path, seed


def test_result_json_has_every_spec_field(run_record):
    rec, _, path, seed = run_record
    problem = load_problem(path)
    missing = [f for f in TOP_FIELDS if f not in rec]
    assert not missing, f"result.json lacks {missing}"
    assert rec["problem"] == problem.name
    assert rec["method"] == "chddp"
    assert rec["seed"] == seed
    assert rec["status"] == "solved"
    assert rec["success"] is True and rec["reached_goal"] is True and rec["collision_free"] is True
    assert isinstance(rec["cost"], float) and math.isfinite(rec["cost"])
    assert isinstance(rec["cost_terms"], dict) and rec["cost_terms"]
    assert all(isinstance(v, float) for v in rec["cost_terms"].values())
    # the switching term is reported beside the cost, not in it (SPEC 4)
    assert rec["cost"] == pytest.approx(sum(v for k, v in rec["cost_terms"].items() if k != "switching"),
                                        rel=1e-9, abs=1e-9)
    assert rec["cost_terms"]["switching"] >= 0
    assert len(rec["goal_error"]) == problem.n
    assert isinstance(rec["min_clearance"], float) and rec["min_clearance"] > 0
    assert isinstance(rec["mode_switches"], int) and not isinstance(rec["mode_switches"], bool)
    assert isinstance(rec["horizon"], int) and rec["horizon"] > 0
    assert rec["dt"] == pytest.approx(problem.dt)
    assert set(TIMING_FIELDS) <= set(rec["timings"])
    t = rec["timings"]
    assert all(isinstance(t[k], (int, float)) and t[k] >= 0 for k in TIMING_FIELDS)
    assert t["total"] >= max(t[k] for k in TIMING_FIELDS if k != "total") - 1e-6
    assert t["total"] >= sum(t[k] for k in TIMING_FIELDS if k != "total") - 1e-3
    assert set(rec["iterations"]) >= {"stage1", "stage2"}
    assert all(isinstance(rec["iterations"][k], int) and rec["iterations"][k] >= 0
               for k in ("stage1", "stage2"))
    for name in ("stage1", "stage2"):  # per-stage status records (enum names)
        st = rec["stages"][name]
        assert st["status"] in ("converged", "max_iterations", "no_progress", "regularisation_limit",
                                "not_one_hot", "restoration_failed", "skipped")
        assert st["iterations"] == rec["iterations"][name]
    assert isinstance(rec["stages"]["stage1"]["one_hot"], bool)
    modes = rec["trajectory"]["mode"]
    runs = np.diff(np.flatnonzero(np.r_[True, np.diff(modes) != 0, True]))
    assert rec["shortest_segment"] == int(runs.min())
    assert rec["mode_switches"] == len(runs) - 1
    traj = rec["trajectory"]
    T = rec["horizon"]
    if problem.horizon is not None:
        assert T == problem.horizon
    assert len(traj["x"]) == T + 1 and all(len(r) == problem.n for r in traj["x"])
    assert len(traj["u"]) == T
    assert len(traj["mode"]) == T and all(isinstance(a, int) for a in traj["mode"])


def test_result_trajectory_resimulates_and_is_collision_free(run_record):
    rec, _, path, _ = run_record
    problem = load_problem(path)
    system = problem.make_system()
    xs = np.array(rec["trajectory"]["x"], float)
    us = np.array(rec["trajectory"]["u"], float).reshape(len(xs) - 1, system.m)
    modes = np.array(rec["trajectory"]["mode"], int)

    # the states are the rollout of the controls under the modes, from the start
    np.testing.assert_allclose(xs[0], problem.start, atol=1e-9)
    np.testing.assert_allclose(system.rollout(problem.start, us, modes), xs, atol=1e-6)

    # exact collision check, recomputed
    rep = check_trajectory(problem.environment(), system.footprint, system.config(xs))
    assert rep.collision_free, f"collides at pose {rep.first_collision}"
    assert rec["min_clearance"] == pytest.approx(rep.min_clearance, abs=1e-6)

    # modes valid, controls within the mode's bounds
    assert np.all((modes >= 0) & (modes < system.n_modes))
    assert np.all(us >= system.lower[modes] - 1e-9), "control below its mode's lower bound"
    assert np.all(us <= system.upper[modes] + 1e-9), "control above its mode's upper bound"
    assert rec["mode_switches"] == int(np.count_nonzero(np.diff(modes)))

    # goal reached within tolerance, recomputed (angles wrapped)
    err = np.abs(xs[-1] - problem.goal)
    for i in system.angle_indices:
        err[i] = abs((xs[-1, i] - problem.goal[i] + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(err <= problem.goal_tolerance + 1e-9), f"goal error {err}"
    np.testing.assert_allclose(rec["goal_error"], err, atol=1e-6)

    # the reported cost is the original objective of these controls
    cost, terms = evaluate(system, problem.start, problem.goal, problem.goal_tolerance, us, modes)
    assert rec["cost"] == pytest.approx(cost, rel=1e-6, abs=1e-6)
    for k, v in terms.items():
        assert rec["cost_terms"][k] == pytest.approx(v, rel=1e-6, abs=1e-6)


def test_figures_are_valid_images(run_record):
    _, out, _, _ = run_record
    png, gif = out / "solution.png", out / "solution.gif"
    assert png.is_file() and png.stat().st_size > 0
    assert gif.is_file() and gif.stat().st_size > 0
    with Image.open(png) as im:
        im.verify()
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100
        pixels = np.asarray(im.convert("RGB")).reshape(-1, 3)
        assert len(np.unique(pixels, axis=0)) > 3  # not a blank canvas
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert getattr(im, "n_frames", 1) > 1
        im.seek(im.n_frames - 1)  # every frame decodes
        im.load()


def test_no_temporary_files_left(run_record):
    _, out, _, _ = run_record
    names = sorted(p.name for p in out.iterdir())
    assert names == ["result.json", "solution.gif", "solution.png"], names


# ------------------------------------------------------------------------------------------
# bad input: exit 2, one line naming the field, no traceback, no result.json
# ------------------------------------------------------------------------------------------

def _base() -> dict:
    return yaml.safe_load(BOX_EASY.read_text())


def _with(**changes) -> dict:
    d = _base()
    for k, v in changes.items():
        if v is _DROP:
            del d[k]
        else:
            d[k] = v
    return d


_DROP = object()

# (id, file text or mapping or None for "no file", extra argv, text the error must mention)
BAD_INPUTS = [
    ("malformed_yaml", "system: box_pushing\nworkspace: [[0, 0], [10, 10]\nstart: [1, 1, 0]\n", [],
     "{path}"),
    ("list_not_mapping", "- system\n- box_pushing\n", [], "mapping"),
    ("empty_file", "", [], "mapping"),
    ("unknown_system", _with(system="rocket"), [], "system"),
    ("wrong_state_length", _with(start=[1.5, 1.5]), [], "start"),
    ("nan_in_start", _with(start=[float("nan"), 1.5, 0.0]), [], "start"),
    ("nan_in_goal_tolerance", _with(goal_tolerance=[0.1, float("nan"), 0.2]), [], "goal_tolerance"),
    ("nan_dt", _with(dt=float("nan")), [], "dt"),
    ("start_in_obstacle", _with(start=[3.5, 3.0, 0.0]), [], "start"),
    ("goal_outside_workspace", _with(goal=[11.0, 5.0, 0.0]), [], "goal"),
    ("self_intersecting_polygon", _with(obstacles=[[[3, 3], [4, 4], [4, 3], [3, 4]]]), [],
     "obstacles[0]"),
    ("missing_workspace", _with(workspace=_DROP), [], "workspace"),
    ("dt_zero", _with(dt=0), [], "dt"),
    ("dt_negative", _with(dt=-0.1), [], "dt"),
    ("horizon_zero", _with(horizon=0), [], "horizon"),
    ("horizon_negative", _with(horizon=-5), [], "horizon"),
    ("nonexistent_file", None, [], "{path}"),
    ("unknown_method", _with(), ["--method", "fastest"], "--method"),
]


def _write_problem(tmp_path: Path, content) -> Path:
    path = tmp_path / "problem.yaml"
    if content is None:
        return tmp_path / "does_not_exist.yaml"
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_text(yaml.safe_dump(content, sort_keys=False))
    return path


@pytest.mark.parametrize("content, extra, mention", [b[1:] for b in BAD_INPUTS],
                         ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_exit_2_one_line(tmp_path, capsys, content, extra, mention):
    path = _write_problem(tmp_path, content)
    out = tmp_path / "out"
    rc, _, err = _cli(["solve", path, "--out", out, "--plot", "--animate", *extra], capsys)
    assert rc == 2, f"exit {rc}, stderr {err!r}"
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].strip(), f"stderr is not one line: {err!r}"
    assert mention.format(path=path) in lines[0], f"{lines[0]!r} does not name {mention!r}"
    assert not (out / "result.json").exists()
    assert not out.exists() or not any(out.iterdir()), f"files written: {list(out.iterdir())}"


@pytest.mark.parametrize("case", ["start_in_obstacle", "malformed_yaml", "unknown_method"])
def test_bad_input_keeps_existing_result_json(tmp_path, capsys, case):
    content, extra, _ = next(b[1:] for b in BAD_INPUTS if b[0] == case)
    path = _write_problem(tmp_path, content)
    out = tmp_path / "out"
    out.mkdir()
    old = json.dumps({"problem": "previous", "success": True, "cost": 1.0}, indent=1)
    (out / "result.json").write_text(old)
    rc, _, err = _cli(["solve", path, "--out", out, *extra], capsys)
    assert rc == 2, err
    assert (out / "result.json").read_text() == old
    assert sorted(p.name for p in out.iterdir()) == ["result.json"]


def test_subprocess_bad_input_exit_2_no_traceback(tmp_path):
    """The installed command, not only main(): a real process exits 2 with one line."""
    path = _write_problem(tmp_path, _with(horizon=0))
    proc = subprocess.run(_chddp_command() + ["solve", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "horizon" in proc.stderr
    assert not (tmp_path / "out" / "result.json").exists()


# ------------------------------------------------------------------------------------------
# no solution: exit 1 with a one-line reason
# ------------------------------------------------------------------------------------------

def _enclosed_goal() -> dict:
    """box_easy with the goal (7, 6.5) inside a closed ring of four 0.2 m walls."""
    return _with(obstacles=[
        [[6.0, 5.5], [8.0, 5.5], [8.0, 5.7], [6.0, 5.7]],   # bottom
        [[6.0, 7.3], [8.0, 7.3], [8.0, 7.5], [6.0, 7.5]],   # top
        [[6.0, 5.5], [6.2, 5.5], [6.2, 7.5], [6.0, 7.5]],   # left
        [[7.8, 5.5], [8.0, 5.5], [8.0, 7.5], [7.8, 7.5]],   # right
    ])


def test_enclosed_goal_exit_1_one_line(tmp_path, capsys):
    path = _write_problem(tmp_path, _enclosed_goal())
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text('{"problem": "previous"}')
    rc, _, err = _cli(["solve", path, "--out", out, "--plot", "--animate"], capsys)
    assert rc == 1, f"exit {rc}, stderr {err!r}"
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and len(lines[0].strip()) > 10, f"stderr is not a one-line reason: {err!r}"
    # with --out the record of the failure is written (strict JSON: NaN becomes null)
    rec = _strict_json(out / "result.json")
    assert rec["problem"] == "box_easy"
    assert rec["success"] is False and rec["status"] != "solved"
    assert rec["reached_goal"] is False
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "temporary file left"


def test_out_is_a_file_is_bad_input(tmp_path, capsys):
    not_a_dir = tmp_path / "out"
    not_a_dir.write_text("keep me")
    try:
        rc, _, err = _cli(["solve", PROBLEMS / "dubins_parking.yaml", "--out", not_a_dir, "--quiet"],
                          capsys)
    except Exception as e:  # noqa: BLE001 - the command must not raise
        pytest.fail(f"main() raised {type(e).__name__}: {e}")
    assert rc == 2, f"exit {rc}, stderr {err!r}"
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not_a_dir.read_text() == "keep me"


# ------------------------------------------------------------------------------------------
# issue 10: exit codes 0/1/2/3, argument ranges, consistent output folders, one-line stderr
# ------------------------------------------------------------------------------------------

import os  # noqa: E402
import stat  # noqa: E402
import warnings  # noqa: E402

import chddp_opt  # noqa: E402
from chddp_opt import cli  # noqa: E402

MAZE = PROBLEMS / "integrator_maze.yaml"  # the fastest shipped problem


def _one_stderr_line(err: str) -> str:
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].strip(), f"stderr is not one line: {err!r}"
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("seed", ["-1", "2147483648", "1.5", "abc"])
def test_seed_out_of_range_is_bad_input(tmp_path, capsys, seed):
    rc, _, err = _cli(["solve", MAZE, "--seed", seed, "--out", tmp_path / "o"], capsys)
    assert rc == 2  # -1 and 2**31 gave tracebacks before
    assert "--seed" in _one_stderr_line(err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("limit", ["0", "-1", "nan", "inf", "soon"])
def test_time_limit_must_be_positive_and_finite(capsys, limit):
    rc, _, err = _cli(["solve", MAZE, f"--time-limit={limit}"], capsys)
    assert rc == 2 and "--time-limit" in _one_stderr_line(err)


@pytest.mark.parametrize("threads", ["0", "-2", "1.5", "many"])
def test_threads_must_be_a_positive_integer(capsys, threads):
    rc, _, err = _cli(["solve", MAZE, f"--threads={threads}"], capsys)
    assert rc == 2 and "--threads" in _one_stderr_line(err)


def test_threads_reach_the_solver(monkeypatch, capsys):
    def stop(problem):  # the options are what is checked: no need to solve
        raise KeyboardInterrupt

    calls = _spy_solve(monkeypatch, stop)
    rc, _, _ = _cli(["solve", MAZE, "--threads", "3", "--quiet"], capsys)
    assert rc == 130 and calls[0]["options"].workers == 3 and calls[0]["options"].threads == 3


def _spy_solve(monkeypatch, behaviour=None):
    """Replace chddp_opt.solve; record its arguments; behaviour(problem) raises or returns."""
    calls = []
    real = chddp_opt.solve

    def spy(problem, options=None, method="chddp", *, seed=None, time_limit=None):
        calls.append(dict(method=method, seed=seed, time_limit=time_limit, options=options))
        if behaviour is not None:
            return behaviour(problem)
        return real(problem, options, "chddp", seed=seed, time_limit=time_limit)

    monkeypatch.setattr(chddp_opt, "solve", spy)
    return calls


def test_seed_and_time_limit_reach_the_solver(monkeypatch, capsys):
    calls = _spy_solve(monkeypatch)
    rc, _, err = _cli(["solve", MAZE, "--seed", "2147483647", "--time-limit", "30", "--quiet"], capsys)
    assert rc == 0, err
    (call,) = calls
    assert call["seed"] == 2147483647 and call["time_limit"] == 30.0 and call["method"] == "chddp"
    assert call["options"].seed == 2147483647


@pytest.mark.parametrize("exc", [ImportError("No module named 'chddp_opt.baselines.miqp'"),
                                 NotImplementedError("miqp is being written")])
def test_method_not_available_is_bad_input(tmp_path, monkeypatch, capsys, exc):
    def raise_(_):
        raise exc
    _spy_solve(monkeypatch, raise_)
    rc, _, err = _cli(["solve", MAZE, "--method", "miqp", "--out", tmp_path / "o"], capsys)
    assert rc == 2
    assert "miqp is not available in this version" in _one_stderr_line(err)
    assert not (tmp_path / "o" / "result.json").exists()


def test_internal_error_exit_3_with_a_traceback_log(tmp_path, monkeypatch, capsys):
    def crash(_):
        raise ValueError("cannot convert float NaN to integer")  # the issue's gears crash, exit 1 before
    _spy_solve(monkeypatch, crash)
    monkeypatch.setenv("CHDDP_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "o"
    out.mkdir()
    (out / "result.json").write_text('{"problem": "previous"}')
    rc, _, err = _cli(["solve", MAZE, "--out", out, "--plot"], capsys)
    assert rc == 3, err  # not 1: a caller can tell a crash from an infeasible problem
    line = _one_stderr_line(err)
    assert line.startswith("chddp: internal error: ValueError: cannot convert float NaN to integer")
    log = Path(line.split("traceback in ")[1].split(";")[0])
    from chddp_opt.compiled import cache_dir
    assert log.is_file() and log.parent == cache_dir() / "logs" and str(log).startswith(str(tmp_path))
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "cannot convert float NaN" in text
    assert (out / "result.json").read_text() == '{"problem": "previous"}'
    assert sorted(p.name for p in out.iterdir()) == ["result.json"]


def test_internal_error_with_debug_prints_the_traceback(monkeypatch, capsys):
    def crash(_):
        raise RuntimeError("boom")
    _spy_solve(monkeypatch, crash)
    rc, _, err = _cli(["solve", MAZE, "--debug"], capsys)
    assert rc == 3
    assert "Traceback (most recent call last)" in err and "RuntimeError: boom" in err
    assert err.strip().splitlines()[-1] == "chddp: internal error (traceback above)"


def test_figure_target_that_is_a_folder_is_bad_input_before_solving(tmp_path, monkeypatch, capsys):
    """Before: exit 2 'cannot write ... Is a directory' after result.json said success true."""
    calls = _spy_solve(monkeypatch)
    out = tmp_path / "o"
    (out / "solution.png").mkdir(parents=True)
    rc, _, err = _cli(["solve", MAZE, "--out", out, "--plot", "--quiet"], capsys)
    assert rc == 2 and "solution.png" in _one_stderr_line(err)
    assert calls == []  # refused before solving
    assert not (out / "result.json").exists()


def test_figure_that_fails_at_the_end_leaves_no_contradicting_result(tmp_path, monkeypatch, capsys):
    # the folder changes while solving: the pre-check passed, the move onto a folder fails
    monkeypatch.setattr(cli, "_check_out", lambda out, args: None)
    monkeypatch.setattr(cli, "_animate", lambda problem, result, path: path.write_bytes(b"GIF89a"))  # fast
    out = tmp_path / "o"
    out.mkdir()
    (out / "result.json").write_text('{"problem": "previous", "success": false}')
    (out / "solution.gif").mkdir()
    rc, _, err = _cli(["solve", MAZE, "--out", out, "--plot", "--animate", "--quiet"], capsys)
    assert rc == 2 and "solution.gif" in _one_stderr_line(err)
    assert (out / "result.json").read_text() == '{"problem": "previous", "success": false}'
    assert sorted(p.name for p in out.iterdir()) == ["result.json", "solution.gif"]  # png removed again


@pytest.mark.parametrize("umask", [0o027])
def test_figures_have_the_permissions_of_result_json(tmp_path, capsys, umask):
    old = os.umask(umask)
    try:
        rc, _, err = _cli(["solve", MAZE, "--out", tmp_path / "o", "--plot", "--animate", "--quiet"], capsys)
    finally:
        os.umask(old)
    assert rc == 0, err
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in (tmp_path / "o").iterdir()}
    assert set(modes) == {"result.json", "solution.png", "solution.gif"}
    assert set(modes.values()) == {0o644 & ~umask}, modes  # figures were 0600 before


def test_stale_figures_are_removed_when_no_trajectory_exists(tmp_path, capsys):
    path = _write_problem(tmp_path, _enclosed_goal())
    out = tmp_path / "out"
    out.mkdir()
    (out / "solution.png").write_bytes(b"old figure of another run")
    rc, _, err = _cli(["solve", path, "--out", out, "--plot", "--quiet"], capsys)
    assert rc == 1
    rec = _strict_json(out / "result.json")
    if rec["trajectory"]["x"]:
        assert (out / "solution.png").read_bytes() != b"old figure of another run"
    else:
        assert not (out / "solution.png").exists()


def test_no_solution_reason_is_in_user_words(tmp_path, capsys):
    path = _write_problem(tmp_path, _enclosed_goal())
    rc, _, err = _cli(["solve", path, "--quiet"], capsys)
    assert rc == 1
    line = _one_stderr_line(err)
    assert line.startswith("chddp: no solution: ")
    for internal in ("restored", "restoration", "stage 1", "stage 2", "candidate", "seed", "_"):
        assert internal not in line.lower().replace("goal_tolerance", ""), line


def test_every_status_has_a_user_reason():
    from chddp_opt.result import SolveStatus
    for status in SolveStatus:
        if status is not SolveStatus.SOLVED:
            class R:  # the fields the reason reads
                goal_error = np.array([0.5, 0.2])
            R.status = status
            text = cli._no_solution_reason(R)
            assert len(text) > 15 and "_" not in text.replace("goal_tolerance", ""), (status, text)


def test_warnings_are_one_line_each(monkeypatch, capsys):
    def noisy(problem):
        warnings.warn("first line\n  second line\n  third line", RuntimeWarning)
        warnings.warn("chddp_opt: no C compiler found; using CasADi's virtual machine (slower)", UserWarning)
        for _ in range(5):
            warnings.warn("the same warning in a loop", DeprecationWarning)
        return chddp_opt.pipeline.solve(problem, chddp_opt.pipeline.SolveOptions())
    import chddp_opt.pipeline  # noqa: F401
    _spy_solve(monkeypatch, noisy)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        rc, _, err = _cli(["solve", MAZE, "--quiet"], capsys)
    assert rc == 0
    lines = err.strip().splitlines()
    assert all(line.startswith("chddp: warning: ") for line in lines), lines
    assert "chddp: warning: RuntimeWarning: first line second line third line" in lines
    assert sum("same warning in a loop" in line for line in lines) == 1
    assert "chddp: warning: no C compiler found; using CasADi's virtual machine (slower)" in lines


def test_closed_stdout_is_quiet(monkeypatch, capsys):
    class Closed:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            raise ValueError("no descriptor")
    monkeypatch.setattr(sys, "stdout", Closed())
    rc = main(["solve", str(MAZE)])
    assert rc == 0
    assert "Traceback" not in capsys.readouterr().err


def test_subprocess_stderr_lines_are_chddp_messages(subprocess_run):
    proc, _ = subprocess_run
    for line in proc.stderr.strip().splitlines():
        assert line.startswith("chddp: "), f"stderr line not from chddp: {line!r}"


def test_bench_pipeline_takes_problems_after_options(monkeypatch, capsys):
    from chddp_opt import bench
    seen = {}

    def fake_pipeline(problems, runs):
        seen.update(problems=problems, runs=runs)
        return [dict(problem="integrator_maze", median_total_s=0.1, regions_s=0.0, seed_s=0.0, stage1_s=0.05,
                     stage2_s=0.05, success=True)]
    monkeypatch.setattr(bench, "pipeline", fake_pipeline)
    rc, out, err = _cli(["bench", "pipeline", "--runs", "1", "--json", MAZE], capsys)
    assert rc == 0, err
    assert seen == {"problems": [str(MAZE)], "runs": 1}  # before: "unrecognized arguments"
    assert json.loads(out)[0]["success"] is True


def test_bench_of_a_missing_problem_file_is_bad_input(tmp_path, capsys):
    for which in ("pipeline", "quality"):  # before: "internal error", exit 3
        rc, out, err = _cli(["bench", which, "--runs", "1", tmp_path / "nope.yaml"] if which == "pipeline"
                            else ["bench", which, tmp_path / "nope.yaml"], capsys)
        line = _one_stderr_line(err)
        assert rc == 2 and out == "" and "nope.yaml: cannot read" in line and "internal" not in line, (which, err)


def test_unknown_argument_is_one_line_exit_2(capsys):
    rc, _, err = _cli(["solve", MAZE, "--colour", "red"], capsys)
    assert rc == 2 and "--colour" in _one_stderr_line(err)


def test_staging_folders_of_killed_runs_are_swept(tmp_path, capsys):
    out = tmp_path / "o"
    dead, live = out / ".chddp-tmp-dead", out / ".chddp-tmp-live"
    for d in (dead, live):
        d.mkdir(parents=True)
        (d / ".solution.gif.x").write_bytes(b"")
    past = __import__("time").time() - 2 * cli.STALE_STAGING_SECONDS
    os.utime(dead, (past, past))
    rc, _, err = _cli(["solve", MAZE, "--out", out, "--quiet"], capsys)
    assert rc == 0, err
    assert not dead.exists() and live.exists()  # a concurrent run may still be writing there
    assert (out / "result.json").is_file()


def test_issue_inputs_exit_2_in_process(tmp_path, capsys):
    """Every input of issue 10 that crashed, overflowed or ran without bound: exit 2, one line."""
    from test_reliability import BAD_FILES
    for name, text, mention in BAD_FILES:
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        rc, _, err = _cli(["solve", path, "--out", tmp_path / "out", "--quiet"], capsys)
        assert rc == 2, (name, err)
        assert mention.format(path=path) in _one_stderr_line(err), (name, err)
    assert not (tmp_path / "out").exists()
    rc, _, err = _cli(["solve", tmp_path], capsys)  # a folder as the problem path
    assert rc == 2 and "not a regular file" in _one_stderr_line(err)


def test_drake_is_quieted_without_importing_it():
    """The CLI keeps only Drake's errors through the Python logger Drake's C++ log goes to, so
    that a solve whose regions are cached does not import pydrake for it; it holds after pydrake
    is imported (which resets that logger's level)."""
    code = ("import sys, logging; from chddp_opt import cli; cli._quiet_native_logs(); "
            "print('pydrake' in sys.modules); import pydrake.common; "
            "log = logging.getLogger('drake'); log.warning('W-dropped'); log.error('E-kept')")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["False"]
    assert "E-kept" in run.stderr and "W-dropped" not in run.stderr


def test_bench_command_times_the_solve_command(tmp_path, capsys):
    """`chddp bench command`: the wall time of `chddp solve` in fresh processes (each run solved:
    a failing one is an error), minimum <= median; a missing or failing problem, or two
    problems, exit 2 in one line."""
    parking = Path(__file__).resolve().parents[1] / "problems" / "dubins_parking.yaml"
    assert main(["bench", "command", "--runs", "2", "--json", str(parking)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["runs"] == 2 and len(out["seconds"]) == 2 and out["problem"] == str(parking)
    assert 0 < out["min_s"] <= out["median_s"] <= max(out["seconds"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("system: nope\n")
    for argv, says in ((["nope.yaml"], "no such problem file"), ([str(bad)], "ended with exit 2"),
                       ([str(parking), str(parking)], "one problem at most")):
        rc, _, err = _cli(["bench", "command", "--runs", "1", *argv], capsys)
        assert rc == 2 and says in _one_stderr_line(err), (argv, err)


def test_bench_timeline_prints_the_jobs_of_a_solve(tmp_path, capsys):
    """`chddp bench timeline`: each job of a warm solve (thread, interval, CPU) and a summary
    line; a missing or bad problem, or two problems, exit 2 in one line."""
    parking = Path(__file__).resolve().parents[1] / "problems" / "dubins_parking.yaml"
    rc, out, _ = _cli(["bench", "timeline", str(parking)], capsys)
    lines = out.strip().splitlines()
    assert rc == 0 and lines[-1].startswith("dubins_parking: wall ") and "chddp-worker-0" in out
    assert any("stage1_portfolio" in line for line in lines[:-1])
    bad = tmp_path / "bad.yaml"
    bad.write_text("system: nope\n")
    for argv, says in ((["nope.yaml"], "no such problem file"), ([str(bad)], "bad.yaml"),
                       ([str(parking), str(parking)], "one problem at most")):
        rc, _, err = _cli(["bench", "timeline", *argv], capsys)
        assert rc == 2 and says in _one_stderr_line(err), (argv, err)


def test_a_solve_parses_without_the_batch_modules():
    """The parser of `chddp solve` (and bench, simulate) is made without importing compare,
    sweep and studies, whose parsers only those commands need; `chddp --help` lists them all."""
    code = ("import sys; from chddp_opt import cli; cli._parser('solve').parse_args(['solve', 'x.yaml']); "
            "print(sorted(m for m in ('chddp_opt.compare', 'chddp_opt.sweep', 'chddp_opt.studies') "
            "if m in sys.modules)); cli._parser(None); print('chddp_opt.sweep' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.split("\n")[:2] == ["[]", "True"]
    helped = subprocess.run([sys.executable, "-m", "chddp_opt.cli", "--help"], capture_output=True, text=True)
    assert helped.returncode == 0 and all(c in helped.stdout for c in ("compare", "sweep", "reproduce"))


@pytest.mark.parametrize("argv, code", [(["--help"], 0), (["bogus"], 2), (["solve", "missing.yaml"], 2)])
def test_the_command_exits_with_mains_status_and_runs_exit_handlers(argv, code):
    """``chddp`` (``cli.run``) skips the interpreter's teardown, not the exit handlers: the status
    is main's (argparse's for --help and usage errors), the buffered output arrives, and a
    handler registered during the run still runs."""
    script = ("import atexit, sys; from chddp_opt import cli; "
              "atexit.register(lambda: print('handler ran')); "
              f"sys.argv = ['chddp'] + {argv!r}; print('x' * 100000, end=''); cli.run()")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == code
    assert run.stdout.startswith("x" * 100000) and run.stdout.rstrip().endswith("handler ran")


def test_bench_scaling_prints_rows_and_exponents(capsys):
    """`chddp bench scaling`: one row per size with the pipeline's parts (minimum <= median),
    the fitted exponents; sizes that do not fit, or are not increasing, exit 2 in one line."""
    assert main(["bench", "scaling", "--obstacles", "2,4", "--horizons", "", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert "horizon" not in out and [r["obstacles"] for r in out["obstacles"]] == [2, 4]
    for r in out["obstacles"]:
        assert r["success"] and 0 < r["total_min_s"] <= r["total_median_s"]
        assert r["seed_min_s"] + r["regions_min_s"] + r["stage1_min_s"] <= r["total_min_s"] + 1e-9
    assert set(out["exponents"]["obstacles"]) == {"seed", "regions", "stage1", "stage2", "total"}
    for argv in (["--obstacles", "4,2"], ["--obstacles", "500", "--horizons", ""], ["--runs", "0"]):
        rc, _, err = _cli(["bench", "scaling", *argv], capsys)
        assert rc == 2 and _one_stderr_line(err).startswith("chddp: ")
