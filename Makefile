# The README's two commands: `make demo` (main job on the bundled example) and
# `make test` (the test suite). Each creates .venv and installs the project first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= demo-out

.PHONY: demo test bench bench-quick install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,dask]"
	# Compile the numba kernels now, so that the first reconstruction is as fast as the next.
	$(PY) -m photostereo.precompile
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/photostereo reconstruct examples/rough_bumpy_sphere -o $(DEMO_OUT) --force
	@echo "results in $(DEMO_OUT)/ (normals, albedo, height, mesh.ply, report.json)"

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m benchmarks.run

bench-quick: $(STAMP)
	$(PY) -m benchmarks.run --quick

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
