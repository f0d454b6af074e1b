# The reproducible pipeline. Each stage is a thin module in stages/ that processes every flight
# (every log found in params.yaml's `logs:` folders) into its own folder under the stage's output directory (persist: true keeps
# the other flights' results, and a per-flight key skips flights whose inputs did not change).
# Outputs are git-ignored and cached by DVC.
stages:
  simulate:
    cmd: python -m stages.simulate
    deps:
      - stages/simulate.py
      - pipeline/sim
      - pipeline/formats/logwriter.py
    params:
      - simulate
    outs:
      - data/sample/static.mcap
      - data/sample/static.mcap.truth.json
      - data/sample/flight.mcap
      - data/sample/flight.mcap.truth.json
  ingest:
    cmd: python -m stages.ingest
    deps:
      - stages/ingest.py
      - pipeline/formats
      - data/sample/static.mcap
      - data/sample/flight.mcap
      - data/logs                # users' logs, never a DVC output: dropping one in processes it alone
    params:
      - logs
      - calibration
      - flights
      - ingest
    outs:
      - data/flights:
          persist: true
  allan:
    cmd: python -m stages.allan
    deps:
      - stages/allan.py
      - pipeline/calib
      - pipeline/report/allan_plot.py
      - data/flights
    params:
      - calibration
      - allan
    outs:
      - data/calib:
          persist: true
  flow:
    cmd: python -m stages.flow
    deps:
      - stages/flow.py
      - pipeline/vision
      - pipeline/estimation      # the AHRS gives the ground normal's prior
      - pipeline/so3.py
      - data/flights
    params:
      - logs
      - flights
      - flow
    outs:
      - data/flow:
          persist: true
  fuse:
    cmd: python -m stages.fuse
    deps:
      - stages/fuse.py
      - pipeline/estimation
      - pipeline/calib
      - pipeline/so3.py
      - data/flights
      - data/flow
      - data/calib
    params:
      - logs
      - flights
      - fuse
    outs:
      - data/fuse:
          persist: true
  report:
    cmd: python -m stages.report
    deps:
      - stages/report.py
      - pipeline/report
      - data/flights
      - data/flow
      - data/fuse
      - data/calib
    params:
      - logs
      - flights
      - report
    outs:
      - data/report:
          persist: true
    metrics:
      - data/metrics.json:
          cache: false
    plots:
      - data/plots/rmse.csv:
          cache: false
          template: bar_horizontal
          x: rmse_total_deg
          y: estimator
      - data/plots/rmse.png:
          cache: false
