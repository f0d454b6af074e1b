# The reproducible pipeline. Each stage is a thin module in stages/ with its params.yaml section
# as a dependency; outputs are git-ignored and cached by DVC.
stages:
  simulate:
    cmd: python -m stages.simulate
    deps:
      - stages/simulate.py
      - pipeline/sim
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
    params:
      - ingest
    outs:
      - data/flights/static/imu.parquet
      - data/flights/static/meta.json
      - data/flights/flight/imu.parquet
      - data/flights/flight/frames.parquet
      - data/flights/flight/camera.yaml
      - data/flights/flight/truth.parquet
      - data/flights/flight/meta.json
  allan:
    cmd: python -m stages.allan
    deps:
      - stages/allan.py
      - pipeline/calib
      - data/flights/static/imu.parquet
    params:
      - allan
    outs:
      - data/calib/static_segments.parquet
      - data/calib/allan.parquet
      - data/calib/imu_noise.yaml
      - data/calib/kalibr_imu.yaml
    plots:
      - data/calib/allan.png
  flow:
    cmd: python -m stages.flow
    deps:
      - stages/flow.py
      - pipeline/vision
      - data/flights/flight/frames.parquet
      - data/flights/flight/camera.yaml
      - data/flights/flight/imu.parquet
    params:
      - flow
    outs:
      - data/flights/flight/flow.parquet
    plots:
      - data/flights/flight/flow_quality.png
  fuse:
    cmd: python -m stages.fuse
    deps:
      - stages/fuse.py
      - pipeline/estimation
      - data/flights/flight/imu.parquet
      - data/flights/flight/flow.parquet
      - data/calib/imu_noise.yaml
    params:
      - fuse
    outs:
      - data/flights/flight/attitude.parquet
    metrics:
      - data/flights/flight/metrics.json:
          cache: false
