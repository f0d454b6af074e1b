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
