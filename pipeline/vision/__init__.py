"""Vision: frame decoding, persistent feature tracks, rotation from flow, camera-IMU time offset."""
