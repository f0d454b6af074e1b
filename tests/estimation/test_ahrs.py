"""Known answers for the velocity-aided AHRS and its RTS smoother (pipeline/estimation/ahrs.py): a
still IMU at a known tilt, an accelerated handheld-like motion with known truth, any mounting, a start
in motion with the tilt guessed wrong."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.constants import GRAVITY
from pipeline.estimation.ahrs import AhrsConfig, run_ahrs
from pipeline.estimation.eskf import GyroNoise
from pipeline.estimation.fuse import tilt_errors
from pipeline.so3 import quat_from_matrix

RATE = 200.0
N_GYRO = 2e-4  # rad/s/sqrt(Hz)
N_ACC = 2e-3  # m/s^2/sqrt(Hz)
NOISE = GyroNoise(N_GYRO, 2e-5, 0.0, 100.0)


def motion(duration_s: float, seed: int, mount: np.ndarray = np.eye(3), still_s: float = 5.0):
    """A handheld-like record: still, then rotations of ~1 rad/s and translations of ~0.5 m/s that
    stay within a metre, then still. Returns t_ns, gyro, accel (IMU axes = mount @ body axes),
    R_true (IMU -> world) and the still mask."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * RATE)
    t = np.arange(n) / RATE
    env = np.clip((t - still_s) / 2.0, 0, 1) * np.clip((duration_s - still_s - t) / 2.0, 0, 1)
    # Body rates: a few sines per axis, faded in and out.
    w = np.zeros((n, 3))
    for i in range(3):
        for f, a in zip(rng.uniform(0.1, 0.6, 3), rng.uniform(0.3, 0.6, 3)):
            w[:, i] += a * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    w *= env[:, None]
    R = np.empty((n, 3, 3))
    R[0] = Rotation.from_euler("xyz", rng.uniform(-0.2, 0.2, 3)).as_matrix()
    for k in range(1, n):
        R[k] = R[k - 1] @ Rotation.from_rotvec(w[k] / RATE).as_matrix()  # sample k covers (t_k-1, t_k]
    # Position: bounded sines (world), so the acceleration averages out as a real motion's does.
    p_acc = np.zeros((n, 3))
    for i in range(3):
        f, amp = rng.uniform(0.2, 0.8), rng.uniform(0.1, 0.3)
        p_acc[:, i] = -amp * (2 * np.pi * f) ** 2 * np.sin(2 * np.pi * f * t)
    p_acc *= env[:, None] ** 2
    f_world = p_acc + np.array([0.0, 0.0, GRAVITY])
    f_body = np.einsum("nji,nj->ni", R, f_world)
    bias = np.array([0.004, -0.003, 0.002])
    gyro = w + bias + rng.normal(0, N_GYRO * np.sqrt(RATE), (n, 3))
    accel = f_body + rng.normal(0, N_ACC * np.sqrt(RATE), (n, 3))
    t_ns = (np.arange(n) * (1e9 / RATE)).astype(np.int64)
    still = env == 0
    return t_ns, gyro @ mount.T, accel @ mount.T, R @ mount.T, still


def p0(tilt_deg: float = 1.0, bias: float = 0.01) -> np.ndarray:
    return np.diag([np.radians(tilt_deg) ** 2] * 2 + [np.radians(1.0) ** 2] + [bias**2] * 3)


def tilt_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    return np.degrees(tilt_errors(quat_from_matrix(R_est), quat_from_matrix(R_true)))


def test_a_still_imu_at_a_known_tilt_is_found_and_its_bias_with_it():
    n = int(60 * RATE)
    rng = np.random.default_rng(1)
    R_true = Rotation.from_euler("xy", [20.0, -10.0], degrees=True).as_matrix()
    bias = np.array([0.003, -0.002, 0.001])
    t = (np.arange(n) * (1e9 / RATE)).astype(np.int64)
    gyro = bias + rng.normal(0, N_GYRO * np.sqrt(RATE), (n, 3))
    accel = R_true.T @ np.array([0, 0, GRAVITY]) + rng.normal(0, N_ACC * np.sqrt(RATE), (n, 3))
    R0 = Rotation.from_euler("xy", [17.0, -12.0], degrees=True).as_matrix()  # 3 deg off
    res = run_ahrs(t, gyro, accel, R0, np.zeros(3), p0(5.0), NOISE, np.ones(n, bool), accel_noise_density=N_ACC)
    for out in (res.forward, res.smoothed):
        err = tilt_deg(out.R, np.repeat(R_true[None], n, axis=0))
        assert err[int(5 * RATE):].max() < 0.1  # a few seconds of rest settle it (measured 0.05)
        np.testing.assert_allclose(out.bias[-1], bias, atol=2e-4)
    assert res.zupt_updates >= 60 / AhrsConfig().update_interval_s - 1 and res.velocity_updates == 0  # every epoch


def test_accelerated_motion_keeps_the_tilt_and_the_smoother_improves_on_the_forward_pass():
    t, gyro, accel, R_true, still = motion(120.0, seed=3)
    res = run_ahrs(t, gyro, accel, R_true[0], np.zeros(3), p0(), NOISE, still, accel_noise_density=N_ACC)
    fwd = tilt_deg(res.forward.R, R_true)
    sm = tilt_deg(res.smoothed.R, R_true)
    rms_f, rms_s = np.sqrt(np.mean(fwd**2)), np.sqrt(np.mean(sm**2))
    print(f"tilt RMSE forward {rms_f:.3f}, smoothed {rms_s:.3f} deg; max {fwd.max():.3f} / {sm.max():.3f}")
    # Measured 0.15 / 0.05 deg (max 0.43 / 0.15).
    assert rms_f < 0.25 and rms_s < 0.6 * rms_f
    assert fwd.max() < 0.8
    # Consistency: the smoothed tilt error within its 3-sigma almost everywhere.
    P = res.smoothed.covariances()
    sig = np.sqrt(P[:, 0, 0] + P[:, 1, 1])
    assert np.mean(np.radians(sm) < 3 * sig) > 0.95


@pytest.mark.parametrize("mount", ["x_up", "upside_down", "roll90"])
def test_any_mounting_gives_the_same_tilt(mount):
    mounts = {"x_up": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]), "upside_down": np.diag([1.0, -1, -1]),
              "roll90": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])}
    ref = None
    for M in (np.eye(3), mounts[mount]):
        t, gyro, accel, R_true, still = motion(60.0, seed=4, mount=M)
        # The still-start initialisation as fuse does it: roll and pitch from the accelerometer.
        up = accel[: int(RATE)].mean(axis=0)
        R0 = Rotation.align_vectors([[0, 0, 1.0]], [up / np.linalg.norm(up)])[0].as_matrix()
        R0 = Rotation.from_euler("z", Rotation.from_matrix(R_true[0]).as_euler("ZYX")[0]
                                 - Rotation.from_matrix(R0).as_euler("ZYX")[0]).as_matrix() @ R0
        res = run_ahrs(t, gyro, accel, R0, np.zeros(3), p0(), NOISE, still, accel_noise_density=N_ACC)
        rms = np.sqrt(np.mean(tilt_deg(res.smoothed.R, R_true) ** 2))
        ref = rms if ref is None else ref
    assert rms < 0.1 and abs(rms - ref) < 0.02


def test_a_start_in_motion_with_the_tilt_guessed_wrong_converges():
    t, gyro, accel, R_true, still = motion(90.0, seed=5, still_s=0.0)
    R0 = R_true[0] @ Rotation.from_euler("x", 8.0, degrees=True).as_matrix()  # 8 deg off, as an accelerated first second gives
    res = run_ahrs(t, gyro, accel, R0, np.zeros(3), p0(10.0, bias=np.radians(2.0)), NOISE, np.zeros(t.size, bool),
                   accel_noise_density=N_ACC, v0_sigma=1.0, still_start=False)
    err = tilt_deg(res.forward.R, R_true)
    after = t >= t[0] + 10_000_000_000
    print(f"forward tilt at 10 s {err[after][0]:.2f} deg, max after {err[after].max():.2f}")
    assert err[after].max() < 2.0  # under 2 deg within 10 s and never above after (the issue: 5)
    assert res.velocity_noise_scale_max <= AhrsConfig().adapt_cap
