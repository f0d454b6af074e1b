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
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro
	$(BIN)/flightfuse inspect $(SAMPLE)/flight.mcap
	@echo "report: data/report/index.html (per flight: data/report/flight/report.html); metrics: data/metrics.json"
	@echo "IMU calibration: data/calib/ (allan.png, imu_noise.yaml, kalibr_imu.yaml); logs and truth: $(SAMPLE)/"

# Two pytest workers (one per core of the CI machine), a test file per worker: a file's fixtures
# (a simulated flight and its flow) are made once, and the workers' long files overlap.
test: install
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) data/sample data/flights data/calib data/flow data/fuse data/report data/plots data/metrics.json dvc.lock .dvc/cache .dvc/tmp
