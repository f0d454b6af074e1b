# Two commands set everything up on a fresh machine: `make demo` and `make test`.
# Both create .venv and install the project with its dependencies; the stamp file makes a second
# run install nothing unless pyproject.toml changed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.flightfuse-installed
SAMPLE := data/sample

export DVC_NO_ANALYTICS := 1

.PHONY: install demo test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: install
	$(BIN)/python -m stages.simulate
	$(BIN)/flightfuse inspect $(SAMPLE)/flight.mcap
	$(BIN)/python -m stages.ingest
	$(BIN)/python -m stages.allan
	$(BIN)/python -m stages.flow
	$(BIN)/python -m stages.fuse
	@echo "sample logs and truth: $(SAMPLE)/; per-flight folders: data/flights/; IMU calibration: data/calib/ (allan.png); flow and fused attitude: data/flights/flight/ (flow.parquet, attitude.parquet, metrics.json)"

test: install
	$(BIN)/python -m pytest -q

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) $(SAMPLE)
