# Parameters of every DVC stage. A stage depends on its own section (and on `flights` /
# `calibration`), so changing one section reruns that stage and what follows it; inside a stage,
# flights whose inputs and parameters did not change are skipped (a per-flight key).
logs:                     # folders of flight logs, found by content (MCAP, ROS 1 / ROS 2 bag, PX4 ULog);
  - data/sample            # name = file stem. To add flights, drop their logs into data/logs/ and run
  - data/logs              # `dvc repro`: only the new ones are processed
calibration:              # the static calibration log, not a flight (omit it: fuse uses the flights' own still parts)
  name: static
  log: data/sample/static.mcap
flights: {}               # per-flight overrides only, by name: {imu_topic, camera_topic, truth_topic, camchain,
                          # imu_instance}; or name: path for a log kept outside the logs folders
simulate:
  out_dir: data/sample
  static:                 # calibration log: motionless, level IMU
    file: static.mcap
    duration_s: 1800
    seed: 2
    imu_preset: consumer
  flight:                 # the sample flight: static start, climb, spin, survey, descent
    file: flight.mcap
    duration_s: 180
    seed: 1
    imu_preset: consumer
    fps: 20
    image_format: jpeg
ingest:
  output: data/flights
allan:
  input: data/flights             # the calibration log's per-flight folder is input/calibration.name
  output: data/calib
  taus: 100
  min_segment_s: 10
  min_static_s: 60
flow:
  input: data/flights
  output: data/flow
  time_offset: auto               # auto | camchain | seconds (Kalibr timeshift_cam_imu)
fuse:
  input: data/flights
  flow: data/flow
  output: data/fuse
  noise: data/calib/imu_noise.yaml  # or a Kalibr imu.yaml; or noise_datasheet: bmi088; or
                                    # noise_values: {gyro_noise_density: 2.0e-4}; none: static segments
report:
  input: data/flights
  flow: data/flow
  fuse: data/fuse
  calib: data/calib
  output: data/report
  metrics: data/metrics.json
  plots: data/plots
