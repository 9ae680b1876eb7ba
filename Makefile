# lumenpose: every target creates .venv and installs the project into it first.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: test test-unit test-integration test-long demo bench lint wheel-check clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# compile the EKF's numba kernels once into their cache (~40 kernels: 1.5-2 min on a fresh
	# 2-core machine, ~3 s once cached), not in the first node
	$(BIN)/lumenpose warm-up
	touch $(STAMP)

# unit tests: in-process (sensors, estimators, codec); integration: zenoh sessions, processes,
# MCAP files, the examples and benchmarks run small. The tests marked long (processes for
# tens of seconds each, or over ~4 s of CPU: make test stays within 4 minutes on a busy
# 2-core machine) run in test-long, which CI runs after these.
test: test-unit test-integration

# unit tests are independent in-process computations: one worker per core of the 2-core
# machine (pytest-xdist; a test file's module fixtures are made once, on its worker)
test-unit: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not long" tests/unit

# one file at a time: two at once (each test has its own prefix and port) timed out two
# node tests in CI on 25 December (their processes starve each other on 2 cores)
test-integration: $(STAMP)
	$(BIN)/python -m pytest -q -m "not long" tests/integration

test-long: $(STAMP)
	$(BIN)/python -m pytest -q -m long tests

demo: $(STAMP)
	$(BIN)/lumenpose demo --out out

bench: $(STAMP)
	$(BIN)/python benchmarks/snapshot_accuracy.py
	$(BIN)/python benchmarks/fusion_accuracy.py
	$(BIN)/python benchmarks/robustness.py
	$(BIN)/python benchmarks/fusion_speed.py
	$(BIN)/python benchmarks/ccd_centroid.py
	$(BIN)/python benchmarks/psd_precision.py
	$(BIN)/python benchmarks/transport.py
	$(BIN)/python benchmarks/faults.py
	$(BIN)/python benchmarks/lighthouse.py

# the wheel as a user gets it: built, installed into a fresh venv outside the checkout, run
# from an empty folder (CI runs this after make test)
wheel-check: $(STAMP)
	rm -rf build/wheel && $(BIN)/python -m pip wheel --quiet --no-deps -w build/wheel .
	tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	$(PY) -m venv "$$tmp/venv" && \
	"$$tmp/venv/bin/python" -m pip install --quiet build/wheel/lumenpose-*.whl && \
	cd "$$tmp" && \
	"$$tmp/venv/bin/lumenpose" --version && \
	"$$tmp/venv/bin/lumenpose" warm-up && "$$tmp/venv/bin/lumenpose" warm-up && \
	"$$tmp/venv/bin/lumenpose" reproduce ccd > ccd.txt && grep -q "Table 5" ccd.txt && \
	"$$tmp/venv/bin/lumenpose" reproduce psd --trials 3 > psd.txt && grep -q "Table 5" psd.txt && \
	"$$tmp/venv/bin/lumenpose" demo --duration 5 --out demo && test -s demo/demo.mcap && \
	echo "wheel-check: the installed wheel runs from $$tmp"

# mypy reads the package by its installed names from a tree of links (it does not follow
# the editable install's import hook)
TYPECHECK := build/typecheck/lumenpose

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	mkdir -p $(TYPECHECK) && ln -sfn $(CURDIR)/lumenpose/__init__.py $(TYPECHECK)/__init__.py
	for d in sensors fusion transport; do ln -sfn $(CURDIR)/$$d $(TYPECHECK)/$$d; done
	MYPYPATH=build/typecheck $(BIN)/mypy -p lumenpose.sensors -p lumenpose.fusion

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
