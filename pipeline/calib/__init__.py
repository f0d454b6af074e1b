"""IMU calibration from static logs: static segments, Allan deviation, noise-term fits, Kalibr I/O."""
