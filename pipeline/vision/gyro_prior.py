"""Rotations between arbitrary instants from the gyro: the prior and gate of the flow measurements."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.so3 import integrate_gyro


@dataclass
class GyroAttitude:
    """Gyro integrated from identity (bias removed when given); R_b0b1 between any two times."""

    t_ns: np.ndarray
    slerp: Slerp

    @staticmethod
    def from_imu(t_ns: np.ndarray, gyro: np.ndarray, bias: np.ndarray | None = None) -> "GyroAttitude":
        g = gyro - (bias if bias is not None else 0.0)
        q = integrate_gyro(np.array([1.0, 0.0, 0.0, 0.0]), t_ns, g)
        rots = Rotation.from_quat(q, scalar_first=True)
        return GyroAttitude(t_ns, Slerp((t_ns - t_ns[0]) * 1e-9, rots))

    def covers(self, t_ns: np.ndarray) -> np.ndarray:
        return (t_ns >= self.t_ns[0]) & (t_ns <= self.t_ns[-1])

    def relative(self, t0_ns: np.ndarray, t1_ns: np.ndarray) -> np.ndarray:
        """Rotation vectors of R_b0b1 (body at t1 relative to body at t0), (n, 3) [rad]."""
        base = self.t_ns[0]
        lo, hi = 0.0, (self.t_ns[-1] - base) * 1e-9
        a = self.slerp(np.clip((np.asarray(t0_ns) - base) * 1e-9, lo, hi))
        b = self.slerp(np.clip((np.asarray(t1_ns) - base) * 1e-9, lo, hi))
        return (a.inv() * b).as_rotvec()


def static_bias(t_ns: np.ndarray, gyro: np.ndarray, seconds: float = 2.0) -> np.ndarray:
    """Mean gyro over the first ``seconds`` when the vehicle looks still there, else zero."""
    n = int(np.searchsorted(t_ns, t_ns[0] + int(seconds * 1e9)))
    if n < 10:
        return np.zeros(3)
    first = gyro[:n]
    return first.mean(axis=0) if np.all(first.std(axis=0) < 0.05) else np.zeros(3)


def initial_tilt(t_ns: np.ndarray, accel: np.ndarray, seconds: float = 2.0) -> np.ndarray | None:
    """R_world_body at the first sample, roll and pitch from gravity (yaw 0), if the start is still."""
    n = int(np.searchsorted(t_ns, t_ns[0] + int(seconds * 1e9)))
    if n < 10:
        return None
    a = accel[:n]
    if np.any(a.std(axis=0) > 0.3) or not 8.0 < np.linalg.norm(a.mean(axis=0)) < 11.6:
        return None
    up_b = a.mean(axis=0) / np.linalg.norm(a.mean(axis=0))  # specific force at rest points up
    rot, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up_b])
    return rot.as_matrix()


@dataclass
class TiltPrior:
    """Down (the ground's normal, pointing away from the camera) in the camera frame at any time,
    from the still start's gravity and the gyro since (drifting like the gyro: a prior, not truth)."""

    gyro: GyroAttitude
    R_wb0: np.ndarray
    R_body_cam: np.ndarray

    def ground_normal_cam(self, t_ns: int) -> np.ndarray:
        base = self.gyro.t_ns[0]
        s = float(np.clip((t_ns - base) * 1e-9, 0.0, (self.gyro.t_ns[-1] - base) * 1e-9))
        R_wb = self.R_wb0 @ self.gyro.slerp([s]).as_matrix()[0]
        return self.R_body_cam.T @ R_wb.T @ np.array([0.0, 0.0, -1.0])
