"""Known answers for the error metrics: tilt (inclination) error and the truth-to-IMU axis alignment."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.estimation.fuse import metrics, tilt_errors, truth_alignment
from pipeline.so3 import integrate_gyro


def test_tilt_error_ignores_heading_and_sees_roll():
    q_true = Rotation.from_euler("ZYX", [[30, 0, 0], [-120, 0, 0], [75, 0, 0], [0, 0, 0]], degrees=True)  # level
    yaw_off = Rotation.from_euler("z", 20, degrees=True) * q_true  # heading error only
    roll_off = q_true * Rotation.from_euler("x", 4, degrees=True)  # about a level body axis: exactly 4 deg of tilt
    qt = q_true.as_quat(scalar_first=True)
    np.testing.assert_allclose(np.degrees(tilt_errors(yaw_off.as_quat(scalar_first=True), qt)), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.degrees(tilt_errors(roll_off.as_quat(scalar_first=True), qt)), 4.0, atol=1e-6)
    t = np.arange(4, dtype=np.int64) * 10_000_000
    m = metrics(t, roll_off.as_quat(scalar_first=True), qt)
    assert abs(m["rmse_deg"]["tilt"] - 4.0) < 1e-6 and abs(m["max_deg"]["tilt"] - 4.0) < 1e-6


def test_truth_in_other_axes_is_aligned_by_the_angular_rates():
    """Motion capture whose marker axes are 4 deg off the IMU's: the rate fit finds the rotation."""
    rng = np.random.default_rng(5)
    n = 6000  # 30 s at 200 Hz
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    ts = t * 1e-9
    w = np.stack([0.8 * np.sin(1.1 * ts), 0.6 * np.cos(0.7 * ts), 0.9 * np.sin(0.4 * ts + 1)], axis=1)
    R_imu = Rotation.from_quat(integrate_gyro(np.array([1.0, 0, 0, 0]), t, w), scalar_first=True)
    bias = np.array([0.01, -0.005, 0.02])
    # A bias that drifts by 0.5 deg/s after the still start must not read as an axis rotation.
    drift = np.radians(0.5) * (1 - np.exp(-ts / 10.0))[:, None] * np.array([1.0, -1.0, 0.5])
    gyro = w + bias + drift + rng.normal(0, 0.003, w.shape)
    R_al = Rotation.from_rotvec(np.radians([3.0, -2.0, 1.5]))  # truth body axes -> IMU axes
    k = np.arange(0, n, 2)  # truth at 100 Hz
    q_truth = (R_imu[k] * R_al).as_quat(scalar_first=True)  # the marker body's attitude
    R, angle, used, sigma, offset = truth_alignment(t[k], q_truth, t, gyro)
    assert abs(offset) < 0.003  # the truth's own integration convention: half a sample
    assert sigma < 0.05
    assert used > 1000
    assert abs(angle - np.degrees(R_al.magnitude())) < 0.1
    assert np.degrees((Rotation.from_matrix(R) * R_al.inv()).magnitude()) < 0.1
    # Already in the IMU's axes: a few hundredths of a degree, below the 0.5-deg threshold for applying it.
    _, angle0, _, _, _ = truth_alignment(t[k], R_imu[k].as_quat(scalar_first=True), t, gyro)
    assert angle0 < 0.2
