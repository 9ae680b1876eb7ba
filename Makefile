# lumenpose: every target creates .venv and installs the project into it first.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: test demo bench lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# compile the EKF's numba kernels once into their cache (~10 s), not in the first node
	$(BIN)/python -c "from transport.nodes import warm_up_estimators as w; w()"
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/lumenpose demo --out out

bench: $(STAMP)
	$(BIN)/python benchmarks/snapshot_accuracy.py
	$(BIN)/python benchmarks/fusion_accuracy.py
	$(BIN)/python benchmarks/fusion_speed.py
	$(BIN)/python benchmarks/ccd_centroid.py
	$(BIN)/python benchmarks/psd_precision.py
	$(BIN)/python benchmarks/transport.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
