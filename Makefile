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

# the numba kernels (DDP backward pass, rollouts, knot calls): compiled into one extension module
# for every state/control size the shipped systems use (15 s), which `chddp solve` calls without
# importing numba (0.25 s of each command), and into numba's own cache for the sizes and cases it
# lacks (4-6 s a size, 20 s in all, one process per core); redone when the kernels' source
# changes (see chddp_opt/kernels.py)
$(VENV)/.warm: $(VENV)/.installed chddp_opt/ddp.py chddp_opt/models.py chddp_opt/seeds.py chddp_opt/stage2.py chddp_opt/kernels.py
	$(PY) -c "from chddp_opt import bench; print('kernels (numba s per n x m, extension module):', bench.install_kernels())"
	touch $@

# the compiled models (C libraries in $CHDDP_CACHE) of the shipped problems' systems at the default
# options: they take a system's parameter values (box size, dt, gear speeds, control bounds,
# footprint) at run time, so after this the first solve of a problem of these systems compiles
# nothing, whatever those values (another structure, e.g. another number of gears, or a user's own
# system compiles on its first solve); redone when the model code changes (after the kernels: both
# write caches). Then the libraries no process has loaded for 30 days go (compiled.sweep_unused)
$(VENV)/.models: $(VENV)/.installed chddp_opt/models.py chddp_opt/compiled.py chddp_opt/costs.py chddp_opt/objective.py chddp_opt/stage1.py chddp_opt/stage2.py chddp_opt/bench.py $(wildcard chddp_opt/systems/*.py) $(wildcard problems/*.yaml) | $(VENV)/.warm
	$(PY) -c "from chddp_opt import bench, compiled; print('compiled models (s per system):', bench.install_models()); \
		print('compiled libraries unused for', compiled.UNUSED_DAYS, 'days, removed:', len(compiled.sweep_unused()))"
	touch $@

# the package's bytecode, written here: a shell with PYTHONDONTWRITEBYTECODE set (as this
# machine's is) would otherwise compile every module from source in every process, 0.09-0.14 s of
# each `chddp solve`; stale files are skipped by Python, and this is a no-op when up to date
install: $(VENV)/.installed $(VENV)/.warm $(VENV)/.models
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
