"""Error-state Kalman filter for attitude and gyro bias, corrected by accelerometer gravity, by
zero-rate readings while motionless and by optical-flow relative rotations (pre-integrated).

Nominal state: quaternion q (body -> world, w x y z) and gyro bias b. Error state (right / body
frame): R_true = R exp([dtheta]x), b_true = b + db.

Flow pairs are relative-rotation measurements between two frame times, handled by pre-integration
(equivalent to stochastic cloning, without its numerical trap): while a pair [t0, t1] is open, the
filter integrates the bias Jacobian J and the gyro-noise covariance Sig of the predicted relative
rotation Rhat01, so that at t1

    y = log(Rhat01^T R_meas) = J db0 + w + n,      dtheta1 = Rhat01^T dtheta0 + J db0 + w,

and the update needs only Cov(dtheta0, db0) and Cov(db0) saved at t0. A clone of the whole attitude
error subtracts two nearly equal variances (absolute attitude, ~1e-4 rad^2) to form the innovation's
(~1e-9 rad^2); in float64 that drove the covariance indefinite on long flights with good flow.
Innovations are gated by a chi-square test. Gravity and zero-rate measurements made while a pair is
open wait until it closes (the specific force rotated into the body frame of that moment). Event
times are honoured exactly: an IMU step is split at a flow time (rates interpolated linearly).

Process noise comes from the Allan terms: N as angle random walk (var N^2 dt on the angle), K as bias
random walk (K^2 dt), and B as a Gauss-Markov bias of correlation time T whose short-term random-walk
strength 2 sigma_B^2 / T is added to K^2 (sigma_B = 0.664 B / 0.618, the GM whose ADEV peak equals B's
plateau); discretised with each step's own dt, so irregular sampling is handled.

Measurement noise: gravity's and the flow's nominal noise adapt to the innovations (covariance
matching, never below nominal; Huber down-weighting for single gravity outliers). Gravity is used
only when |f| is near g, the body turns slowly, and the specific force's world-frame direction is
steady over the last half second; its tilt information is floored (a consider-style bound for the
accelerometer bias and sustained accelerations no filter state represents).

The loop is inherent (each step depends on the last) and runs in numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.constants import GRAVITY

CHI2_3_999 = 16.266  # 99.9 % quantile of chi-square with 3 dof
CHI2_2_999 = 13.816  # with 2 dof (the gravity direction: a unit vector)
CHANGE_WINDOWS = 5  # gravity windows in the steadiness test's reference (0.5 s at 0.1-s windows)
HUBER_K = 2.0  # Huber's threshold on the normalised gravity innovation [sigma]


@dataclass(frozen=True)
class GyroNoise:
    """Continuous-time gyro noise for the filter (SI)."""

    white: float  # N [rad/s/sqrt(Hz)]
    rate_random_walk: float  # K [rad/s^2/sqrt(Hz)]
    bias_instability: float = 0.0  # B [rad/s]
    correlation_time_s: float = 100.0  # T of the GM bias
    # A warm-up drift seen during the flight's own still start, which a static calibration log (a
    # sensor at thermal equilibrium) cannot contain: extra bias random-walk PSD [rad^2/s^3].
    warmup_psd: float = 0.0
    # N while the vehicle moves (motor vibration; pipeline.calib.vibration), when larger than N at
    # rest: the angle noise of the steps outside the motionless segments. None: N everywhere.
    white_in_motion: float | None = None

    @property
    def white_moving(self) -> float:
        """The white noise the filter uses outside the motionless segments: N in motion, never below N."""
        return max(self.white, self.white_in_motion or 0.0)

    @property
    def allan_bias_psd(self) -> float:
        """Random-walk PSD of the bias from the Allan terms [rad^2/s^3]: K^2 plus the GM's 2 sigma^2 / T."""
        sigma = 0.664 * self.bias_instability / 0.618
        return self.rate_random_walk**2 + 2.0 * sigma**2 / max(self.correlation_time_s, 1e-3)

    @property
    def bias_psd(self) -> float:
        """The filter's bias random-walk PSD [rad^2/s^3]: the Allan terms plus any warm-up term."""
        return self.allan_bias_psd + self.warmup_psd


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
    gate_tilt_rate_only: bool = True  # the rate gate on the world-horizontal rate (roll and pitch) only
    # Gravity gives roll and pitch no better than this [rad], however many samples are averaged: an
    # accelerometer bias (a consumer part's zero-g offset after calibration, ~0.05-0.1 m/s^2) and
    # accelerations that last seconds are common to every update. The tilt covariance (world x, y) is
    # kept at or above it after each gravity update, as a Schmidt "consider" term would.
    accel_tilt_floor_rad: float = np.radians(0.4)
    accel_gate: float = CHI2_2_999
    # Largest angle between a window's specific-force direction in the world frame and the mean of
    # the last CHANGE_WINDOWS windows for gravity to be used [rad]: an acceleration beginning, ending
    # or turning moves it, gravity does not. 2 deg passes the vibration left in 0.1-s windows
    # (1-1.5 deg was tried: more consistent forward filter, fewer gravity updates, worse smoother).
    accel_change_gate_rad: float = np.radians(2.0)
    # The same test over a long baseline, the mean of the last accel_change_windows_long windows (3 s):
    # a slow manoeuvre (a multirotor pitching over at 2-5 deg/s, thrust along body z, so the specific
    # force turns with the body) moves the short mean by less than the vibration gate allows, while
    # its gravity updates pull the tilt a degree in a few seconds; over 3 s it has turned by more than
    # accel_change_gate_long_rad. The mean of 30 windows carries ~1/5 of one window's vibration; the
    # gate is widened by 3 sigma_b T, what the gyro bias's uncertainty lets gravity drift over the
    # baseline (a gravity-only AHRS with a drifting bias would refuse its gravity otherwise).
    # 0 turns the test off; the flow stage's AHRS prior (fuse.ahrs_attitude) uses it too.
    accel_change_windows_long: int = 30
    accel_change_gate_long_rad: float = np.radians(3.0)
    # Innovation-based adaptation of the measurement noise (covariance matching, Mehra 1972): the
    # normalised innovation squared per degree of freedom, averaged exponentially with these weights
    # (~20 gravity updates = 2 s, ~50 flow pairs = 2.5 s), scales the nominal noise when above 1.
    # Dynamic accelerations that pass the gates and flow errors beyond the fit's covariance then
    # weigh less, and the filter's covariance follows what the data show. Never below nominal.
    adaptive_noise: bool = True
    adapt_weight_accel: float = 0.05
    adapt_weight_flow: float = 0.02
    flow_gate: float = CHI2_3_999
    # The filter has no scale-factor state: a gyro scale error of this size makes its predicted
    # frame-to-frame rotation wrong in proportion to the rotation; added to the flow's covariance.
    # (As rate-proportional process noise instead, the flow kept the heading through a yaw spin but
    # gravity then pulled the tilt more: fused tilt 0.36 -> 0.65 deg on the simulated kinds.)
    # Per axis of the pair's rotation (sigma_i = e |r_i|: a yaw turn does not widen roll and pitch).
    # The scale fit's own residual once corrected (~0.05 % about the optical axis) was tried in its
    # place, earlier: 0.24 deg worse summed over five warm-up flights, the flow's own turn errors then
    # going into the heading. With a floor of 0.1 % it is better (flow_scale_error_axes).
    flow_scale_error: float = 0.005
    # The same per axis of the body (x, y, z), where the gyro's scale has been measured and removed
    # (fuse.gyro_scale_from_flow): what is left of it there (fuse.SCALE_RESIDUAL_FLOOR at least).
    # None: flow_scale_error on every axis.
    flow_scale_error_axes: tuple[float, float, float] | None = None
    # Floor on each flow pair's sigma: the pairs now reach 0.003-0.004 deg median error over textured
    # ground (0.005 held them back: nine simulated flights' fused RMSE summed 5.31 deg against 5.18
    # at 0.0025 and 5.17 with no floor).
    flow_floor_rad: float = np.radians(0.0025)
    # After this many consecutive rejected flow pairs, the bias covariance is widened by
    # recover_bias_rad_s so that an unmodelled bias change can be re-acquired instead of locking out.
    recover_after: int = 10
    recover_bias_rad_s: float = np.radians(0.2)
    # Zero-rate updates while the vehicle is motionless (a per-sample mask given to run_filter): the
    # gyro then reads its bias, so a bias that drifts on the ground is followed and yaw does not drift.
    use_zero_rate: bool = True
    # The camera as a tilt reference (the ground plane's normal over a keyframe baseline, when the
    # flow has it): its covariance plus this floor, gated at 99.9 % (2 dof).
    use_camera_tilt: bool = True
    camera_tilt_floor_rad: float = np.radians(0.1)
    camera_tilt_gate: float = CHI2_2_999
    # In motion, no gravity update within this time of an accepted camera tilt update: the specific
    # force's direction carries the accelerations, the ground's normal does not.
    camera_supersedes_gravity_s: float = 3.0
    # The camera's tilt updates correct the attitude and the gyro bias, not the accelerometer bias
    # (a Schmidt update: its gain rows zero). The tilt error a camera update finds is mostly what
    # accelerations made of gravity before it (the vehicle accelerating out of a hover before the
    # camera has parallax), which the tilt-bias correlation put into the bias: 0.07 m/s^2 on the
    # demo's first camera update, 0.35 deg of tilt in its gravity-only descent. Considered: nine
    # dynamics flights' fused summed 2.77 -> 2.59 deg, the demo 0.26 -> 0.22 deg.
    camera_tilt_considers_accel_bias: bool = True
    # The accelerometer's bias as a state (body frame): gravity measures the vertical plus the bias's
    # part across it (0.05 m/s^2 is 0.3 deg), the camera's ground normal measures the vertical alone,
    # and turns rotate the bias against gravity; so in flight the bias is learned and gravity then gives
    # the true vertical where the camera has none (a hover, the still start once smoothed). Prior sigma:
    # a consumer part's zero-g offset after factory calibration; walk: its slow thermal drift.
    estimate_accel_bias: bool = True
    accel_bias_sd: float = 0.1  # [m/s^2]
    accel_bias_walk: float = 1e-4  # [m/s^2/sqrt(s)]
    # Upper bound of the adaptive noise scale's running average (a variance factor): the average
    # forgets with adapt_weight_* per update and never passes this (Huber still down-weights single
    # outliers beyond it).
    adapt_cap: float = 25.0
    # A sustained acceleration (rotor drag in a gust, a long bank) is common to every gravity window it
    # spans, and taken for independent looks it moves the tilt and the accelerometer bias with the
    # weight of all of them. With accel_burst_s > 0, in motion each window's noise variance is
    # multiplied by the windows that passed the gates within about this correlation time [s] (a
    # count decaying with it): a burst then weighs about one look per correlation time. Off by
    # default: at 1 s on every flight it helped rotor drag in gusts (bench_fuse_dynamics, seeds 4-6:
    # drag_wind's fused / imu_only 0.24/0.31/0.37 -> 0.20/0.24/0.26) and cost every flight whose
    # accelerations are not sustained (the warm-up flights 1.23 -> 1.45 deg summed over five seeds; at
    # 10 fps coupled 0.281 -> 0.293 deg, its smoother no longer below it; 0.3-0.5 s the same trade).
    # estimate_all turns it on where gravity's bias disagrees with the camera's
    # (fuse.BURST_S_PER_WIDENING).
    accel_burst_s: float = 0.0

    @property
    def flow_scale_errors(self) -> tuple[float, float, float]:
        """The scale error each flow pair allows for per body axis: flow_scale_error_axes, or
        flow_scale_error on every axis."""
        return self.flow_scale_error_axes if self.flow_scale_error_axes is not None else (self.flow_scale_error,) * 3


@numba.njit(cache=True)
def _log(R):
    """The rotation vector of R (a new array; :func:`_log_into` writes into one)."""
    out = np.empty(3)
    _log_into(R, out)
    return out


@numba.njit(cache=True)
def _log_into(R, out):
    """_log written into ``out`` (no allocation)."""
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    th = np.arccos(c)
    s = 0.5 if th < 1e-7 else th / (2.0 * np.sin(th))
    out[0] = (R[2, 1] - R[1, 2]) * s
    out[1] = (R[0, 2] - R[2, 0]) * s
    out[2] = (R[1, 0] - R[0, 1]) * s


@numba.njit(cache=True)
def _mm3(A, B, out):
    """out = A @ B for 3x3 arrays, without a BLAS call or an allocation."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@numba.njit(cache=True)
def _mm3T(A, B, out):
    """out = A @ B.T for 3x3 arrays."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[c, 0] + A[r, 1] * B[c, 1] + A[r, 2] * B[c, 2]


@numba.njit(cache=True)
def _mTm3(A, B, out):
    """out = A.T @ B for 3x3 arrays."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[0, r] * B[0, c] + A[1, r] * B[1, c] + A[2, r] * B[2, c]


@numba.njit(cache=True)
def _mTv3(A, x, out):
    """out = A.T @ x for a 3x3 array and a 3-vector."""
    for r in range(3):
        out[r] = A[0, r] * x[0] + A[1, r] * x[1] + A[2, r] * x[2]


@numba.njit(cache=True)
def _mv3(A, x, out):
    """out = A @ x for a 3x3 array and a 3-vector."""
    for r in range(3):
        out[r] = A[r, 0] * x[0] + A[r, 1] * x[1] + A[r, 2] * x[2]


@numba.njit(cache=True)
def _gain_terms(P, H, Rm, C, Sy):
    """C = P H^T (nx, 3) and Sy = H C + Rm (3, 3), written out (a BLAS call per 3x3 product costs more
    than the product)."""
    nx = P.shape[0]
    for r in range(nx):
        for c in range(3):
            v = 0.0
            for k in range(nx):
                v += P[r, k] * H[c, k]
            C[r, c] = v
    for r in range(3):
        for c in range(3):
            v = Rm[r, c]
            for k in range(nx):
                v += H[r, k] * C[k, c]
            Sy[r, c] = v


@numba.njit(cache=True)
def _exp_jr_into(v, dR, Jr):
    """Rodrigues' exp and the right Jacobian of v, written into dR and Jr (no allocation)."""
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    a, bb = exp_coefficients(th2)
    if th2 < 1e-4:
        # Taylor series to th^8 (next terms < 1e-24 here), as exp_coefficients': an IMU step's
        # rotation is this small, and sqrt, sin and cos were a third of a gyro-only step's time.
        c = (1.0 - th2 / 20.0 * (1.0 - th2 / 42.0 * (1.0 - th2 / 72.0 * (1.0 - th2 / 110.0)))) / 6.0
    else:
        th = np.sqrt(th2)
        c = (th - np.sin(th)) / (th2 * th)
    x, y, z = v[0], v[1], v[2]
    K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))  # skew(v); K^2 = v v^T - th2 I
    for r in range(3):
        for col in range(3):
            k2 = v[r] * v[col] - (th2 if r == col else 0.0)
            eye = 1.0 if r == col else 0.0
            dR[r, col] = eye + a * K[r][col] + bb * k2
            Jr[r, col] = eye - bb * K[r][col] + c * k2


EPOCH_STEPS = 10  # the covariance is brought forward at least this often (IMU steps) without an event


@numba.njit(cache=True, inline="always")
def _advance(R, b, gyro, k, la, lb, dt, q_ang, R_e0, EB, ep, dR, Jr, phi):
    """One step of dt from rate w(la) to w(lb), w(l) = gyro[k] + (gyro[k+1] - gyro[k]) l (trapezoid):
    the nominal attitude, in place, and the step folded into the epoch's transition of the
    (dtheta, db) error, so that the covariance is propagated once per epoch (``_flush``), not once per
    sample. The composite of F = [[dR^T, -Jr dt], [0, I]] over the epoch's steps is [[A, EB], [0, I]]
    with A = R^T R_e0 (R_e0: the attitude when the epoch began, recorded here) and
    EB <- dR^T EB - Jr dt; the angle noise, isotropic, is unchanged by the rotations it goes through
    (A q I A^T = q I), so its sum ep[0] is exact too (ep[1]: the epoch's length, ep[2]: its steps).
    Scalars and inlining, no array views: in numba each view or array argument costs atomic
    reference counting, which was most of the filter's time."""
    if ep[2] == 0.0:
        for r in range(3):
            for c in range(3):
                R_e0[r, c] = R[r, c]
    for i in range(3):
        g0 = gyro[k, i]
        g1 = gyro[k + 1, i]
        phi[i] = (g0 + (g1 - g0) * (0.5 * (la + lb)) - b[i]) * dt
    _exp_jr_into(phi, dR, Jr)
    for r in range(3):
        r0, r1, r2 = R[r, 0], R[r, 1], R[r, 2]
        R[r, 0] = r0 * dR[0, 0] + r1 * dR[1, 0] + r2 * dR[2, 0]
        R[r, 1] = r0 * dR[0, 1] + r1 * dR[1, 1] + r2 * dR[2, 1]
        R[r, 2] = r0 * dR[0, 2] + r1 * dR[1, 2] + r2 * dR[2, 2]
    m00, m01, m02 = EB[0, 0], EB[0, 1], EB[0, 2]
    m10, m11, m12 = EB[1, 0], EB[1, 1], EB[1, 2]
    m20, m21, m22 = EB[2, 0], EB[2, 1], EB[2, 2]
    for r in range(3):
        d0, d1, d2 = dR[0, r], dR[1, r], dR[2, r]
        EB[r, 0] = d0 * m00 + d1 * m10 + d2 * m20 - Jr[r, 0] * dt
        EB[r, 1] = d0 * m01 + d1 * m11 + d2 * m21 - Jr[r, 1] * dt
        EB[r, 2] = d0 * m02 + d1 * m12 + d2 * m22 - Jr[r, 2] * dt
    ep[0] += q_ang * dt
    ep[1] += dt
    ep[2] += 1.0


@numba.njit(cache=True)
def _flush(P, R, R_e0, EB, ep, q_bias, q_abias, pre_on, J, Sig, S, L):
    """The epoch's transition applied to the covariance, P <- Phi P Phi^T + Q with
    Phi = [[A, EB, 0], [0, I, 0], [0, 0, I]], A = R^T R_e0, block by block (only the attitude rows
    change), and, while a flow pair is open (``pre_on``), to its pre-integrated bias Jacobian and
    noise, J <- A J + EB, Sig <- A Sig A^T + (sum q dt) I; then the epoch restarts. The gyro-bias
    walk q_b over the epoch's T enters as the continuous integral of its effect on the attitude
    (dtheta ~ -(T - t) db): Q = q_b [[T^3/3, -T^2/2], [-T^2/2, T]] (the per-step sum differs by
    O(dt/T) of a term ~1e-12 of P). ``S`` (8, 3, 3) and ``L`` (3, 3) are scratch."""
    if ep[2] == 0.0:
        return
    A, Bm, M, Nn, T1, T2 = S[3], EB, S[4], S[5], S[6], S[7]
    _mTm3(R, R_e0, A)
    # M = A Ptt + B Pbt ; N = A Ptb + B Pbb (Pbt = Ptb^T) ; L = A Pta + B Pba
    for r in range(3):
        for c in range(3):
            m = 0.0
            nn = 0.0
            ll = 0.0
            for k in range(3):
                m += A[r, k] * P[k, c] + Bm[r, k] * P[3 + k, c]
                nn += A[r, k] * P[k, 3 + c] + Bm[r, k] * P[3 + k, 3 + c]
                ll += A[r, k] * P[k, 6 + c] + Bm[r, k] * P[3 + k, 6 + c]
            M[r, c] = m
            Nn[r, c] = nn
            L[r, c] = ll
    q_sum, T = ep[0], ep[1]
    if pre_on:
        for r in range(3):
            for c in range(3):
                v = Bm[r, c]
                u = 0.0
                for k in range(3):
                    v += A[r, k] * J[k, c]
                    u += A[r, k] * Sig[k, c]
                T2[r, c] = v
                T1[r, c] = u
        for r in range(3):
            for c in range(3):
                J[r, c] = T2[r, c]
        for r in range(3):
            for c in range(r, 3):
                v = 0.0
                for k in range(3):
                    v += T1[r, k] * A[c, k]
                Sig[r, c] = v
                Sig[c, r] = v
            Sig[r, r] += q_sum
    # P'tt = M A^T + N B^T ; P'tb = N
    for r in range(3):
        for c in range(3):
            v = 0.0
            for k in range(3):
                v += M[r, k] * A[c, k] + Nn[r, k] * Bm[c, k]
            T1[r, c] = v
    qb_tt = q_bias * T * T * T / 3.0
    qb_tb = -0.5 * q_bias * T * T
    for r in range(3):
        for c in range(3):
            P[r, c] = 0.5 * (T1[r, c] + T1[c, r])  # kept symmetric
            P[r, 3 + c] = Nn[r, c]
            P[3 + c, r] = Nn[r, c]
            P[r, 6 + c] = L[r, c]
            P[6 + c, r] = L[r, c]
        P[r, r] += q_sum + qb_tt
        P[r, 3 + r] += qb_tb
        P[3 + r, r] += qb_tb
        P[3 + r, 3 + r] += q_bias * T
        P[6 + r, 6 + r] += q_abias * T
    for r in range(3):
        for c in range(3):
            EB[r, c] = 0.0
    ep[0] = 0.0
    ep[1] = 0.0
    ep[2] = 0.0


@numba.njit(cache=True)
def _inv3(A, out):
    """Inverse of a 3x3 matrix by its adjugate, into ``out`` (a LAPACK call costs more than this)."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    inv_det = 1.0 / det
    out[0, 0] = c00 * inv_det
    out[1, 0] = c01 * inv_det
    out[2, 0] = c02 * inv_det
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv_det
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv_det
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv_det
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv_det
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv_det
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv_det
    return out


@numba.njit(cache=True)
def _quad3(y, Si):
    """y^T Si y for a 3-vector."""
    v = 0.0
    for r in range(3):
        for c in range(3):
            v += y[r] * Si[r, c] * y[c]
    return v


@numba.njit(cache=True, inline="always")
def exp_coefficients(th2):
    """Rodrigues' sin(th) / th and (1 - cos th) / th^2 for th^2 = |v|^2: exp([v]x) = I + a [v]x + b [v]x^2.
    Taylor series to th^8 below th^2 = 1e-4 (terms beyond < 1e-24). _exp_jr_into, _rotate_by and the
    smoother's combination take them from here."""
    if th2 < 1e-4:
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0 * (1.0 - th2 / 42.0 * (1.0 - th2 / 72.0)))
        b = 0.5 * (1.0 - th2 / 12.0 * (1.0 - th2 / 30.0 * (1.0 - th2 / 56.0 * (1.0 - th2 / 90.0))))
        return a, b
    th = np.sqrt(th2)
    return np.sin(th) / th, (1.0 - np.cos(th)) / th2


@numba.njit(cache=True)
def _rotate_by(R, x, y, z):
    """R <- R exp([(x, y, z)]x), in place (an error-state correction folded into the attitude). Scalars,
    no scratch arrays: each update paid three allocations here (~35 ns each, 36 000 flow pairs and
    ~7000 gravity updates in 30 min). The same arithmetic as _exp_jr_into's exp and _mm3."""
    th2 = x * x + y * y + z * z
    a, bb = exp_coefficients(th2)
    d00 = 1.0 + a * 0.0 + bb * (x * x - th2)
    d11 = 1.0 + a * 0.0 + bb * (y * y - th2)
    d22 = 1.0 + a * 0.0 + bb * (z * z - th2)
    d01 = 0.0 + a * -z + bb * (x * y)
    d02 = 0.0 + a * y + bb * (x * z)
    d10 = 0.0 + a * z + bb * (y * x)
    d12 = 0.0 + a * -x + bb * (y * z)
    d20 = 0.0 + a * -y + bb * (z * x)
    d21 = 0.0 + a * x + bb * (z * y)
    for r in range(3):
        r0, r1, r2 = R[r, 0], R[r, 1], R[r, 2]
        R[r, 0] = r0 * d00 + r1 * d10 + r2 * d20
        R[r, 1] = r0 * d01 + r1 * d11 + r2 * d21
        R[r, 2] = r0 * d02 + r1 * d12 + r2 * d22


@numba.njit(cache=True)
def _vertical_measurement(R, R_meas, d, H):
    """A measured direction of world up ``d`` (body frame, when the attitude was ``R_meas``) carried
    into the current body frame, fb = R^T R_meas d, its prediction h = R^T e_z, and H's attitude
    block [h]x (the rest of H zeroed); returns (R^T R_meas, fb, h). Gravity's and the camera's."""
    Rrel, fb, h = np.empty((3, 3)), np.empty(3), np.empty(3)
    _vertical_measurement_into(R, R_meas, d, H, Rrel, fb, h)
    return Rrel, fb, h


@numba.njit(cache=True)
def _vertical_measurement_into(R, R_meas, d, H, Rrel, fb, h):
    """_vertical_measurement written into Rrel (3, 3), fb (3) and h (3)."""
    _mTm3(R, R_meas, Rrel)
    _mv3(Rrel, d, fb)
    for i in range(3):
        h[i] = R[2, i]
    H[:, :] = 0.0
    H[0, 1], H[0, 2], H[1, 0], H[1, 2], H[2, 0], H[2, 1] = -h[2], h[1], h[2], -h[0], -h[1], h[0]


@numba.njit(cache=True, inline="always")
def _correct(R, b, C, Si, y, K, n_est):
    """The gain's first ``n_est`` rows K = C Si (the others left as they are) and the state corrected
    by K y: the attitude rotated, both biases (``b``: gyro, accel) added to."""
    nx = C.shape[0]
    d0 = d1 = d2 = 0.0
    for r in range(n_est):
        for c in range(3):
            K[r, c] = C[r, 0] * Si[0, c] + C[r, 1] * Si[1, c] + C[r, 2] * Si[2, c]
        v = K[r, 0] * y[0] + K[r, 1] * y[1] + K[r, 2] * y[2]
        if r == 0:
            d0 = v
        elif r == 1:
            d1 = v
        elif r == 2:
            d2 = v
        else:
            b[r - 3] += v  # both biases (the states past n_est are considered: not corrected)
    _rotate_by(R, d0, d1, d2)


@numba.njit(cache=True)
def _apply(R, b, P, y, C, Sy, gate):
    """Kalman update given the innovation y, its covariance Sy and the state-innovation covariance C (9, 3):
    K = C Sy^-1, P <- P - K C^T (R, b, P in place, P kept symmetric); ``b`` holds both biases (gyro, accel);
    returns (used, d2). Rejected (nothing changed) when y^T Sy^-1 y > gate. In place, never returned:
    in numba every array reassigned in a loop costs reference counting at each iteration. Written out in loops: at 20 flow pairs a second, small BLAS/LAPACK calls
    cost more than the rest of the filter."""
    return _apply_into(R, b, P, y, C, Sy, gate, np.empty((3, 3)), np.empty((P.shape[0], 3)))


@numba.njit(cache=True)
def _apply_into(R, b, P, y, C, Sy, gate, Si, K):
    """_apply with its scratch (Si (3, 3), K (nx, 3)) given: the flow pairs' hot path allocates none."""
    _inv3(Sy, Si)
    d2 = _quad3(y, Si)
    if d2 > gate:
        return False, d2
    nx = P.shape[0]
    _correct(R, b, C, Si, y, K, nx)
    for r in range(nx):
        for c in range(r, nx):
            v = P[r, c] - (K[r, 0] * C[c, 0] + K[r, 1] * C[c, 1] + K[r, 2] * C[c, 2])
            w = P[c, r] - (K[c, 0] * C[r, 0] + K[c, 1] * C[r, 1] + K[c, 2] * C[r, 2])
            P[r, c] = 0.5 * (v + w)
            P[c, r] = P[r, c]
    return True, d2


@numba.njit(cache=True)
def _apply_estimating(R, b, P, y, C, Sy, gate, n_est):
    """As _apply, but only the first ``n_est`` states are corrected (a Schmidt update: the rest are
    considered, their gain rows zero): P <- P - K C^T - C K^T + K Sy K^T with K = [C_s Sy^-1; 0],
    which leaves the considered block alone and is exact for any gain. (_apply keeps the shorter
    P - K C^T, exact for the optimal gain only: it is the flow pairs' hot path.)"""
    Si = _inv3(Sy, np.empty((3, 3)))
    d2 = _quad3(y, Si)
    if d2 > gate:
        return False, d2
    nx = P.shape[0]
    K = np.zeros((nx, 3))
    _correct(R, b, C, Si, y, K, n_est)
    KS = np.empty((nx, 3))  # K Sy
    for r in range(nx):
        for c in range(3):
            KS[r, c] = K[r, 0] * Sy[0, c] + K[r, 1] * Sy[1, c] + K[r, 2] * Sy[2, c]
    for r in range(nx):
        for c in range(r, nx):
            v = P[r, c]
            for m in range(3):
                v += -K[r, m] * C[c, m] - C[r, m] * K[c, m] + KS[r, m] * K[c, m]
            P[r, c] = v
            P[c, r] = v
    return True, d2


@numba.njit(cache=True)
def _tilt_floor(R, P, floor2):
    """Raise the world-x/y (tilt) variance of the attitude error (body frame, P[0:3, 0:3] of any state
    size) to floor2 where it is below: P += R^T D R, D the shortfall of (R P R^T)'s first two
    diagonal terms. Written out (no allocation): the smoother applies it at every sample."""
    add0 = 0.0
    add1 = 0.0
    for w in range(2):
        v = 0.0  # (R P R^T)[w, w] = R[w, :] P R[w, :]^T
        for i in range(3):
            for j in range(3):
                v += R[w, i] * P[i, j] * R[w, j]
        if w == 0:
            add0 = max(floor2 - v, 0.0)
        else:
            add1 = max(floor2 - v, 0.0)
    if add0 > 0.0 or add1 > 0.0:
        for i in range(3):
            for j in range(3):
                P[i, j] += add0 * R[0, i] * R[0, j] + add1 * R[1, i] * R[1, j]
    return P


@numba.njit(cache=True)
def _adapt_noise(adapt, d2_nominal, dof, weight, huber_k, cap):
    """Noise scale (>= 1) for one update from the NIS computed with the nominal noise: the EMA of the
    per-dof NIS (``adapt[0]``, updated; each update's weight ``weight`` is also its decay, so the scale
    forgets a disturbance after ~1/weight updates), held at ``cap`` at most (a filter whose every
    innovation is large, a wrong start, must not learn to ignore the sensor that would pull it back),
    or with ``huber_k`` > 0 at least |r| / huber_k for a single innovation beyond huber_k sigma.
    ``adapt[1]``, ``adapt[2]``, ``adapt[3]`` accumulate the scales, the updates and the largest scale."""
    adapt[0] = min((1.0 - weight) * adapt[0] + weight * d2_nominal / dof, cap)
    scale = max(1.0, adapt[0])
    r = np.sqrt(d2_nominal / dof)
    if huber_k > 0.0 and r > huber_k and r / huber_k > scale:
        scale = r / huber_k
    adapt[1] += scale
    adapt[2] += 1.0
    adapt[3] = max(adapt[3], scale)
    return scale


@numba.njit(cache=True)
def _apply_camera_tilt(R, b, P, up, cov, R_meas, H, floor2, gate, n_est):
    """World up measured in the body frame by the camera (the ground's normal) when the attitude was
    ``R_meas``: rotated into the current body frame, H = [[up_b]x, 0], noise its covariance (rank 2,
    the radial direction carries no information) plus ``floor2`` I."""
    Rrel, fb, h = _vertical_measurement(R, R_meas, up, H)
    T = np.empty((3, 3))
    Rm = np.empty((3, 3))
    _mm3(Rrel, cov, T)
    _mm3T(T, Rrel, Rm)
    for i in range(3):
        Rm[i, i] += floor2
    C = np.empty((P.shape[0], 3))
    Sy = np.empty((3, 3))
    _gain_terms(P, H, Rm, C, Sy)
    return _apply_estimating(R, b, P, fb - h, C, Sy, gate, n_est)


@numba.njit(cache=True)
def _apply_pending(R, b, P, pend_zr, pend_w, zr_var, pend_acc, pend_f, R_pend, accel_sigma, H, tilt_floor2,
                   adapt, adapt_on, adapt_weight, accel_gate, adapt_cap, M3, V3, C9, K9):
    """The zero-rate and gravity measurements that waited for the open flow pair to close.
    ``adapt`` holds [EMA of the gravity NIS per dof, sum of scales, updates] (_adapt_noise).
    ``M3`` (4, 3, 3), ``V3`` (4, 3), ``C9``, ``K9`` (9, 3): scratch (a gravity window's update made a
    dozen small allocations, ~35 ns each)."""
    zr, S0, Si, Rrel = M3[0], M3[1], M3[2], M3[3]
    y, fb, h, u = V3[0], V3[1], V3[2], V3[3]
    if pend_zr:
        H[:, :] = 0.0
        for i in range(3):
            H[i, 3 + i] = 1.0
            for j in range(3):
                zr[i, j] = zr_var if i == j else 0.0
            y[i] = pend_w[i] - b[i]
        _gain_terms(P, H, zr, C9, S0)
        _apply_into(R, b, P, y, C9, S0, 1e9, Si, K9)
    used = False
    if pend_acc:
        # The specific force's direction, its accelerometer bias removed, in the current body frame.
        for i in range(3):
            u[i] = pend_f[i] - b[3 + i]
        fa_n = np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        for i in range(3):
            u[i] = u[i] / fa_n
        _vertical_measurement_into(R, R_pend, u, H, Rrel, fb, h)
        # A bias error dba left in f moves its direction by (I - u u^T) dba / |f| (in the body frame of
        # the measurement, rotated to now).
        for r in range(3):
            for c in range(3):
                v = Rrel[r, c]
                for k in range(3):
                    v -= Rrel[r, k] * u[k] * u[c]
                H[r, 6 + c] = v / fa_n
        for i in range(3):
            y[i] = fb[i] - h[i]
            for j in range(3):
                zr[i, j] = 0.0  # the gravity's noise is added below (S0's diagonal)
        _gain_terms(P, H, zr, C9, S0)
        scale = 1.0
        if adapt_on:
            for i in range(3):
                for j in range(3):
                    zr[i, j] = S0[i, j] + (accel_sigma**2 if i == j else 0.0)
            d2n = _quad3(y, _inv3(zr, Si))
            # Huber: an innovation beyond HUBER_K sigma is down-weighted in proportion (its noise
            # inflated by |r| / k), so the onset of an acceleration cannot kick the bias before the
            # average has caught up.
            scale = _adapt_noise(adapt, d2n, 2.0, adapt_weight, HUBER_K, adapt_cap)
        for i in range(3):
            S0[i, i] += scale * accel_sigma**2
        used, d2 = _apply_into(R, b, P, y, C9, S0, accel_gate, Si, K9)
        if used:
            _tilt_floor(R, P, tilt_floor2)
    return used


@numba.njit(cache=True)
def _apply_waiting(R, b, P, pend_zr, pend_w, zr_var, pend_acc, pend_f, R_pend, pend_cam, cam_f, cam_C, R_pend_cam,
                   accel_sigma, H, tilt_floor2, adapt, adapt_on, adapt_weight, accel_gate, adapt_cap, cam_floor2,
                   cam_gate, cam_n_est, counts, updates, k, t_now, last_cam, M3, V3, C9, K9, cam_rej, cam_i):
    """Every measurement that waited (zero rate, gravity, camera tilt), applied now that no flow pair
    is open; ``counts`` (zero rate, gravity used, camera used, camera rejected) and ``updates[k]`` are
    updated in place, and R, b, P, and ``cam_rej[cam_i]`` set where the gate refuses the camera
    event. Returns the time of the last camera tilt update."""
    if pend_acc or pend_zr:
        used = _apply_pending(R, b, P, pend_zr, pend_w, zr_var, pend_acc, pend_f, R_pend, accel_sigma, H,
                              tilt_floor2, adapt, adapt_on, adapt_weight, accel_gate, adapt_cap, M3, V3, C9, K9)
        counts[0] += pend_zr
        counts[1] += used
        updates[k] |= (1 if used else 0) | (4 if pend_zr else 0)
    if pend_cam:
        used, d2 = _apply_camera_tilt(R, b, P, cam_f, cam_C, R_pend_cam, H, cam_floor2, cam_gate, cam_n_est)
        counts[2] += used
        counts[3] += not used
        if not used:
            cam_rej[cam_i] = True
        if used:
            updates[k] |= 2
            last_cam = t_now
    return last_cam


@numba.njit(cache=True, nogil=True)  # nogil: the smoother runs its two passes on two threads
def _run(t_ns, gyro, accel, R0, b0, P0, q_ang, q_bias, q_abias, flow_t0, flow_t1, flow_r, flow_cov, flow_ok,
         use_accel, use_flow, accel_sigma, accel_gate_g, accel_gate_rate, flow_gate, accel_every,
         flow_scale_error, flow_floor, recover_after, recover_bias, still, q_white, tilt_floor2,
         adapt_on, adapt_w_accel, adapt_w_flow, accel_gate, accel_change_gate, adapt_cap, n_long, change_gate_long,
         long_span_s,
         cam_t, cam_up, cam_cov, cam_floor2, cam_gate, cam_hold_ns, tilt_rate_gate, cam_n_est, burst_decay,
         Rs, bs, Ps, bas, cam_rej):
    """``Rs`` (n, 3, 3), ``bs`` (n, 3), ``Ps`` (n, 6, 6), ``bas`` (n, 3), ``cam_rej`` (camera events,
    bool: the ones the gate refused): the outputs, allocated by the caller (run_filter) and every row
    written here. Ps holds the (attitude, gyro bias) block of the
    covariance (the accelerometer bias is a nuisance state) once per epoch: it changes only where
    _flush or an update runs, and sample k's is Ps[P_at[k]]; its pages beyond the epochs are never
    touched."""
    n = t_ns.shape[0]
    P_at = np.empty(n, np.int32)
    n_ep = 0
    dirty = False
    R = R0.copy()  # updated in place by _advance
    b = b0.copy()  # gyro bias (0:3) and accelerometer bias (3:6)
    P = P0.copy()
    pre_on = False
    R_clone = np.eye(3)
    J = np.zeros((3, 3))  # d(relative rotation error) / d(bias) since the pair opened
    Sig = np.zeros((3, 3))  # gyro-noise covariance of the relative rotation since the pair opened
    P0b = np.zeros((3, 3))  # Cov(attitude, bias) and Cov(bias) when the pair opened
    Pbb0 = np.zeros((3, 3))
    Pab0 = np.zeros((3, 3))  # Cov(accel bias, gyro bias) when the pair opened
    L = np.zeros((3, 3))
    m = flow_t0.shape[0]
    j = 0  # the flow pair being waited for (opened when pre_on)
    n_flow_used = 0
    n_flow_rejected = 0
    counts = np.zeros(4, np.int64)  # zero rate, gravity used, camera tilt used, camera tilt rejected
    rejected_run = 0
    acc_sum = np.zeros(3)
    gyr_sum = np.zeros(3)
    still_n = 0
    acc_n = 0
    # A gravity / zero-rate measurement made while a pair is open waits until the pair closes (the
    # pre-integration assumes no update in between); the specific force is then rotated into the
    # body frame of the moment it is applied.
    pend_acc = False
    pend_zr = False
    pend_f = np.zeros(3)
    pend_w = np.zeros(3)
    pend_zr_var = 0.0
    R_pend = np.eye(3)
    burst = 0.0  # gravity windows in motion within the correlation time (decaying count)
    pend_sigma = accel_sigma  # the pending gravity window's noise
    S = np.zeros((8, 3, 3))
    H = np.zeros((3, 9))
    adapt_acc = np.array([1.0, 0.0, 0.0, 1.0])  # EMA of NIS/dof, sum of scales, count (_adapt_noise)
    n_ring = max(CHANGE_WINDOWS, n_long)  # n_long: 0 (off) or at least CHANGE_WINDOWS
    fw_sum = np.zeros(3)
    fw_sum_long = np.zeros(3)
    fw_ring = np.zeros((n_ring, 3))  # the last windows' specific-force directions (world frame)
    ring_i = 0
    ring_n = 0
    cos_change_gate = np.cos(accel_change_gate)
    adapt_flow = np.array([1.0, 0.0, 0.0, 1.0])
    FT = np.zeros((3, 3))  # scratch for the flow update
    FJPJ = np.zeros((3, 3))
    FU = np.zeros((3, 3))
    FV = np.zeros((3, 3))
    FSi = np.zeros((3, 3))
    FS = np.zeros((3, 3))
    FC = np.zeros((9, 3))
    FSi2 = np.zeros((3, 3))  # _apply_into's scratch
    GM3 = np.zeros((4, 3, 3))  # _apply_pending's scratch
    GV3 = np.zeros((4, 3))
    GC9 = np.zeros((9, 3))
    GK9 = np.zeros((9, 3))
    FK = np.zeros((9, 3))
    FRm = np.zeros((3, 3))  # the pair's measurement noise
    fy = np.zeros(3)  # the pair's innovation
    facc = np.zeros(3)  # a gravity window's mean specific force
    cdR = np.zeros((3, 3))  # a camera tilt's rotation to the step's end
    cJr = np.zeros((3, 3))
    FR = np.zeros((3, 3))  # the predicted relative rotation, the measured one and their difference
    FM = np.zeros((3, 3))
    FD = np.zeros((3, 3))
    # The epoch's transition (_advance, _flush) and the rates at a step's split points.
    R_e0 = np.eye(3)
    EB = np.zeros((3, 3))
    ep = np.zeros(3)
    WA = np.zeros(3)
    WB = np.zeros(3)
    adR = np.zeros((3, 3))  # _advance's scratch
    aJr = np.zeros((3, 3))
    aphi = np.zeros(3)
    fw = np.zeros(3)
    ww = np.zeros(3)
    # Camera tilt measurements (world up in the body frame at cam_t) wait like gravity's.
    mc = cam_t.shape[0]
    ci = 0
    while ci < mc and cam_t[ci] < t_ns[0]:
        ci += 1
    pend_cam = False
    pend_ci = 0  # the waiting camera event's index
    cam_f = np.zeros(3)
    cam_C = np.zeros((3, 3))
    R_pend_cam = np.eye(3)
    last_cam = t_ns[0] - cam_hold_ns - 1  # time of the last camera tilt update
    updates = np.zeros(n, np.int8)  # per sample: 1 gravity, 2 camera tilt, 4 zero rate, 8 flow
    Rs[0] = R
    bs[0] = b[0:3]
    bas[0] = b[3:6]
    Ps[0] = P[0:6, 0:6]
    P_at[0] = 0
    for k in range(n - 1):
        ta = t_ns[k]
        tb = t_ns[k + 1]
        t_cur = ta
        span = float(tb - ta)
        while use_flow:
            if not pre_on:
                while j < m and (flow_t0[j] < t_cur or flow_t1[j] <= flow_t0[j]):
                    j += 1  # pairs that started before the record (or now, unusable)
            if j >= m:
                break
            t_evt = flow_t1[j] if pre_on else flow_t0[j]
            if t_evt > tb:
                break
            # Propagate exactly to the event, rates interpolated within the IMU step.
            dt = (t_evt - t_cur) * 1e-9
            if dt > 0:
                _advance(R, b, gyro, k, (t_cur - ta) / span, (t_evt - ta) / span, dt, q_ang[k + 1], R_e0, EB, ep,
                         adR, aJr, aphi)
            t_cur = t_evt
            # The covariance (and the open pair's J, Sig) brought to the event.
            _flush(P, R, R_e0, EB, ep, q_bias, q_abias, pre_on, J, Sig, S, L)
            dirty = True
            if pre_on:
                if flow_ok[j]:
                    # y = log(Rhat01^T R_meas) = J db0 + w + n; dtheta1 = Rhat01^T dtheta0 + J db0 + w.
                    _mTm3(R_clone, R, FR)
                    _exp_jr_into(flow_r[j], FM, FU)
                    _mTm3(FR, FM, FD)
                    _log_into(FD, fy)
                    for r in range(3):
                        for c in range(3):
                            FRm[r, c] = flow_cov[j, r, c]
                        FRm[r, r] += flow_floor**2 + (flow_scale_error[r] * flow_r[j, r]) ** 2
                    # T = J Pbb0; JPJ = T J^T; C = [R01^T P0b J^T + JPJ + Sig ; T^T] (Pbb0 symmetric).
                    _mm3(J, Pbb0, FT)
                    _mm3T(FT, J, FJPJ)
                    _mTm3(FR, P0b, FU)
                    _mm3T(FU, J, FV)
                    for r in range(3):
                        for c in range(3):
                            FC[r, c] = FV[r, c] + FJPJ[r, c] + Sig[r, c]
                            FC[3 + r, c] = FT[c, r]
                            # Cov(dba, y) = Cov(dba0, db0) J^T (the accelerometer bias is constant over the pair).
                            FC[6 + r, c] = Pab0[r, 0] * J[c, 0] + Pab0[r, 1] * J[c, 1] + Pab0[r, 2] * J[c, 2]
                    for r in range(3):
                        for c in range(3):
                            FS[r, c] = 0.5 * (FJPJ[r, c] + FJPJ[c, r] + Sig[r, c] + Sig[c, r]
                                              + FRm[r, c] + FRm[c, r])
                    if adapt_on:
                        d2n = _quad3(fy, _inv3(FS, FSi))
                        scale = _adapt_noise(adapt_flow, d2n, 3.0, adapt_w_flow, 0.0, adapt_cap)
                        for r in range(3):
                            for c in range(3):
                                FS[r, c] += (scale - 1.0) * FRm[r, c]
                    used, d2 = _apply_into(R, b, P, fy, FC, FS, flow_gate, FSi2, FK)
                    if used:
                        n_flow_used += 1
                        updates[k + 1] |= 8
                        rejected_run = 0
                    else:
                        n_flow_rejected += 1
                        rejected_run += 1
                        if rejected_run >= recover_after:
                            for i in range(3, 6):
                                P[i, i] += recover_bias**2
                            rejected_run = 0
                pre_on = False
                j += 1
                last_cam = _apply_waiting(
                    R, b, P, pend_zr, pend_w, pend_zr_var, pend_acc, pend_f, R_pend, pend_cam, cam_f, cam_C,
                    R_pend_cam, pend_sigma, H, tilt_floor2, adapt_acc, adapt_on, adapt_w_accel, accel_gate, adapt_cap,
                    cam_floor2, cam_gate, cam_n_est, counts, updates, k + 1, t_evt, last_cam, GM3, GV3, GC9, GK9, cam_rej, pend_ci)
                pend_acc = pend_zr = pend_cam = False
            else:
                R_clone[:, :] = R
                P0b[:, :] = P[0:3, 3:6]
                Pbb0[:, :] = P[3:6, 3:6]
                Pab0[:, :] = P[6:9, 3:6]
                J[:, :] = 0.0
                Sig[:, :] = 0.0
                pre_on = True
        # Remaining part of the step.
        dt = (tb - t_cur) * 1e-9
        if dt > 0:
            _advance(R, b, gyro, k, (t_cur - ta) / span, 1.0, dt, q_ang[k + 1], R_e0, EB, ep, adR, aJr, aphi)
        # Gravity from the accelerometer, when the body is close to unaccelerated; zero rate when still.
        if use_accel:
            for i in range(3):
                acc_sum[i] += accel[k + 1, i]
                gyr_sum[i] += gyro[k + 1, i]
            still_n += still[k + 1]
            acc_n += 1
        if use_accel and acc_n >= accel_every:
            for i in range(3):
                facc[i] = acc_sum[i] / acc_n
            if still_n == acc_n:
                # Motionless: the mean gyro reading over the window is the bias (white noise N^2 / T).
                dtw = (t_ns[k + 1] - t_ns[k + 1 - acc_n]) * 1e-9
                for i in range(3):
                    pend_w[i] = gyr_sum[i] / acc_n
                pend_zr_var = q_white / max(dtw, 1e-6)
                pend_zr = True
            fn = np.sqrt(facc[0] * facc[0] + facc[1] * facc[1] + facc[2] * facc[2])
            # The rate that matters is the tilt's (world x, y): a turn about the vertical (a yaw spin in
            # a hover) leaves gravity where it was, and it is what makes the accelerometer bias seen
            # (the bias turns with the body, gravity does not).
            for i in range(3):
                WA[i] = gyro[k + 1, i] - b[i]
            _mv3(R, WA, ww)
            wn = np.sqrt(ww[0] * ww[0] + ww[1] * ww[1]) if tilt_rate_gate else np.sqrt(WA[0] ** 2 + WA[1] ** 2 + WA[2] ** 2)
            # Gravity is fixed in the world: a specific-force direction that moved in the world frame
            # since the last window (the body's rotation taken out by the gyro) is an acceleration.
            for i in range(3):
                WA[i] = facc[i] / fn
            _mv3(R, WA, fw)
            # Against the mean of the last CHANGE_WINDOWS windows: a half-second baseline sees an
            # acceleration begin or end while the vibration left in each window averages down.
            # (fw_sum, fw_sum_long: running sums of the last CHANGE_WINDOWS and n_long directions.)
            nr = np.sqrt(fw_sum[0] * fw_sum[0] + fw_sum[1] * fw_sum[1] + fw_sum[2] * fw_sum[2])
            steady = ring_n >= CHANGE_WINDOWS and (fw[0] * fw_sum[0] + fw[1] * fw_sum[1] + fw[2] * fw_sum[2]) > cos_change_gate * nr
            if n_long > 0 and ring_n >= n_long:
                # Gravity, too, moves in the world frame as the attitude drifts with the gyro bias's
                # error: over the baseline by up to 3 sigma_b T, which the gate allows on top (nothing
                # for a bias held by the flow; degrees for a drifting bias without it, whose gravity
                # updates must not be refused).
                sb = np.sqrt(max(P[3, 3], P[4, 4], P[5, 5]))
                cos_long = np.cos(min(change_gate_long + 3.0 * sb * long_span_s, np.pi))
                nr = np.sqrt(fw_sum_long[0] ** 2 + fw_sum_long[1] ** 2 + fw_sum_long[2] ** 2)
                steady = steady and (fw[0] * fw_sum_long[0] + fw[1] * fw_sum_long[1]
                                     + fw[2] * fw_sum_long[2]) > cos_long * nr
            i_short = (ring_i - CHANGE_WINDOWS) % n_ring  # the directions leaving each window
            i_long = (ring_i - n_long) % n_ring
            for i in range(3):
                fw_sum[i] += fw[i] - (fw_ring[i_short, i] if ring_n >= CHANGE_WINDOWS else 0.0)
                fw_sum_long[i] += fw[i] - (fw_ring[i_long, i] if n_long > 0 and ring_n >= n_long else 0.0)
                fw_ring[ring_i, i] = fw[i]
            ring_i = (ring_i + 1) % n_ring
            ring_n += 1
            # In motion the camera's vertical, when it has one, supersedes the specific force's (which
            # carries every acceleration); at rest the specific force is gravity itself.
            camera_holds = still_n < acc_n and tb - last_cam <= cam_hold_ns
            if abs(fn - GRAVITY) < accel_gate_g * GRAVITY and wn < accel_gate_rate and steady and not camera_holds:
                pend_f[:] = facc  # the mean specific force: its bias is removed when it is applied
                R_pend[:, :] = R
                pend_acc = True
                pend_sigma = accel_sigma
                if still_n < acc_n:
                    # In motion: its variance times the windows of the burst (at rest the specific
                    # force is gravity itself, each window's noise its own).
                    burst += 1.0
                    pend_sigma = accel_sigma * np.sqrt(burst)
            burst *= burst_decay
            acc_sum[:] = 0.0
            gyr_sum[:] = 0.0
            still_n = 0
            acc_n = 0
        while ci < mc and cam_t[ci] <= tb:
            # Rotated from its instant to the step's end by the gyro (the two are < 1 step apart).
            hc = (tb - cam_t[ci]) * 1e-9
            for i in range(3):
                WB[i] = (gyro[k + 1, i] - b[i]) * hc
            _exp_jr_into(WB, cdR, cJr)
            _mTv3(cdR, cam_up[ci], cam_f)
            _mTm3(cdR, cam_cov[ci], cJr)
            _mm3(cJr, cdR, cam_C)
            R_pend_cam[:, :] = R
            pend_cam = True
            pend_ci = ci
            ci += 1
        if (not pre_on and (pend_acc or pend_zr or pend_cam)) or ep[2] >= EPOCH_STEPS:
            _flush(P, R, R_e0, EB, ep, q_bias, q_abias, pre_on, J, Sig, S, L)
            dirty = True
        if not pre_on and (pend_acc or pend_zr or pend_cam):
            last_cam = _apply_waiting(
                R, b, P, pend_zr, pend_w, pend_zr_var, pend_acc, pend_f, R_pend, pend_cam, cam_f, cam_C, R_pend_cam,
                pend_sigma, H, tilt_floor2, adapt_acc, adapt_on, adapt_w_accel, accel_gate, adapt_cap, cam_floor2,
                cam_gate, cam_n_est, counts, updates, k + 1, tb, last_cam, GM3, GV3, GC9, GK9, cam_rej, pend_ci)
            pend_acc = pend_zr = pend_cam = False
        for r in range(3):
            for c in range(3):
                Rs[k + 1, r, c] = R[r, c]
            bs[k + 1, r] = b[r]
            bas[k + 1, r] = b[3 + r]
        if dirty:
            n_ep += 1
            for r in range(6):
                for c in range(6):
                    Ps[n_ep, r, c] = P[r, c]
            dirty = False
        P_at[k + 1] = n_ep
    return (Rs, bs, Ps[:n_ep + 1], P_at, bas, n_flow_used, n_flow_rejected, counts[1], counts[0],
            adapt_acc[1] / adapt_acc[2] if adapt_acc[2] > 0 else 1.0,
            adapt_flow[1] / adapt_flow[2] if adapt_flow[2] > 0 else 1.0, adapt_acc[3], adapt_flow[3],
            counts[2], counts[3], updates, P.copy())


@dataclass
class FilterOutput:
    R: np.ndarray  # (n, 3, 3) body -> world
    bias: np.ndarray  # (n, 3)
    P: np.ndarray  # (n, 6, 6) covariance of (dtheta, db)
    flow_used: int
    flow_rejected: int
    accel_used: int
    zero_rate_used: int = 0
    accel_noise_scale: float = 1.0  # mean adaptive scale of the gravity noise over its updates
    flow_noise_scale: float = 1.0  # mean adaptive scale of the flow noise over its pairs
    accel_noise_scale_max: float = 1.0  # largest scale of the gravity noise
    flow_noise_scale_max: float = 1.0
    camera_tilt_used: int = 0  # tilt updates from the camera (the ground's normal)
    camera_tilt_rejected: int = 0
    updates: np.ndarray | None = None  # per sample: bit 1 gravity, 2 camera tilt, 4 zero rate, 8 flow
    accel_bias: np.ndarray | None = None  # (n, 3) the accelerometer bias estimate [m/s^2], body frame
    # When given, P holds one covariance per epoch and sample k's is P[P_at[k]] (the covariance changes
    # only where it is propagated or updated); None: P is per sample.
    P_at: np.ndarray | None = None
    # The whole state's (9, 9) covariance at the end (attitude, gyro bias, accelerometer bias).
    P_last: np.ndarray | None = None
    # The times of the camera tilt measurements the gate refused [ns, this pass's clock].
    camera_rejected_t_ns: np.ndarray | None = None

    def covariance(self, k: int) -> np.ndarray:
        """The (6, 6) covariance of sample k."""
        return self.P[k] if self.P_at is None else self.P[self.P_at[k]]

    def covariances(self, block: slice = slice(0, 6)) -> np.ndarray:
        """The per-sample covariances (n, s, s) of the state block ``block`` (default: all six)."""
        P = self.P[:, block, block]
        return P if self.P_at is None else P[self.P_at]


def run_filter(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R0: np.ndarray, b0: np.ndarray,
               P0: np.ndarray, noise: GyroNoise, config: FilterConfig, flow: dict | None = None,
               still: np.ndarray | None = None, accel_bias0: np.ndarray | None = None,
               accel_bias_cov0: np.ndarray | None = None) -> FilterOutput:
    """Run the ESKF over the record. ``flow``: t0_ns, t1_ns, rotvec (n,3), cov (n,3,3), ok (n,) on the IMU clock;
    ``still``: per-sample motionless mask (zero-rate updates where a whole accelerometer window is still);
    ``accel_bias0``, ``accel_bias_cov0``: the accelerometer bias's prior [m/s^2, body] (default zero and
    FilterConfig.accel_bias_sd)."""
    if 0 < config.accel_change_windows_long < CHANGE_WINDOWS:
        raise ValueError(f"accel_change_windows_long must be 0 or at least {CHANGE_WINDOWS}")
    if still is None or not config.use_zero_rate:
        still = np.zeros(t_ns.size, bool)
    if flow is None or not config.use_flow:
        flow = {"t0_ns": np.zeros(0, np.int64), "t1_ns": np.zeros(0, np.int64), "rotvec": np.zeros((0, 3)),
                "cov": np.zeros((0, 3, 3)), "ok": np.zeros(0, bool)}
    order = np.argsort(flow["t0_ns"], kind="stable")
    cam = camera_tilt_events(flow) if config.use_camera_tilt else None
    if cam is None:
        cam = (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    cam_rej = np.zeros(cam[0].size, np.bool_)
    # The angle noise of each step (the one ending at sample k): N at rest, N in motion elsewhere.
    q_step = np.full(t_ns.size, float(noise.white**2))
    q_step[~np.asarray(still, bool)] = float(noise.white_moving**2)
    # The accelerometer bias joins the state with its prior (uncorrelated with the rest), or is held
    # at its prior value (covariance and walk zero) when not estimated.
    P9 = np.zeros((9, 9))
    P9[0:6, 0:6] = P0
    est_ba = bool(config.estimate_accel_bias and config.use_accel)
    if est_ba:
        P9[6:9, 6:9] = np.eye(3) * config.accel_bias_sd**2 if accel_bias_cov0 is None else accel_bias_cov0
    b9 = np.concatenate([np.asarray(b0, dtype=np.float64), np.zeros(3) if accel_bias0 is None else accel_bias0])
    Rs, bs, Ps, P_at, bas, fu, fr, au, zu, sa, sf, ma, mf, cu, cr, upd, P_last = _run(
        np.ascontiguousarray(t_ns, dtype=np.int64), np.ascontiguousarray(gyro, dtype=np.float64),
        np.ascontiguousarray(accel, dtype=np.float64), np.ascontiguousarray(R0, dtype=np.float64),
        b9, P9, q_step, float(noise.bias_psd), float(config.accel_bias_walk**2 if est_ba else 0.0),
        np.ascontiguousarray(flow["t0_ns"][order], dtype=np.int64), np.ascontiguousarray(flow["t1_ns"][order], dtype=np.int64),
        np.ascontiguousarray(flow["rotvec"][order], dtype=np.float64), np.ascontiguousarray(flow["cov"][order], dtype=np.float64),
        np.ascontiguousarray(flow["ok"][order], dtype=np.bool_),
        bool(config.use_accel), bool(config.use_flow and len(order) > 0), float(config.accel_noise_rad),
        float(config.accel_gate_g), float(config.accel_gate_rate), float(config.flow_gate),
        max(int(round(config.accel_window_s / max(np.median(np.diff(t_ns)) * 1e-9, 1e-6))), 1),
        np.asarray(config.flow_scale_errors, dtype=np.float64), float(config.flow_floor_rad), int(config.recover_after),
        float(config.recover_bias_rad_s), np.ascontiguousarray(still, dtype=np.int64), float(noise.white**2),
        float(config.accel_tilt_floor_rad**2) if config.use_accel else 0.0, bool(config.adaptive_noise),
        float(config.adapt_weight_accel), float(config.adapt_weight_flow), float(config.accel_gate),
        float(config.accel_change_gate_rad), float(config.adapt_cap), int(config.accel_change_windows_long),
        float(config.accel_change_gate_long_rad), float(config.accel_change_windows_long * config.accel_window_s),
        np.ascontiguousarray(cam[0], dtype=np.int64), np.ascontiguousarray(cam[1], dtype=np.float64),
        np.ascontiguousarray(cam[2], dtype=np.float64), float(config.camera_tilt_floor_rad**2),
        float(config.camera_tilt_gate), int(config.camera_supersedes_gravity_s * 1e9),
        bool(config.gate_tilt_rate_only), 6 if config.camera_tilt_considers_accel_bias else 9,
        float(np.exp(-config.accel_window_s / config.accel_burst_s)) if config.accel_burst_s > 0 else 0.0,
        # numpy's np.empty, not numba's: numpy asks for transparent huge pages on large arrays, and the
        # covariance stack's first touch cost 5000 page faults (~12 ms, a tenth of the filter's time
        # on 30 min) in numba's allocation. np.empty, not zeros: every row used is written.
        np.empty((t_ns.size, 3, 3)), np.empty((t_ns.size, 3)), np.empty((t_ns.size, 6, 6)), np.empty((t_ns.size, 3)),
        cam_rej)
    return FilterOutput(Rs, bs, Ps, int(fu), int(fr), int(au), int(zu), float(sa), float(sf), float(ma), float(mf),
                        int(cu), int(cr), upd, bas, P_at, P_last, cam[0][cam_rej])


def camera_tilt_events(flow: dict | None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The camera's tilt measurements in a flow dict (keys ``up_t_ns``, ``up``, ``up_cov``), time-ordered."""
    if flow is None or "up_t_ns" not in flow or len(flow["up_t_ns"]) == 0:
        return None
    order = np.argsort(flow["up_t_ns"], kind="stable")
    return flow["up_t_ns"][order], flow["up"][order], flow["up_cov"][order]
