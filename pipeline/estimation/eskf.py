"""Error-state Kalman filter for attitude and gyro bias, corrected by accelerometer gravity and by
optical-flow relative rotations (stochastic cloning).

Nominal state: quaternion q (body -> world, w x y z) and gyro bias b. Error state (right / body
frame): R_true = R exp([dtheta]x), b_true = b + db. When a flow interval [t0, t1] opens, the attitude
error at t0 is cloned (a 9-dim covariance: dtheta, db, dtheta0); at t1 the measured R_b0b1 gives the
residual y = log(Rhat01^T R_meas) ~ dtheta1 - Rhat01^T dtheta0 + noise, gated by a chi-square test.
Event times are honoured exactly: an IMU step is split at a flow time (rates interpolated linearly).

Process noise comes from the Allan terms: N as angle random walk (var N^2 dt on the angle), K as bias
random walk (K^2 dt), and B as a Gauss-Markov bias of correlation time T whose short-term random-walk
strength 2 sigma_B^2 / T is added to K^2 (sigma_B = 0.664 B / 0.618, the GM whose ADEV peak equals B's
plateau); discretised with each step's own dt, so irregular sampling is handled.

The loop is inherent (each step depends on the last) and runs in numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.constants import GRAVITY
from pipeline.so3 import rotvec_to_matrix as _exp
from pipeline.so3 import skew as _skew

CHI2_3_999 = 16.266  # 99.9 % quantile of chi-square with 3 dof


@dataclass(frozen=True)
class GyroNoise:
    """Continuous-time gyro noise for the filter (SI)."""

    white: float  # N [rad/s/sqrt(Hz)]
    rate_random_walk: float  # K [rad/s^2/sqrt(Hz)]
    bias_instability: float = 0.0  # B [rad/s]
    correlation_time_s: float = 100.0  # T of the GM bias

    @property
    def bias_psd(self) -> float:
        """Random-walk PSD of the bias [rad^2/s^3]: K^2 plus the GM's 2 sigma^2 / T."""
        sigma = 0.664 * self.bias_instability / 0.618
        return self.rate_random_walk**2 + 2.0 * sigma**2 / max(self.correlation_time_s, 1e-3)


@dataclass(frozen=True)
class FilterConfig:
    use_accel: bool = True
    use_flow: bool = True
    # Gravity direction from the accelerometer, averaged over accel_window_s (motor vibration), used
    # when | |f| - g | < accel_gate_g g and the body turns slower than accel_gate_rate. Its noise is
    # inflated well above the sensor's: in coordinated flight the specific force follows the thrust,
    # so a small bank that passes the gates still reads as level.
    accel_noise_rad: float = 0.05
    accel_window_s: float = 0.1
    accel_gate_g: float = 0.02
    accel_gate_rate: float = 0.2
    flow_gate: float = CHI2_3_999
    # The filter has no scale-factor state: a gyro scale error of this size makes its predicted
    # frame-to-frame rotation wrong in proportion to the rotation; added to the flow's covariance.
    flow_scale_error: float = 0.005
    flow_floor_rad: float = np.radians(0.005)
    # After this many consecutive rejected flow pairs, the bias covariance is widened by
    # recover_bias_rad_s so that an unmodelled bias change can be re-acquired instead of locking out.
    recover_after: int = 10
    recover_bias_rad_s: float = np.radians(0.2)


@numba.njit(cache=True)
def _log(R):
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-7:
        return 0.5 * w
    return w * (th / (2.0 * np.sin(th)))


@numba.njit(cache=True)
def _jr(v):
    """Right Jacobian of SO(3) (maps a body-rate perturbation to the rotation increment)."""
    th = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    K = _skew(v)
    if th < 1e-6:
        return np.eye(3) - 0.5 * K
    return np.eye(3) - ((1.0 - np.cos(th)) / (th * th)) * K + ((th - np.sin(th)) / (th**3)) * (K @ K)


@numba.njit(cache=True)
def _mm3(A, B, out):
    """out = A @ B for 3x3 arrays, without a BLAS call or an allocation."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@numba.njit(cache=True)
def _exp_jr_into(v, dR, Jr):
    """Rodrigues' exp and the right Jacobian of v, written into dR and Jr (no allocation)."""
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    th = np.sqrt(th2)
    if th < 1e-6:
        a, bb, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0
    else:
        a = np.sin(th) / th
        bb = (1.0 - np.cos(th)) / th2
        c = (th - np.sin(th)) / (th2 * th)
    x, y, z = v[0], v[1], v[2]
    K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))  # skew(v); K^2 = v v^T - th2 I
    for r in range(3):
        for col in range(3):
            k2 = v[r] * v[col] - (th2 if r == col else 0.0)
            eye = 1.0 if r == col else 0.0
            dR[r, col] = eye + a * K[r][col] + bb * k2
            Jr[r, col] = eye - bb * K[r][col] + c * k2


@numba.njit(cache=True)
def _propagate(R, b, P, w0, w1, dt, q_ang, q_bias, clone_on, S):
    """One step of length dt with rates w0 -> w1 (trapezoid): nominal and error covariance, in place.

    F = [[dR^T, -Jr dt, 0], [0, I, 0], [0, 0, I]] is applied block by block: only the attitude rows
    change. ``S`` is scratch space (8, 3, 3) so that the loop allocates nothing.
    """
    phi = np.empty(3)
    for i in range(3):
        phi[i] = (0.5 * (w0[i] + w1[i]) - b[i]) * dt
    dR, Jr, A, Bm, M, Nn, T1, T2 = S[0], S[1], S[2], S[3], S[4], S[5], S[6], S[7]
    _exp_jr_into(phi, dR, Jr)
    _mm3(R, dR, T1)
    for r in range(3):
        for c in range(3):
            R[r, c] = T1[r, c]
            A[r, c] = dR[c, r]
            Bm[r, c] = -Jr[r, c] * dt
    # M = A Ptt + B Pbt ; N = A Ptb + B Pbb (Pbt = Ptb^T)
    for r in range(3):
        for c in range(3):
            m = 0.0
            nn = 0.0
            for k in range(3):
                m += A[r, k] * P[k, c] + Bm[r, k] * P[3 + k, c]
                nn += A[r, k] * P[k, 3 + c] + Bm[r, k] * P[3 + k, 3 + c]
            M[r, c] = m
            Nn[r, c] = nn
    if clone_on:
        for r in range(3):
            for c in range(3):
                v = 0.0
                for k in range(3):
                    v += A[r, k] * P[k, 6 + c] + Bm[r, k] * P[3 + k, 6 + c]
                T2[r, c] = v
        for r in range(3):
            for c in range(3):
                P[r, 6 + c] = T2[r, c]
                P[6 + c, r] = T2[r, c]
    # P'tt = M A^T + N B^T ; P'tb = N
    for r in range(3):
        for c in range(3):
            v = 0.0
            for k in range(3):
                v += M[r, k] * A[c, k] + Nn[r, k] * Bm[c, k]
            T1[r, c] = v
    for r in range(3):
        for c in range(3):
            P[r, c] = 0.5 * (T1[r, c] + T1[c, r])  # kept symmetric
            P[r, 3 + c] = Nn[r, c]
            P[3 + c, r] = Nn[r, c]
        P[r, r] += q_ang * dt
        P[3 + r, 3 + r] += q_bias * dt
    return R, P


@numba.njit(cache=True)
def _update(R, b, P, y, H, Rm, gate, dims):
    S = H @ P @ H.T + Rm
    Si = np.linalg.inv(S)
    d2 = y @ Si @ y
    if d2 > gate:
        return R, b, P, False, d2
    K = P @ H.T @ Si
    dx = K @ y
    R = R @ _exp(dx[0:3])
    b = b + dx[3:6]
    I_KH = np.eye(9) - K @ H
    P = I_KH @ P @ I_KH.T + K @ Rm @ K.T  # Joseph form
    return R, b, P, True, d2


@numba.njit(cache=True)
def _run(t_ns, gyro, accel, R0, b0, P0, q_ang, q_bias, flow_t0, flow_t1, flow_r, flow_cov, flow_ok,
         use_accel, use_flow, accel_sigma, accel_gate_g, accel_gate_rate, flow_gate, accel_every,
         flow_scale_error, flow_floor, recover_after, recover_bias):
    n = t_ns.shape[0]
    Rs = np.zeros((n, 3, 3))
    bs = np.zeros((n, 3))
    Ps = np.zeros((n, 6, 6))
    R = R0.copy()  # updated in place by _propagate
    b = b0.copy()
    P = np.zeros((9, 9))
    P[0:6, 0:6] = P0
    clone_on = False
    R_clone = np.eye(3)
    m = flow_t0.shape[0]
    j = 0  # the flow pair being waited for (opened when clone_on)
    n_flow_used = 0
    n_flow_rejected = 0
    n_accel_used = 0
    rejected_run = 0
    acc_sum = np.zeros(3)
    acc_n = 0
    S = np.zeros((8, 3, 3))
    Rs[0] = R
    bs[0] = b
    Ps[0] = P[0:6, 0:6]
    for k in range(n - 1):
        ta = t_ns[k]
        tb = t_ns[k + 1]
        t_cur = ta
        w_a = gyro[k]
        w_b = gyro[k + 1]
        span = float(tb - ta)
        while use_flow:
            if not clone_on:
                while j < m and (flow_t0[j] < t_cur or flow_t1[j] <= flow_t0[j]):
                    j += 1  # pairs that started before the record (or now, unusable)
            if j >= m:
                break
            t_evt = flow_t1[j] if clone_on else flow_t0[j]
            if t_evt > tb:
                break
            # Propagate exactly to the event, rates interpolated within the IMU step.
            dt = (t_evt - t_cur) * 1e-9
            if dt > 0:
                wa = w_a + (w_b - w_a) * ((t_cur - ta) / span)
                wb = w_a + (w_b - w_a) * ((t_evt - ta) / span)
                R, P = _propagate(R, b, P, wa, wb, dt, q_ang, q_bias, clone_on, S)
            t_cur = t_evt
            if clone_on:
                if flow_ok[j]:
                    R01 = R_clone.T @ R
                    y = _log(R01.T @ _exp(flow_r[j]))
                    H = np.zeros((3, 9))
                    H[0:3, 0:3] = np.eye(3)
                    H[0:3, 6:9] = -R01.T
                    rot = np.sqrt(np.sum(flow_r[j] ** 2))
                    Rm = flow_cov[j] + np.eye(3) * (flow_floor**2 + (flow_scale_error * rot) ** 2)
                    R, b, P, used, d2 = _update(R, b, P, y, H, Rm, flow_gate, 9)
                    if used:
                        n_flow_used += 1
                        rejected_run = 0
                    else:
                        n_flow_rejected += 1
                        rejected_run += 1
                        if rejected_run >= recover_after:
                            for i in range(3, 6):
                                P[i, i] += recover_bias**2
                            rejected_run = 0
                clone_on = False
                P[6:9, :] = 0.0
                P[:, 6:9] = 0.0
                j += 1
            else:
                R_clone = R.copy()
                P[6:9, :] = P[0:3, :]
                P[:, 6:9] = P[:, 0:3]
                P[6:9, 6:9] = P[0:3, 0:3]
                clone_on = True
        # Remaining part of the step.
        dt = (tb - t_cur) * 1e-9
        if dt > 0:
            wa = w_a + (w_b - w_a) * ((t_cur - ta) / span)
            R, P = _propagate(R, b, P, wa, w_b, dt, q_ang, q_bias, clone_on, S)
        # Gravity from the accelerometer, when the body is close to unaccelerated.
        if use_accel:
            acc_sum += accel[k + 1]
            acc_n += 1
        if use_accel and acc_n >= accel_every:
            f = acc_sum / acc_n
            acc_sum[:] = 0.0
            acc_n = 0
            fn = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
            wn = np.sqrt(np.sum((w_b - b) ** 2))
            if abs(fn - GRAVITY) < accel_gate_g * GRAVITY and wn < accel_gate_rate:
                h = R.T @ np.array([0.0, 0.0, 1.0])
                y = f / fn - h
                H = np.zeros((3, 9))
                H[0:3, 0:3] = _skew(h)
                Rm = np.eye(3) * accel_sigma**2
                R, b, P, used, d2 = _update(R, b, P, y, H, Rm, 1e9, 9)
                n_accel_used += 1
        Rs[k + 1] = R
        bs[k + 1] = b
        Ps[k + 1] = P[0:6, 0:6]
    return Rs, bs, Ps, n_flow_used, n_flow_rejected, n_accel_used


@dataclass
class FilterOutput:
    R: np.ndarray  # (n, 3, 3) body -> world
    bias: np.ndarray  # (n, 3)
    P: np.ndarray  # (n, 6, 6) covariance of (dtheta, db)
    flow_used: int
    flow_rejected: int
    accel_used: int


def run_filter(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R0: np.ndarray, b0: np.ndarray,
               P0: np.ndarray, noise: GyroNoise, config: FilterConfig, flow: dict | None = None) -> FilterOutput:
    """Run the ESKF over the record. ``flow``: t0_ns, t1_ns, rotvec (n,3), cov (n,3,3), ok (n,) on the IMU clock."""
    if flow is None or not config.use_flow:
        flow = {"t0_ns": np.zeros(0, np.int64), "t1_ns": np.zeros(0, np.int64), "rotvec": np.zeros((0, 3)),
                "cov": np.zeros((0, 3, 3)), "ok": np.zeros(0, bool)}
    order = np.argsort(flow["t0_ns"], kind="stable")
    Rs, bs, Ps, fu, fr, au = _run(
        np.ascontiguousarray(t_ns, dtype=np.int64), np.ascontiguousarray(gyro, dtype=np.float64),
        np.ascontiguousarray(accel, dtype=np.float64), np.ascontiguousarray(R0, dtype=np.float64),
        np.ascontiguousarray(b0, dtype=np.float64), np.ascontiguousarray(P0, dtype=np.float64),
        float(noise.white**2), float(noise.bias_psd),
        np.ascontiguousarray(flow["t0_ns"][order], dtype=np.int64), np.ascontiguousarray(flow["t1_ns"][order], dtype=np.int64),
        np.ascontiguousarray(flow["rotvec"][order], dtype=np.float64), np.ascontiguousarray(flow["cov"][order], dtype=np.float64),
        np.ascontiguousarray(flow["ok"][order], dtype=np.bool_),
        bool(config.use_accel), bool(config.use_flow and len(order) > 0), float(config.accel_noise_rad),
        float(config.accel_gate_g), float(config.accel_gate_rate), float(config.flow_gate),
        max(int(round(config.accel_window_s / max(np.median(np.diff(t_ns)) * 1e-9, 1e-6))), 1),
        float(config.flow_scale_error), float(config.flow_floor_rad), int(config.recover_after),
        float(config.recover_bias_rad_s))
    return FilterOutput(Rs, bs, Ps, int(fu), int(fr), int(au))
