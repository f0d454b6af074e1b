# Parameters of every DVC stage. A stage depends on its own section only, so changing one section
# reruns that stage and what follows it.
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
  root: data/flights
  logs:                   # name: log (or name: {log, imu_topic, camera_topic, truth_topic, camchain})
    static: data/sample/static.mcap
    flight: data/sample/flight.mcap
allan:
  input: data/flights/static      # the calibration log's per-flight folder
  output: data/calib
  taus: 100
  min_segment_s: 10
  min_static_s: 60
flow:
  root: data/flights
  flights: [flight]
  time_offset: auto               # auto | camchain | seconds (Kalibr timeshift_cam_imu)
fuse:
  root: data/flights
  flights: [flight]
  noise: data/calib/imu_noise.yaml
