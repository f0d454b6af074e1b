"""Estimation: noise model from the Allan terms, the error-state Kalman filter, baselines, metrics."""
