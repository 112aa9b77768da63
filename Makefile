# Two commands do all the set-up: `make demo` (main job) and `make test` (test suite).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: install demo test test-all bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

# numba compiles the DDP kernels once per state/control size (4-6 s each, 34 s in all on one
# core): done here, one process per core, for every size the shipped systems use, so that
# neither `make demo` nor a first `chddp solve` pays it; redone when the kernels' source
# changes (numba's cache would be stale)
$(VENV)/.warm: $(VENV)/.installed chddp_opt/ddp.py chddp_opt/models.py chddp_opt/seeds.py chddp_opt/stage2.py
	$(PY) -c "from chddp_opt import bench; print('numba kernels compiled (s per n x m):', bench.warm_up(processes=0))"
	touch $@

# the package's bytecode, written here: a shell with PYTHONDONTWRITEBYTECODE set (as this
# machine's is) would otherwise compile every module from source in every process, 0.09-0.14 s of
# each `chddp solve`; stale files are skipped by Python, and this is a no-op when up to date
install: $(VENV)/.installed $(VENV)/.warm
	@$(PY) -m compileall -q chddp_opt

demo: install  ## solve a shipped cluttered box-pushing problem and write its figures to out/demo
	$(VENV)/bin/chddp solve problems/box_medium.yaml --out out/demo --plot --animate

test: install  ## the default test run (long studies excluded: see test-all)
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m ""

bench: install
	$(VENV)/bin/chddp bench speed
	$(VENV)/bin/chddp bench pipeline

clean:
	rm -rf $(VENV) out .pytest_cache
