# Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.icadapt-installed
EXTRAS ?= test,ray,libero,lerobot
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 2

DEMO_PROFILE ?= default
# pytest-xdist processes for make test; each test file stays on one (module fixtures are built once), one thread each
TEST_WORKERS ?= 2

.PHONY: install test wheel-check bench bench-demo demo clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[$(EXTRAS)]'
	touch $(STAMP)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

# The wheel, installed into a new virtual environment outside the checkout, runs fig3 and the demo (smoke).
wheel-check:
	bash .ci/wheel-check

demo: $(STAMP)
	$(VENV)/bin/icadapt demo --profile $(DEMO_PROFILE) $(if $(FRESH),--fresh,)

bench: $(STAMP)
	$(PY) benchmarks/bench_policy.py
	$(PY) benchmarks/bench_eval.py
	$(PY) benchmarks/bench_cli.py

# make demo at a baseline commit and at this checkout, one after the other (about twice the demo's time)
bench-demo: $(STAMP)
	$(PY) benchmarks/bench_demo.py $(if $(BASELINE),--baseline $(BASELINE),)

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
