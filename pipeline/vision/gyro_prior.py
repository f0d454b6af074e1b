"""Rotations between arbitrary instants from the gyro: the prior and gate of the flow measurements."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.so3 import (integrate_gyro, quat_conjugate, quat_mul_scalars, quat_multiply, quat_to_rotvec, shortest_arc,
                          unit_quat_matrix_scalars, unit_quat_to_matrix)


@dataclass
class GyroAttitude:
    """Gyro integrated from identity (bias removed when given); R_b0b1 between any two times.

    Between samples the quaternion is interpolated linearly and renormalised: at IMU rates a step
    turns by milliradians, where this equals slerp to ~1e-9 rad, and it is ~20x cheaper per call
    (it runs for every frame).
    """

    t_ns: np.ndarray
    q: np.ndarray  # (n, 4) w, x, y, z

    @staticmethod
    def from_imu(t_ns: np.ndarray, gyro: np.ndarray, bias: np.ndarray | None = None) -> "GyroAttitude":
        g = gyro - (bias if bias is not None else 0.0)
        q = integrate_gyro(np.array([1.0, 0.0, 0.0, 0.0]), t_ns, g)
        return GyroAttitude(np.asarray(t_ns, dtype=np.int64), q)

    def covers(self, t_ns: np.ndarray) -> np.ndarray:
        return (t_ns >= self.t_ns[0]) & (t_ns <= self.t_ns[-1])

    def at(self, t_ns: np.ndarray) -> np.ndarray:
        """Quaternions (n, 4) at the given times (clamped to the record)."""
        return _interpolate(self.t_ns, self.q, np.asarray(t_ns, dtype=np.int64).reshape(-1))

    def relative(self, t0_ns: np.ndarray, t1_ns: np.ndarray) -> np.ndarray:
        """Rotation vectors of R_b0b1 (body at t1 relative to body at t0), (n, 3) [rad]."""
        return quat_to_rotvec(quat_multiply(quat_conjugate(self.at(t0_ns)), self.at(t1_ns)))

    def relative_matrix(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """R_b0b1 as a matrix for one pair of times (the flow's per-frame prior: one conversion, not
        three through a rotation vector)."""
        return _relative_matrix(self.t_ns, self.q, np.int64(t0_ns), np.int64(t1_ns))


@numba.njit(cache=True)
def _interpolate(t_ref: np.ndarray, q_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``q_ref`` at times ``t`` (clamped to ``t_ref``), renormalised. A loop
    in numba: the flow asks for two instants per frame, where a dozen numpy calls cost ~150 us."""
    n = t_ref.size
    out = np.empty((t.size, 4))
    for k in range(t.size):
        tk = min(max(t[k], t_ref[0]), t_ref[n - 1])
        i = min(max(np.searchsorted(t_ref, tk, side="right") - 1, 0), n - 2)
        span = float(t_ref[i + 1] - t_ref[i])
        w = float(tk - t_ref[i]) / span if span > 0 else 0.0
        norm = 0.0
        for j in range(4):
            out[k, j] = (1.0 - w) * q_ref[i, j] + w * q_ref[i + 1, j]
            norm += out[k, j] * out[k, j]
        norm = np.sqrt(norm)
        for j in range(4):
            out[k, j] /= norm
    return out


@numba.njit(cache=True)
def _relative_matrix(t_ref: np.ndarray, q_ref: np.ndarray, t0: np.int64, t1: np.int64) -> np.ndarray:
    """R_b0b1 = R(q0)^T R(q1) of the interpolated attitudes at t0 and t1, in numba (numpy's
    quaternion product and conversion were ~150 us a frame); as unit_quat_to_matrix(conj(q0) q1)
    to rounding."""
    q = _interpolate(t_ref, q_ref, np.array([t0, t1], dtype=np.int64))
    w, x, y, z = quat_mul_scalars(q[0, 0], -q[0, 1], -q[0, 2], -q[0, 3], q[1, 0], q[1, 1], q[1, 2], q[1, 3])
    n = np.sqrt(w * w + x * x + y * y + z * z)
    return unit_quat_matrix_scalars(w / n, x / n, y / n, z / n)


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
    return shortest_arc(np.array([0.0, 0.0, 1.0]), up_b)


@dataclass
class TiltPrior:
    """Down (the ground's normal, pointing away from the camera) in the camera frame at any time,
    from the still start's gravity and the gyro since (drifting like the gyro: a prior, not truth)."""

    gyro: GyroAttitude
    R_wb0: np.ndarray
    R_body_cam: np.ndarray

    def _R_wc(self, t_ns: int) -> np.ndarray:
        return self.R_wb0 @ unit_quat_to_matrix(self.gyro.at(np.array([t_ns]))[0]) @ self.R_body_cam

    def ground_normal_cam(self, t_ns: int, down_w: np.ndarray | None = None) -> np.ndarray:
        """The ground's normal in the camera frame at ``t_ns``; ``down_w``: down as measured earlier
        in this prior's world frame (:meth:`to_world`) instead of its own (0, 0, -1)."""
        d = np.array([0.0, 0.0, -1.0]) if down_w is None else down_w
        return self._R_wc(t_ns).T @ d

    def to_world(self, t_ns: int, n_cam: np.ndarray) -> np.ndarray:
        """A direction measured in the camera frame at ``t_ns``, in this prior's world frame. A ground
        normal measured by the camera lands a little off (0, 0, -1) by the prior's own tilt error,
        which changes slowly: so it corrects the prior for the next few seconds' frames."""
        return self._R_wc(t_ns) @ n_cam
