"""Issue 10 as a real user sees it: the installed ``chddp`` command in a subprocess.

Signals (SIGTERM like SIGINT: clean-up, exit 143 / 130), broken pipes, bad input that used to
crash or hang, internal errors that used to exit 1, and a damaged compiled cache that heals.
Each test drives a real process, because a signal, a bus error or an interpreter-exit flush
cannot be observed in-process.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
MAZE = PROBLEMS / "integrator_maze.yaml"


def _chddp() -> list[str]:
    exe = Path(sys.executable).parent / "chddp"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "chddp_opt.cli"]


def _env(**extra: str) -> dict:
    env = {**os.environ, **extra}
    env.pop("CHDDP_NO_COMPILE", None)
    return env


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended ({proc.returncode}) before {path.name} appeared: {err}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail(f"{path.name} did not appear")
        time.sleep(0.05)


_FOREIGN = re.compile(r"^chddp: warning: \w+Warning: ")


def _stderr_lines(err: str) -> list[str]:
    """stderr lines, each a chddp message; warnings of other libraries (one line each, with their
    category) are dropped: modules under work elsewhere may warn."""
    lines = err.strip().splitlines()
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert all(line.startswith("chddp: ") for line in lines), lines
    return [line for line in lines if not _FOREIGN.match(line)]


# --------------------------------------------------------------------------------------------
# signals
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_during_compilation_leaves_no_build_folders(tmp_path, sig, code):
    """Before: SIGTERM during compilation left tmp*/ folders in the cache."""
    marker = tmp_path / "compiling"
    cc = tmp_path / "slow_cc"
    cc.write_text(f"#!/bin/sh\ntouch {marker}\nexec sleep 120\n")
    cc.chmod(0o755)
    cache = tmp_path / "cache"
    # SIGINT at its default: a test run started in the background (`cmd &` in a script) has it
    # ignored, and a child inherits that
    proc = subprocess.Popen(_chddp() + ["solve", str(MAZE), "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                            env=_env(CHDDP_CACHE=str(cache), CC=str(cc)),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_for(marker, proc)
    assert list(cache.rglob("tmp*")), "the build folder should exist while compiling"
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert _stderr_lines(err)[-1] in ("chddp: terminated", "chddp: interrupted")
    assert list(cache.rglob("tmp*")) == [], "build folder left behind"


_SLOW_GIF = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import chddp_opt.plotting as plotting
    from chddp_opt.cli import main
    marker = Path(sys.argv[1])
    real = plotting.animate_solution
    def slow(path, *a, **k):
        # the GIF's file exists (empty, as when the writer has just opened it) when the signal comes
        Path(path).write_bytes(b"")
        marker.touch()
        time.sleep(120)
    plotting.animate_solution = slow
    sys.exit(main(sys.argv[2:]))
""")


def test_sigterm_during_animation_leaves_no_partial_files(tmp_path):
    """Before: SIGTERM during --animate left an empty hidden GIF."""
    marker, out = tmp_path / "animating", tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_GIF, str(marker), "solve", str(MAZE), "--out", str(out),
                             "--plot", "--animate", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT), env=_env())
    _wait_for(marker, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    lines = _stderr_lines(err)  # (warnings of work in progress elsewhere may precede it)
    assert lines[-1] == "chddp: terminated" and all(line.startswith("chddp: ") for line in lines)
    assert list(out.iterdir()) == [], f"left: {[p.name for p in out.iterdir()]}"  # no hidden GIF, no result


# --------------------------------------------------------------------------------------------
# pipes and streams
# --------------------------------------------------------------------------------------------

def test_head_one_is_quiet_and_the_result_is_still_written(tmp_path):
    """Before: ``chddp solve ... | head -1`` gave a BrokenPipeError traceback. (A stdout closed
    before anything is printed: tests/test_cli.py::test_closed_stdout_is_quiet.)"""
    out = tmp_path / "out"
    cmd = " ".join(f"'{c}'" for c in _chddp()) + f" solve '{MAZE}' --out '{out}' | head -1"
    proc = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=300,
                          cwd=str(ROOT), env=_env())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("\n") == 1 and "integrator_maze" in proc.stdout
    assert _stderr_lines(proc.stderr) == []  # no BrokenPipeError, no "Exception ignored"
    assert json.loads((out / "result.json").read_text())["success"] is True


# --------------------------------------------------------------------------------------------
# bad input that crashed or hung, through the real command
# --------------------------------------------------------------------------------------------

BOMB = "\n".join(["l0: &l0 [" + ", ".join(['"lol"'] * 10) + "]"]
                 + [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, 9)]) + "\n"


def _problem_text(**changes) -> str:
    d = yaml.safe_load((PROBLEMS / "box_easy.yaml").read_text())
    d.update(changes)
    return yaml.safe_dump(d, sort_keys=False)


BAD_FILES = [
    ("alias_bomb", BOMB + _problem_text(), "{path}"),
    ("nested_500", _problem_text() + "extra: " + "[" * 500 + "]" * 500 + "\n", "{path}"),
    ("dt_1e308", _problem_text(dt=1e308), "dt"),
    ("horizon_400_digits", _problem_text().replace("horizon: ", "horizon: " + "9" * 400 + "  # ", 1), "horizon"),
    ("width_1e308", _problem_text(system_params={"width": 1e308}), "system_params.width"),
    ("workspace_1e308", _problem_text(workspace=[[-1e308, -1e308], [1e308, 1e308]]), "workspace"),
    ("gears_nan_string", yaml.safe_dump({"system": "dubins_gears", "system_params": {"gears": [1.0, "nan", -0.5]},
                                         "workspace": [[0, 0], [10, 10]], "start": [1, 1, 0],
                                         "goal": [9, 9, 0]}), "system_params.gears[1]"),
    ("horizon_100000", _problem_text(horizon=100000), "horizon"),
    ("modes_100000", yaml.safe_dump({"system": "hybrid_integrator", "system_params": {"modes": 100000},
                                     "workspace": [[0, 0], [10, 10]], "start": [1, 1], "goal": [9, 9]}),
     "system_params.modes"),
    ("gears_200", yaml.safe_dump({"system": "dubins_gears", "system_params": {"gears": [1.0] * 200},
                                  "workspace": [[0, 0], [10, 10]], "start": [1, 1, 0], "goal": [9, 9, 0]}),
     "system_params.gears"),
    ("obstacle_1000_vertices", _problem_text(obstacles=[[[5 + 0.5 * __import__("math").cos(k / 159.2),
                                                           5 + 0.5 * __import__("math").sin(k / 159.2)]
                                                          for k in range(1000)]]), "obstacles[0]"),
    ("workspace_smaller_than_footprint", _problem_text(workspace=[[0, 0], [0.3, 0.3]], start=[0.1, 0.1, 0],
                                                       goal=[0.2, 0.2, 0], obstacles=[]), "start"),
]


#: through a real process (each costs an interpreter start); every case runs in-process too
#: (tests/test_cli.py::test_issue_inputs_exit_2_in_process)
SUBPROCESS_CASES = ("alias_bomb", "nested_500", "gears_nan_string")


@pytest.mark.parametrize("text, mention", [b[1:] for b in BAD_FILES if b[0] in SUBPROCESS_CASES],
                         ids=[b[0] for b in BAD_FILES if b[0] in SUBPROCESS_CASES])
def test_bad_files_exit_2_with_one_line(tmp_path, text, mention):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    proc = subprocess.run(_chddp() + ["solve", str(path), "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=str(ROOT), env=_env())
    assert proc.returncode == 2, proc.stderr
    (line,) = _stderr_lines(proc.stderr)
    assert line.startswith("chddp: ") and mention.format(path=path) in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("path", ["/dev/zero", "FIFO"])
def test_problem_path_not_a_regular_file(tmp_path, path):
    if path == "FOLDER":
        path = str(tmp_path)
    elif path == "FIFO":
        path = str(tmp_path / "fifo")
        os.mkfifo(path)
    elif not os.path.exists(path):
        pytest.skip("no /dev/zero")
    proc = subprocess.run(_chddp() + ["solve", path], capture_output=True, text=True, timeout=60, env=_env())
    assert proc.returncode == 2
    (line,) = _stderr_lines(proc.stderr)
    assert "not a regular file" in line


@pytest.mark.parametrize("seed", ["2147483648"])
def test_seed_out_of_range(seed):
    proc = subprocess.run(_chddp() + ["solve", str(MAZE), "--seed", seed], capture_output=True, text=True,
                          timeout=60, env=_env())
    assert proc.returncode == 2
    (line,) = _stderr_lines(proc.stderr)
    assert "--seed" in line


# --------------------------------------------------------------------------------------------
# internal errors are exit 3, not exit 1; a damaged cache heals through the command
# --------------------------------------------------------------------------------------------

NARROW = {"system": "box_pushing", "workspace": [[0, 0], [0.7, 10]], "start": [0.35, 1.0, 0.0],
          "goal": [0.35, 9.0, 0.0], "horizon": 60}


def test_internal_error_exits_3_with_one_line_and_a_log(tmp_path):
    """A crash inside the solver (injected: the pipeline raises) in a real process: exit 3, one
    line, the traceback in a log. Before: exit 1, the no-solution code, with a traceback."""
    script = ("import sys, chddp_opt.pipeline as p\n"
              "def crash(*a, **k):\n    raise RuntimeError('injected failure')\n"
              "p.solve = crash\n"
              "from chddp_opt.cli import main\n"
              f"sys.exit(main(['solve', {str(MAZE)!r}, '--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=str(ROOT), env=_env(CHDDP_CACHE=str(tmp_path / "cache")))
    assert proc.returncode == 3, proc.stderr
    (line,) = _stderr_lines(proc.stderr)
    assert line.startswith("chddp: internal error: RuntimeError: injected failure")
    log = Path(line.split("traceback in ")[1].split(";")[0])
    assert "Traceback (most recent call last)" in log.read_text()


def test_narrow_workspace_is_a_clean_no_solution(tmp_path):
    """The workspace holds the box but not the inflated footprint the seed planners use: before,
    OMPL got empty bounds and raised; now no seed path is found, a clear status."""
    import chddp_opt
    from chddp_opt.problem import parse_problem
    from chddp_opt.result import SolveStatus
    result = chddp_opt.solve(parse_problem(NARROW))
    assert result.status is SolveStatus.NO_PATH and not result.success and result.reason


def test_truncated_library_heals_through_the_command(tmp_path):
    """Before: a bus error (exit 135, no message) on every run after a library was truncated."""
    from chddp_opt.compiled import cache_dir
    cache = tmp_path / "cache"
    if cache_dir().is_dir():  # a copy of this machine's cache saves compiling it all again
        shutil.copytree(cache_dir(), cache / cache_dir().name, ignore=shutil.ignore_patterns("tmp*", "iris", "logs"))
    first = subprocess.run(_chddp() + ["solve", str(MAZE), "--quiet"], capture_output=True, text=True,
                           timeout=600, cwd=str(ROOT), env=_env(CHDDP_CACHE=str(cache)))
    assert first.returncode == 0, first.stderr
    libs = sorted(cache.rglob("hybrid_integrator*.so"))
    assert libs
    for lib in libs:
        data = lib.read_bytes()
        lib.write_bytes(data[: len(data) // 3])  # truncated in place
    second = subprocess.run(_chddp() + ["solve", str(MAZE), "--quiet"], capture_output=True, text=True,
                            timeout=600, cwd=str(ROOT), env=_env(CHDDP_CACHE=str(cache)))
    assert second.returncode == 0, f"exit {second.returncode}: {second.stderr}"
    lines = _stderr_lines(second.stderr)
    assert len(lines) == 1 and "damaged compiled library" in lines[0]
    from chddp_opt.compiled import _intact
    used = [lib for lib in libs if lib.stat().st_size > 0 and _intact(lib)]
    assert used, "nothing was rebuilt"  # healed: the next run loads them silently


def test_home_that_is_a_file_still_solves(tmp_path):
    """Before: a traceback. (A cache folder under a file, or read-only: tests/test_compiled.py.)"""
    (tmp_path / "file").write_text("")
    env = _env(HOME=str(tmp_path / "file"))
    env.pop("CHDDP_CACHE", None)
    proc = subprocess.run(_chddp() + ["solve", str(MAZE), "--quiet"], capture_output=True, text=True, timeout=600,
                          cwd=str(ROOT), env=env)
    assert proc.returncode == 0, proc.stderr
    lines = _stderr_lines(proc.stderr)
    assert len(lines) == 1 and "not writable" in lines[0]
