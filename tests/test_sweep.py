"""``chddp sweep`` (chddp_opt.sweep): the table of a local-process run equals a Dask LocalCluster
run of the same jobs; a worker killed mid-job loses no finished row and its job is retried; a
killed sweep keeps its finished rows and a re-run skips them; hard timeouts are recorded and the
sweep goes on; bad sweep files exit 2 with one line naming the field."""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import yaml

from chddp_opt import sweep as sw

ROOT = Path(__file__).resolve().parent.parent

SMALL = dict(name="sweep_small", system="hybrid_integrator", workspace=[[0, 0], [4, 4]], start=[0.5, 0.5],
             goal=[3.5, 3.5], horizon=60, obstacles=[[[1.5, 1.5], [2.5, 1.5], [2.5, 2.5], [1.5, 2.5]]])


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    (d / "small.yaml").write_text(yaml.safe_dump(SMALL))
    return d


def _write(folder: Path, name: str, body: dict) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(body))
    return path


GRID = dict(name="grid", problems=["small.yaml"], methods=["chddp", "kdrrt"], seeds=[0],
            parameters={"mode_switch_cost": [0.0, 4.0], "system_params.max_speed": [1.0, 1.5]})


def _nan_safe(rows: list[dict]) -> list[dict]:
    """Rows with NaN replaced by a marker, so that equal rows compare equal (NaN != NaN)."""
    return [{k: "NaN" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()} for r in rows]


def _inputs_and_outcomes(rows: list[dict]) -> list[dict]:
    """Rows without the columns that depend on the machine or the backend, sorted by key."""
    return sorted(({k: v for k, v in r.items() if k not in sw.RUN_COLUMNS} for r in _nan_safe(rows)),
                  key=lambda r: r["key"])


@pytest.fixture(scope="module")
def local_run(folder):
    path = _write(folder, "grid", GRID)
    report = sw.run_sweep(path, folder / "local.parquet", workers=2, progress=False)
    return path, report


def test_local_run_fills_the_grid(local_run, folder):
    path, report = local_run
    assert (report.total, report.ran, report.skipped, report.failed) == (8, 8, 0, 0)
    rows = sw.read_table(folder / "local.parquet")
    assert [r["key"] for r in rows] == [r["key"] for r in report.rows] and len({r["key"] for r in rows}) == 8
    combos = {(r["method"], r["seed"], r["param.mode_switch_cost"], r["param.system_params.max_speed"]) for r in rows}
    assert len(combos) == 8
    assert all(r["status"] == "solved" and r["success"] and r["error"] == "" for r in rows)
    # the parameters reached the jobs: a faster integrator needs less control effort for the same path
    by = {(r["method"], r["seed"], r["param.mode_switch_cost"], r["param.system_params.max_speed"]): r for r in rows}
    assert by[("chddp", 0, 0.0, 1.5)]["cost"] < by[("chddp", 0, 0.0, 1.0)]["cost"]
    for r in rows:  # the switching term is the problem's cost per switch times the switches
        assert r["switching"] == pytest.approx(r["param.mode_switch_cost"] * r["mode_switches"])
    # compiled code: loaded once per worker (warm-up), never by a job
    assert {r["models_loaded"] for r in rows} == {0}
    assert len({r["worker"] for r in rows}) == 2


def test_rerun_skips_finished_jobs(local_run, folder):
    path, _ = local_run
    before = sw.read_table(folder / "local.parquet")
    again = sw.run_sweep(path, folder / "local.parquet", workers=2, progress=False)
    assert (again.ran, again.skipped) == (0, 8)
    assert _nan_safe(sw.read_table(folder / "local.parquet")) == _nan_safe(before)
    # a grown grid runs only its new points
    grown = dict(GRID, parameters=dict(GRID["parameters"], mode_switch_cost=[0.0, 4.0, 8.0]), methods=["kdrrt"])
    more = sw.run_sweep(_write(folder, "grown", grown), folder / "local.parquet", workers=1, progress=False)
    assert (more.total, more.ran, more.skipped) == (6, 2, 4)
    after = sw.read_table(folder / "local.parquet")
    assert len(after) == 10
    by_key = lambda rows: sorted(_nan_safe(rows), key=lambda r: r["key"])  # noqa: E731
    assert by_key([r for r in after if r["key"] in {b["key"] for b in before}]) == by_key(before)


def test_dask_local_cluster_gives_the_same_table(local_run, folder):
    distributed = pytest.importorskip("distributed")
    path, report = local_run
    out = folder / "dask.parquet"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        pids = client.run(os.getpid)
        killed = []

        def kill_one(row):  # kill a worker mid-sweep: the scheduler reruns its tasks elsewhere
            if not killed and len(sw.read_table(out)) >= 2:
                pid = pids[next(a for a in pids)]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        dask_report = sw.run_sweep(path, out, scheduler=client, progress=False, on_row=kill_one)
    assert killed
    assert dask_report.backend == "dask" and dask_report.ran == 8
    rows = sw.read_table(out)
    assert len(rows) == 8 and len({r["key"] for r in rows}) == 8
    keys = {r["key"] for r in report.rows}  # the local table has grown since (test_rerun_skips_finished_jobs)
    local = [r for r in sw.read_table(folder / "local.parquet") if r["key"] in keys]
    assert _inputs_and_outcomes(rows) == _inputs_and_outcomes(local)


def test_killed_worker_job_is_retried_and_no_row_is_lost(folder):
    body = dict(name="kill", problems=["small.yaml"], methods=["chddp"], seeds=6)
    path = _write(folder, "kill", body)
    out = folder / "kill.parquet"
    workers: list[int] = []
    seen: list[list[dict]] = []
    killed: list[int] = []

    def on_row(row):
        seen.append(sw.read_table(out))  # the table after each row: it only ever grows
        pid = int(row["worker"].rsplit(":", 1)[1])
        if not killed and len(seen) == 2:
            # the worker that sent this row gets its next job as soon as on_row returns and is
            # killed 0.1 s into it (a CHDDP solve here takes 0.5-1 s, its stage 1 alone more than
            # 0.1 s; a KDRRT job can end within 0.1 s, and killing a worker seen busy raced the
            # end of its job)
            threading.Timer(0.1, os.kill, (pid, signal.SIGKILL)).start()
            killed.append(pid)

    report = sw.run_sweep(path, out, workers=2, progress=False, on_row=on_row, on_worker=workers.append)
    assert killed
    rows = sw.read_table(out)
    assert len(rows) == 6 and len({r["key"] for r in rows}) == 6 and all(r["success"] for r in rows)
    assert [r["attempts"] for r in rows].count(2) == 1  # the killed job ran again, once
    assert report.ran == 6
    for a, b in zip(seen, seen[1:]):  # no finished row was ever lost or changed
        keys = {x["key"] for x in a}
        assert sorted(_nan_safe([r for r in b if r["key"] in keys]), key=lambda r: r["key"]) == \
            sorted(_nan_safe(a), key=lambda r: r["key"])
    assert len(workers) == 3  # the killed worker was replaced


@pytest.mark.slow
def test_killed_worker_without_retries_is_recorded(folder):
    path = _write(folder, "noretry", dict(name="noretry", problems=["small.yaml"], methods=["chddp"], seeds=6,
                                          retries=0))
    out = folder / "noretry.parquet"
    workers: list[int] = []
    killed: list[int] = []

    def on_row(row):
        pid = int(row["worker"].rsplit(":", 1)[1]) if row["worker"] else -1
        if not killed and pid > 0:  # killed 0.1 s into its next job (as above)
            threading.Timer(0.1, os.kill, (pid, signal.SIGKILL)).start()
            killed.append(pid)

    report = sw.run_sweep(path, out, workers=2, progress=False, on_row=on_row, on_worker=workers.append)
    assert killed
    rows = sw.read_table(out)
    assert len(rows) == 6 and report.ran == 6
    lost = [r for r in rows if r["status"] == "error"]
    assert len(lost) == 1 and "worker process died" in lost[0]["error"] and not lost[0]["success"]
    assert sum(r["success"] for r in rows) == 5
    # --retry-errors runs it again
    again = sw.run_sweep(path, out, workers=1, progress=False, retry_errors=True)
    assert again.ran == 1 and all(r["success"] for r in sw.read_table(out))


def test_timeout_is_recorded_and_the_sweep_goes_on(folder):
    # the goal is walled in: KDRRT with an endless budget searches until it is stopped
    walls = [[[2.4, 2.4], [3.6, 2.4], [3.6, 2.6], [2.4, 2.6]], [[2.4, 3.4], [3.6, 3.4], [3.6, 3.6], [2.4, 3.6]],
             [[2.4, 2.6], [2.6, 2.6], [2.6, 3.4], [2.4, 3.4]], [[3.4, 2.6], [3.6, 2.6], [3.6, 3.4], [3.4, 3.4]]]
    (folder / "walled.yaml").write_text(yaml.safe_dump(dict(SMALL, name="walled", goal=[3.0, 3.0], obstacles=walls)))
    path = _write(folder, "timeout", dict(name="timeout", problems=["walled.yaml", "small.yaml"], methods=["kdrrt"],
                                          timeout=5, parameters={"kdrrt.max_iterations": [10 ** 9],
                                                                  "kdrrt.time_limit": [1e6]}))
    out = folder / "timeout.csv"
    report = sw.run_sweep(path, out, workers=2, progress=False)
    rows = {r["problem"]: r for r in sw.read_table(out)}
    assert rows["walled"]["status"] == "timeout" and not rows["walled"]["success"]
    assert "timeout of 5 s" in rows["walled"]["error"] and math.isnan(rows["walled"]["cost"])
    assert rows["sweep_small"]["status"] == "solved"
    assert report.failed == 1
    # a re-run skips both (a timeout is a result) unless asked to retry errors
    assert sw.run_sweep(path, out, workers=2, progress=False).ran == 0


def test_killed_sweep_keeps_its_rows_and_rerun_skips_them(folder):
    path = _write(folder, "killsweep", dict(name="killsweep", problems=["small.yaml"], methods=["kdrrt"], seeds=30))
    out = folder / "killsweep.parquet"
    script = textwrap.dedent(f"""
        from chddp_opt.sweep import run_sweep
        run_sweep({str(path)!r}, {str(out)!r}, workers=1, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if out.exists() and len(sw.read_table(out)) >= 3:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    kept = sw.read_table(out)  # a readable table: the kill never leaves half a file
    assert 3 <= len(kept) < 30 and all(r["success"] for r in kept)
    rerun = sw.run_sweep(path, out, workers=1, progress=False)
    assert rerun.skipped == len(kept) and rerun.ran == 30 - len(kept)
    final = {r["key"]: r for r in _nan_safe(sw.read_table(out))}
    assert len(final) == 30 and all(final[r["key"]] == r for r in _nan_safe(kept))


@pytest.mark.parametrize("csv", [False, True], ids=["parquet", "csv"])
def test_a_table_read_while_a_sweep_rewrites_it_is_one_whole_version(folder, csv):
    # a reader that looked the file up twice (size, then contents) read the footer of one version
    # at the offset of another while the sweep renamed a new table over it
    out = folder / ("race.csv" if csv else "race.parquet")
    rows = lambda n: [dict(key=f"k{i}", sweep="race", problem="p", path="p.yaml", method="chddp", seed=i,
                           success=True, cost=float(i)) for i in range(n)]
    sw.write_table(out, rows(1), {}, csv)
    stop, seen, errors = threading.Event(), set(), []

    def rewrite():
        n = 1
        while not stop.is_set():
            n += 5
            sw.write_table(out, rows(n), {}, csv)

    writer = threading.Thread(target=rewrite)
    writer.start()
    try:
        reads, deadline = 0, time.time() + 60
        while reads < 150 or (len(seen) < 2 and time.time() < deadline):  # until it saw a rewrite
            reads += 1
            try:
                got = sw.read_table(out, csv)
            except sw.SweepError as e:
                errors.append(str(e))
                continue
            assert [r["key"] for r in got] == [f"k{i}" for i in range(len(got))]
            seen.add(len(got))
    finally:
        stop.set()
        writer.join()
    assert not errors and len(seen) > 1  # it did read while the table changed


# ------------------------------------------------------------------------------- bad input

def _cli(argv: list[str], capsys) -> tuple[int, str]:
    parser = argparse.ArgumentParser(prog="chddp")
    sw.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sweep", *argv, "--no-progress"])
    code = args.func(args)
    return code, capsys.readouterr().err


BAD = {
    "unknown key": (dict(GRID, colour="red"), "colour: unknown key"),
    "no problems": (dict(GRID, problems=[]), "problems: expected a non-empty list"),
    "missing problem": (dict(GRID, problems=["nope.yaml"]), "problems[0] (nope.yaml): cannot read"),
    "bad method": (dict(GRID, methods=["chddp", "rrt*"]), "methods[1]: unknown method 'rrt*'"),
    "bad seeds": (dict(GRID, seeds=0), "seeds: expected a count >= 1"),
    "bad time limit": (dict(GRID, time_limit=-3), "time_limit: expected a number > 0"),
    "unknown option": (dict(GRID, parameters={"stage2.barrier_mn": [1e-6]}),
                       "parameters.stage2.barrier_mn: unknown option 'barrier_mn' of Stage2Options"),
    "bad option value": (dict(GRID, parameters={"stage2.barrier_min": [1e-6, -1.0]}),
                         "parameters.stage2.barrier_min: -1.0 rejected"),
    "wrong option type": (dict(GRID, parameters={"homotopy_classes": [2.5]}),
                          "parameters.homotopy_classes: expected an integer"),
    "reserved option": (dict(GRID, parameters={"seed": [1, 2]}), "parameters.seed: not a sweep parameter"),
    "unknown system parameter": (dict(GRID, parameters={"system_params.wheels": [3]}),
                                 "parameters.system_params.wheels: unknown parameter 'wheels'"),
    "bad problem value": (dict(GRID, parameters={"mode_switch_cost": [-1.0]}),
                          "mode_switch_cost"),
    "bad kdrrt option": (dict(GRID, parameters={"kdrrt.goal_bias": ["high"]}),
                         "parameters.kdrrt.goal_bias: expected a number"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_sweep_file_exits_2_with_one_line(case, folder, capsys, tmp_path):
    body, expected = BAD[case]
    path = _write(folder, "bad", body)
    code, err = _cli([str(path), "--out", str(tmp_path / "t.parquet")], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chddp: ") and expected in lines[0], err
    assert not (tmp_path / "t.parquet").exists()


def test_bad_yaml_and_missing_file_exit_2(folder, capsys, tmp_path):
    (folder / "broken.yaml").write_text("problems: [a.yaml\nmethods: chddp\n")
    code, err = _cli([str(folder / "broken.yaml")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not valid YAML" in err
    code, err = _cli([str(folder / "absent.yaml")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "cannot read" in err
    code, err = _cli([str(_write(folder, "ok", GRID)), "--workers", "0"], capsys)
    assert code == 2 and err.strip() == "chddp: --workers: must be >= 1, got 0"


def test_example_sweep_file_is_valid():
    s = sw.load_sweep(ROOT / "studies" / "motion_cone.yaml")
    names = [n for n, _ in s.parameters]
    assert "system_params.motion_cone_deg" in names
    jobs = s.jobs()
    assert len(jobs) == len(s.problems) * len(s.grid()) * len(s.methods) * len(s.seeds)
    cones = {j.problem["system_params"]["motion_cone_deg"] for j in jobs}
    assert cones == set(dict(s.parameters)["system_params.motion_cone_deg"])


def test_cli_runs_a_sweep_into_csv(folder, capsys, tmp_path):
    path = _write(folder, "cli", dict(name="cli", problems=["small.yaml"], methods=["kdrrt"], seeds=[3]))
    out = tmp_path / "cli.csv"
    parser = argparse.ArgumentParser(prog="chddp")
    sw.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "1 jobs, 1 run (0 failed), 0 skipped" in printed and "kdrrt" in printed
    rows = sw.read_table(out)
    assert len(rows) == 1 and rows[0]["success"] and rows[0]["seed"] == 3
    assert out.read_text().splitlines()[0].startswith('"key","sweep","problem"')
    code, err = _cli([str(path), "--out", str(out), "--csv"], capsys)  # the re-run skips the job
    assert code == 0 and err == "" and _nan_safe(sw.read_table(out)) == _nan_safe(rows)


def test_a_warm_worker_loads_what_the_jobs_call(monkeypatch):
    """A worker's warm-up loads the models the jobs call natively (stage 1's, the fixed-mode one,
    stage 2's per-mode family) and leaves stage 2's all-modes model, which only CasADi's fallback
    evaluates, unbuilt."""
    from chddp_opt import sweep
    from chddp_opt.pipeline import SolveOptions
    from chddp_opt.stage2 import stage2_model
    from chddp_opt.systems import make_system

    monkeypatch.setitem(sweep._WORKER, "warm", None)
    record = sweep.warm_worker([("dubins_gears", {}, 0.1)])
    assert record["errors"] == [] and record["variants"] == 1
    system, options = make_system("dubins_gears", {}, 0.1), SolveOptions()
    faces = options.stage2.face_buckets[0]
    assert stage2_model(system, options.weights, faces, 0).library.compiled
    assert stage2_model(system, options.weights, faces).library._sources is None
