"""Flight-log simulator with known truth: trajectories, IMU error model, camera rendering, log writers."""
