"""Gyro + accelerometer attitude: a velocity-aided error-state Kalman filter and its RTS smoother.

Why velocity: the accelerometer measures the specific force f = R^T (a - g), never gravity alone. A
tilt error c rotates the integrated specific force, so the world-frame velocity integrated from it
drifts by g * c * t, while the true velocity of a handheld IMU, a vehicle or a MAV stays bounded.
Carrying the velocity as a state and telling the filter how large it can be (a pseudo-measurement
v = 0 with the motion's velocity spread while moving, a zero-velocity update at rest) extracts the
tilt from every accelerometer sample, however accelerated, with the acceleration integrated exactly
instead of gated out or treated as noise. This is the zero-velocity-aided INS of pedestrian navigation
(Foxlin 2005; Skog et al. 2010) reduced to what an IMU alone can observe, and the Kalman counterpart
of VQF's low-pass of the accelerometer in an almost-inertial frame (Laidig & Seel 2023): both rest on
the mean acceleration over seconds being zero.

State: R (body -> world, ENU), v (world) [m/s], b (gyro bias) [rad/s], ba (accelerometer bias)
[m/s^2]. Error state, 12: R_true = R exp([dtheta]x) (body frame), v_true = v + dv, b_true = b + db,
ba_true = ba + dba. Per IMU step of dt (a MEMS sample is the mean over the interval that ends at its
stamp, so sample k+1 is held over (t_k, t_k+1]),

    dtheta' = dR^T dtheta - Jr dt db,   dv' = dv - R [f]x dt dtheta - R dt dba,   db' = db,   dba' = dba,

with process noise N^2 dt on the angle (plus (k |w|)^2 dt: scale factor, misalignment and
g-sensitivity errors grow with the rotation), the accelerometer's white noise on the velocity and the
Allan bias terms on b. Updates every ``update_interval_s``: at rest (the motionless segments) v = 0
with ``zupt_sigma`` and the mean gyro reading = b; in motion v = 0 with ``velocity_sigma``, whose
correlation over ``velocity_corr_s`` is taken into account by scaling the variance by
2 velocity_corr_s / update_interval_s (the information of one independent look per correlation
time, spread over the updates). The velocity noise adapts to the velocity the filter finds: a
handheld IMU shaken fast or a MAV cruising has a larger low-frequency velocity power than the nominal
one, and is told so (the scale's mean and largest value and its cap are in metrics.json). Heading is
not observable from gravity, but a heading error rotates the velocity, which the bound reads as an
error: some heading information comes through, as far as the velocity is near zero; a heading noise
(``heading_noise``) keeps the filter from trusting it beyond that. The accelerometer's bias is a
Schmidt "consider" state (its uncertainty kept, never estimated).

The smoother is Rauch-Tung-Striebel on the error state at the update epochs (Rauch, Tung & Striebel,
AIAA J. 3(8), 1965, in the error-state form of e.g. Colomar, Nilsson & Haendel, IPIN 2012): with
G_j = P_j Phi_j^T (P_{j+1}^-)^-1, the correction at epoch j is G_j (x^s_{j+1} (-) x^-_{j+1}), its
covariance P_j + G_j (P^s_{j+1} - P^-_{j+1}) G_j^T. Between epochs the world-frame correction is
interpolated linearly onto the forward trajectory.

The loops are inherent (each step depends on the last) and run in numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.constants import GRAVITY
from pipeline.estimation.eskf import FilterOutput, GyroNoise, _exp_jr_into, _inv3, _log, _mm3, _mTm3, _mv3, _rotate_by


@dataclass(frozen=True)
class AhrsConfig:
    """The velocity-aided AHRS's settings (SI)."""

    # 0.1 s (the flow filter's gravity window): against 0.05 s, the same on BROAD (tilt RMSE to
    # 0.01 deg, mean ratio to offline VQF 1.038 against 1.041), EuRoC 1.605 against 1.634 deg, and
    # half the epochs (covariance propagation, updates and RTS steps are per epoch): 1.5x faster.
    update_interval_s: float = 0.1
    # The spread of the true velocity while moving [m/s] and its correlation time [s]: a handheld
    # IMU or a MAV in a room moves at a few tenths of a metre per second, seldom for long in one
    # direction. Adapted to the innovations (below), so this is a floor, not a guess of the flight.
    velocity_sigma: float = 0.1
    velocity_corr_s: float = 1.0
    zupt_sigma: float = 0.005  # velocity at rest [m/s] (tremor, the segment's edges)
    # Angle noise growing with the rotation rate [sqrt(s)]: q = (k |w|)^2 rad^2/s.
    gyro_motion_noise: float = 0.002
    accel_noise_density: float = 2e-3  # [m/s^2/sqrt(Hz)] when the noise model has none
    # The accelerometer's bias and scale errors, which no state here represents, as extra velocity noise.
    accel_error: float = 0.03  # [m/s^2], white over 1 s
    # Accelerometer bias: initial sigma [m/s^2] and random walk [m/s^3/sqrt(Hz)]. A bias reads as
    # tilt in any one orientation and is told apart only by the rotations in between. Estimated, it
    # made BROAD's translation trials 3-5x worse (small rotations, and the velocity bound cannot
    # separate the two), so by default it is a Schmidt "consider" state: not estimated, its
    # uncertainty kept in the covariance (the tilt is never more certain than the bias allows;
    # 0.03 m/s^2 ~ 0.18 deg, what BROAD's rests show between accelerometer and motion capture).
    accel_bias_sigma: float = 0.03
    accel_bias_walk: float = 1e-4
    accel_bias_consider: bool = True
    # The velocity noise follows the velocity itself: its low-frequency power (adapt_spectral: the
    # velocity low-passed over adapt_lowpass_s, squared) or its mean square, averaged over
    # adapt_time_s (exponentially, so a fast stretch is forgotten in a few of these), scales the
    # nominal variance, between 1 and adapt_cap (1e4: up to 100 times the nominal 0.1 m/s, a survey
    # flight's cruise; the cap keeps a filter started wrong listening to the bound).
    adaptive: bool = True
    adapt_time_s: float = 5.0
    adapt_cap: float = 1e4
    adapt_spectral: bool = True
    adapt_lowpass_s: float = 1.5
    # Whether the velocity updates may correct the heading. A heading error rotates the true
    # velocity, which the bound v ~ 0 then reads as an error: real information when the heading is
    # bad anyway (no motionless start, so the vertical gyro bias is unknown and the gyro heading
    # drifts by degrees a minute: EuRoC's smoothed tilt 0.57 deg with it, 1.45 without), spurious when
    # the gyro heading is good (a motionless start measured the bias: on the demo's survey at several
    # m/s it turned the heading 15 deg). "auto": only without a motionless start (run_ahrs's
    # ``still_start``). heading_noise [rad/sqrt(s)] about the world vertical applies when it is on.
    velocity_heading: str = "auto"  # auto | on | off
    heading_noise: float = 0.05


@dataclass
class AhrsResult:
    forward: FilterOutput
    smoothed: FilterOutput | None
    velocity_noise_scale_mean: float
    velocity_noise_scale_max: float
    zupt_updates: int
    velocity_updates: int


NX = 12  # error state: attitude, velocity, gyro bias, accelerometer bias


@numba.njit(cache=True)
def _att_bias_block(P9, out):
    """The (dtheta, db) 6x6 block of the 9x9 covariance (the flow filter's layout), into ``out``."""
    for r in range(3):
        for c in range(3):
            out[r, c] = P9[r, c]
            out[r, 3 + c] = P9[r, 6 + c]
            out[3 + r, c] = P9[6 + r, c]
            out[3 + r, 3 + c] = P9[6 + r, 6 + c]


@numba.njit(cache=True)
def _rows_F(A, B, C, E, D, X, out):
    """out = F X for F = [[A, 0, B, 0], [C, I, E, D], [0, 0, I, 0], [0, 0, 0, I]] (3x3 blocks) and a
    12-column X: only the attitude and velocity rows change (about 1/8 of a dense product)."""
    ncol = X.shape[1]
    for c in range(ncol):
        for r in range(3):
            a = 0.0
            v = X[3 + r, c]
            for k in range(3):
                a += A[r, k] * X[k, c] + B[r, k] * X[6 + k, c]
                v += C[r, k] * X[k, c] + E[r, k] * X[6 + k, c] + D[r, k] * X[9 + k, c]
            out[r, c] = a
            out[3 + r, c] = v
        for r in range(6, NX):
            out[r, c] = X[r, c]


@numba.njit(cache=True, inline="always")
def _advance(R, v, b, ba, gyro, accel, k, dt, q_a, R_e0, Bw, Ew, D, ep, dR, Jr, phi):
    """One IMU step of dt with the rate gyro[k] and the specific force accel[k] held over it: the
    nominal R and v, in place, and the step folded into the epoch's transition, so that the 12x12
    covariance is propagated once per epoch (``_flush``) instead of once per sample. Per step

        F = [[dR^T, 0, -Jr dt, 0], [-R [f]x dt, I, 0, -R dt], [0, 0, I, 0], [0, 0, 0, I]],

    and the composite over an epoch is [[A, 0, B, 0], [C, I, E, D], [0, 0, I, 0], [0, 0, 0, I]] with,
    in world-frame sums (R [f]x R^T = [R f]x), A = R^T R_e0, B = R^T Bw, Bw <- Bw - R_k+1 Jr dt,
    C = -[sum f_w dt]x R_e0 (ep[3:6]), E <- E - [f_w]x Bw dt, D <- D - R dt (f_w = R f).
    ep: [sum q dt, T, steps, sum f_w dt (3)]. Scalars and inlining: each numba array view or call
    argument costs atomic reference counting."""
    if ep[2] == 0.0:
        for r in range(3):
            for c in range(3):
                R_e0[r, c] = R[r, c]
    x = (gyro[k, 0] - b[0]) * dt
    y = (gyro[k, 1] - b[1]) * dt
    z = (gyro[k, 2] - b[2]) * dt
    phi[0], phi[1], phi[2] = x, y, z
    _exp_jr_into(phi, dR, Jr)
    fx, fy, fz = accel[k, 0] - ba[0], accel[k, 1] - ba[1], accel[k, 2] - ba[2]
    # The specific force at mid-step in the world frame: R exp(phi / 2) f ~ R (f + phi x f / 2).
    mx = fx + 0.5 * (y * fz - z * fy)
    my = fy + 0.5 * (z * fx - x * fz)
    mz = fz + 0.5 * (x * fy - y * fx)
    wx = R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz
    wy = R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz
    wz = R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz
    for i in range(3):
        v[i] += (R[i, 0] * mx + R[i, 1] * my + R[i, 2] * mz - (GRAVITY if i == 2 else 0.0)) * dt
    # E <- E - [f_w]x Bw dt (Bw before the step), D <- D - R dt (R before the step).
    for c in range(3):
        b0, b1, b2 = Bw[0, c], Bw[1, c], Bw[2, c]
        Ew[0, c] -= (wy * b2 - wz * b1) * dt
        Ew[1, c] -= (wz * b0 - wx * b2) * dt
        Ew[2, c] -= (wx * b1 - wy * b0) * dt
    for r in range(3):
        for c in range(3):
            D[r, c] -= R[r, c] * dt
    ep[3] += wx * dt
    ep[4] += wy * dt
    ep[5] += wz * dt
    # New attitude, then Bw <- Bw - R_k+1 Jr dt.
    for r in range(3):
        r0, r1, r2 = R[r, 0], R[r, 1], R[r, 2]
        R[r, 0] = r0 * dR[0, 0] + r1 * dR[1, 0] + r2 * dR[2, 0]
        R[r, 1] = r0 * dR[0, 1] + r1 * dR[1, 1] + r2 * dR[2, 1]
        R[r, 2] = r0 * dR[0, 2] + r1 * dR[1, 2] + r2 * dR[2, 2]
    for r in range(3):
        r0, r1, r2 = R[r, 0], R[r, 1], R[r, 2]
        for c in range(3):
            Bw[r, c] -= (r0 * Jr[0, c] + r1 * Jr[1, c] + r2 * Jr[2, c]) * dt
    ep[0] += q_a * dt
    ep[1] += dt
    ep[2] += 1.0


@numba.njit(cache=True)
def _flush(R, P, R_e0, Bw, Ew, D, ep, q_vel, q_bias, q_abias, q_head, Phi, S, W):
    """The epoch's transition (``_advance``) applied, P <- Phi P Phi^T + Q block by block, Phi kept
    (the RTS smoother's), and the epoch restarted. Q: the angle noise (exact: isotropic, unchanged by
    the rotations), the heading noise about world up (q_head T u u^T, u = R^T e_z: exact, each step's
    u carried to the epoch's end is the end's), the velocity and bias walks; the gyro-bias walk
    enters the attitude as its continuous integral (q_b [[T^3/3, -T^2/2], [-T^2/2, T]]). The angle
    noise's leak into the velocity within an epoch (~1e-9 of the velocity variance) is left out.
    ``Phi`` (5, 3, 3) receives the blocks A, B, C, E, D; ``S`` (6, 3, 3), ``W`` (2, 12, 12) are scratch."""
    A, B, C, T1 = S[0], S[1], S[2], S[3]
    _mTm3(R, R_e0, A)
    _mTm3(R, Bw, B)
    cx, cy, cz = ep[3], ep[4], ep[5]
    # C = -[c]x R_e0: row r of [c]x times R_e0.
    for j in range(3):
        e0, e1, e2 = R_e0[0, j], R_e0[1, j], R_e0[2, j]
        C[0, j] = -(-cz * e1 + cy * e2)
        C[1, j] = -(cz * e0 - cx * e2)
        C[2, j] = -(-cy * e0 + cx * e1)
    FP, Pn = W[0], W[1]
    _rows_F(A, B, C, Ew, D, P, FP)
    _rows_F(A, B, C, Ew, D, FP.T, Pn)  # F (F P)^T = F P F^T (P symmetric)
    T = ep[1]
    q_sum = ep[0]
    u0, u1, u2 = R[2, 0], R[2, 1], R[2, 2]
    u = (u0, u1, u2)
    for r in range(3):
        for c in range(3):
            Pn[r, c] += q_head * T * u[r] * u[c]
    qb_tt = q_bias * T * T * T / 3.0
    qb_tb = -0.5 * q_bias * T * T
    for i in range(3):
        Pn[i, i] += q_sum + qb_tt
        Pn[i, 6 + i] += qb_tb
        Pn[6 + i, i] += qb_tb
        Pn[3 + i, 3 + i] += q_vel * T
        Pn[6 + i, 6 + i] += q_bias * T
        Pn[9 + i, 9 + i] += q_abias * T
    for r in range(NX):
        for c in range(r, NX):
            val = 0.5 * (Pn[r, c] + Pn[c, r])
            P[r, c] = val
            P[c, r] = val
    # The epoch's Phi (for the smoother) as its blocks (A, B, C, E, D), then the accumulators restart.
    for r in range(3):
        for c in range(3):
            Phi[0, r, c] = A[r, c]
            Phi[1, r, c] = B[r, c]
            Phi[2, r, c] = C[r, c]
            Phi[3, r, c] = Ew[r, c]
            Phi[4, r, c] = D[r, c]
            Bw[r, c] = 0.0
            Ew[r, c] = 0.0
            D[r, c] = 0.0
    for i in range(6):
        ep[i] = 0.0


@numba.njit(cache=True)
def _update(R, v, b, ba, P, y, o, rm, consider, no_heading, K, X):
    """Kalman update for y = (state block at row ``o``, 3 rows) + noise rm I, written out (H selects
    the block): K = P H^T (H P H^T + rm I)^-1; the error folded into the nominal state (reset);
    Joseph's form for the covariance (the zero-velocity updates are sharp), valid for the modified
    gains below. ``K`` (12, 3) and ``X`` (12, 12) are scratch."""
    Sm = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            Sm[r, c] = P[o + r, o + c] + (rm if r == c else 0.0)
    Si = _inv3(Sm, np.empty((3, 3)))
    for r in range(NX):
        for c in range(3):
            K[r, c] = P[r, o] * Si[0, c] + P[r, o + 1] * Si[1, c] + P[r, o + 2] * Si[2, c]
    if no_heading:
        # No heading from this measurement: the gain's part about the world vertical (u = R^T e_z,
        # body axes) is removed for the attitude and the gyro bias; Joseph's form keeps P right.
        u = R[2, :]
        for c in range(3):
            pa = u[0] * K[0, c] + u[1] * K[1, c] + u[2] * K[2, c]
            pb = u[0] * K[6, c] + u[1] * K[7, c] + u[2] * K[8, c]
            for i in range(3):
                K[i, c] -= pa * u[i]
                K[6 + i, c] -= pb * u[i]
    if consider:
        # Schmidt-Kalman: the accelerometer bias is a "consider" state, never estimated (no gain),
        # while its uncertainty stays in the covariance (Joseph form holds for any gain), so the tilt
        # never reads more certain than an accelerometer bias allows.
        for i in range(9, 12):
            for c in range(3):
                K[i, c] = 0.0
    dx = np.empty(NX)
    for r in range(NX):
        dx[r] = K[r, 0] * y[0] + K[r, 1] * y[1] + K[r, 2] * y[2]
    _rotate_by(R, dx[0], dx[1], dx[2])
    for i in range(3):
        v[i] += dx[3 + i]
        b[i] += dx[6 + i]
        ba[i] += dx[9 + i]
    # Joseph: X = (I - K H) P = P - K P[o:o+3, :]; P' = X (I - K H)^T + rm K K^T.
    for r in range(NX):
        k0, k1, k2 = K[r, 0], K[r, 1], K[r, 2]
        for c in range(NX):
            X[r, c] = P[r, c] - (k0 * P[o, c] + k1 * P[o + 1, c] + k2 * P[o + 2, c])
    for r in range(NX):
        x0, x1, x2 = X[r, o], X[r, o + 1], X[r, o + 2]
        k0, k1, k2 = K[r, 0], K[r, 1], K[r, 2]
        for c in range(r, NX):
            val = X[r, c] - (x0 * K[c, 0] + x1 * K[c, 1] + x2 * K[c, 2]) + rm * (k0 * K[c, 0] + k1 * K[c, 1] + k2 * K[c, 2])
            P[r, c] = val
    for r in range(NX):
        for c in range(r):
            P[r, c] = P[c, r]


@numba.njit(cache=True, inline="always")
def _keep_state(m, R, v, b, ba, P, oR, ov, ob, oba, oP):
    """The state and covariance stored as epoch ``m`` of the output arrays (the RTS smoother's)."""
    oR[m] = R
    ov[m] = v
    ob[m] = b
    oba[m] = ba
    oP[m] = P


# fastmath (contraction, reassociation) on the per-sample loop: 7 % faster; results equal to ~1e-9 deg.
@numba.njit(cache=True, fastmath=True)
def _forward(t_ns, gyro, accel, R0, v0, b0, P0, q_ang, q_vel, q_bias, motion_q, rest, every, vel_var, zupt_var,
             q_white, adapt_on, adapt_time, adapt_cap, q_abias, consider, vel_sigma2, spectral, lp_time, q_head, no_heading,
             keep_epochs):
    n = t_ns.shape[0]
    # Every row is written (np.empty: zeroing the outputs cost as much as filling them). The
    # covariance is per epoch (it changes only at the epochs): sample k's is Ps[P_at[k]].
    Rs = np.empty((n, 3, 3))
    bs = np.empty((n, 3))
    m_max = n // every + 2
    Ps = np.empty((m_max, 6, 6))
    P_at = np.empty(n, np.int32)
    me = m_max if keep_epochs else 1  # the RTS smoother's epochs
    ep_idx = np.zeros(m_max, np.int64)
    ep_R = np.empty((me, 3, 3))  # filtered at the epoch
    ep_v = np.empty((me, 3))
    ep_b = np.empty((me, 3))
    ep_ba = np.empty((me, 3))
    ep_P = np.empty((me, NX, NX))
    pr_R = np.empty((me, 3, 3))  # predicted at the epoch (before its update)
    pr_v = np.empty((me, 3))
    pr_b = np.empty((me, 3))
    pr_ba = np.empty((me, 3))
    pr_P = np.empty((me, NX, NX))
    ep_Phi = np.empty((me, 5, 3, 3))  # transition from the previous epoch to this one: its blocks (_flush)
    R = R0.copy()
    v = v0.copy()
    b = b0.copy()
    P = P0.copy()
    ba = np.zeros(3)  # accelerometer bias
    Phi = np.zeros((5, 3, 3))
    S = np.zeros((6, 3, 3))
    W = np.zeros((2, NX, NX))
    K = np.zeros((NX, 3))
    X = np.zeros((NX, NX))
    R_e0 = np.eye(3)  # the epoch's accumulators (_advance)
    Bw = np.zeros((3, 3))
    Ew = np.zeros((3, 3))
    D = np.zeros((3, 3))
    ep = np.zeros(6)
    adR = np.zeros((3, 3))
    aJr = np.zeros((3, 3))
    aphi = np.zeros(3)
    y = np.zeros(3)
    ema = vel_var if spectral else vel_sigma2
    v_lp = np.zeros(3)
    scale_sum = 0.0
    scale_max = 1.0
    n_vel = 0
    n_zupt = 0
    gyr_sum = np.zeros(3)
    rest_n = 0
    acc_n = 0
    m = 0
    ep_idx[0] = 0
    ep_R[0] = R
    ep_v[0] = v
    ep_b[0] = b
    ep_P[0] = P
    Rs[0] = R
    bs[0] = b
    _att_bias_block(P, Ps[0])
    P_at[0] = 0
    for k in range(n - 1):
        dt = (t_ns[k + 1] - t_ns[k]) * 1e-9
        # A MEMS sample is the mean over the interval that ends at its stamp (the ADC's decimation
        # filter): sample k+1 is held over (t_k, t_k+1], as VQF and most AHRS integrate. The
        # trapezoid of two samples would put the attitude half a sample late (0.2-0.5 deg of tilt
        # error against motion capture on BROAD's fast rotations at 286 Hz).
        wx = gyro[k + 1, 0] - b[0]
        wy = gyro[k + 1, 1] - b[1]
        wz = gyro[k + 1, 2] - b[2]
        q_a = q_ang + motion_q * (wx * wx + wy * wy + wz * wz)
        if dt > 0:
            _advance(R, v, b, ba, gyro, accel, k + 1, dt, q_a, R_e0, Bw, Ew, D, ep, adR, aJr, aphi)
        for i in range(3):
            gyr_sum[i] += gyro[k + 1, i]
        rest_n += rest[k + 1]
        acc_n += 1
        if acc_n >= every or k + 1 == n - 1:
            if ep[2] > 0.0:
                _flush(R, P, R_e0, Bw, Ew, D, ep, q_vel, q_bias, q_abias, q_head, Phi, S, W)
            else:
                Phi[:, :, :] = 0.0
                for i in range(3):
                    Phi[0, i, i] = 1.0
            m += 1
            ep_idx[m] = k + 1
            if keep_epochs:
                _keep_state(m, R, v, b, ba, P, pr_R, pr_v, pr_b, pr_ba, pr_P)
                ep_Phi[m] = Phi
            dtw = (t_ns[k + 1] - t_ns[k + 1 - acc_n]) * 1e-9
            if rest_n == acc_n:
                # At rest: the velocity is zero and the mean gyro reading is the bias (N^2 / T).
                for i in range(3):
                    y[i] = -v[i]
                _update(R, v, b, ba, P, y, 3, zupt_var, consider, no_heading, K, X)
                for i in range(3):
                    y[i] = gyr_sum[i] / acc_n - b[i]
                _update(R, v, b, ba, P, y, 6, q_white / max(dtw, 1e-6), consider, False, K, X)
                n_zupt += 1
            else:
                base = vel_var / max(dtw, 1e-6)
                scale = 1.0
                if adapt_on:
                    # The velocity's spread is what the velocity has been: the exponentially
                    # weighted mean square of the estimate (per axis, over adapt_time_s) against the
                    # nominal spread, never below 1, never above the cap.
                    wl = min(dtw / lp_time, 1.0)
                    for i in range(3):
                        v_lp[i] += wl * (v[i] - v_lp[i])
                    wgt = min(dtw / adapt_time, 1.0)
                    if spectral:
                        # What bounds the tilt is the velocity's low-frequency power, S(0) = 2 sigma^2
                        # tau for a velocity of spread sigma and correlation tau: a fast shake of
                        # 1 m/s averages out as well as a slow drift of 0.1 m/s. Read from the
                        # velocity low-passed over lp_time W: var(v_lp) ~ S(0) / (2 W).
                        ms = (v_lp[0] * v_lp[0] + v_lp[1] * v_lp[1] + v_lp[2] * v_lp[2]) / 3.0 * 2.0 * lp_time
                        ema = (1.0 - wgt) * ema + wgt * ms
                        scale = min(max(1.0, ema / vel_var), adapt_cap)
                    else:
                        ema = (1.0 - wgt) * ema + wgt * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) / 3.0
                        scale = min(max(1.0, ema / vel_sigma2), adapt_cap)
                scale_sum += scale
                scale_max = max(scale_max, scale)
                for i in range(3):
                    y[i] = -v[i]
                _update(R, v, b, ba, P, y, 3, base * scale, consider, no_heading, K, X)
                n_vel += 1
            if keep_epochs:
                _keep_state(m, R, v, b, ba, P, ep_R, ep_v, ep_b, ep_ba, ep_P)
            _att_bias_block(P, Ps[m])
            for i in range(3):
                gyr_sum[i] = 0.0
            rest_n = 0
            acc_n = 0
        for r in range(3):
            for c in range(3):
                Rs[k + 1, r, c] = R[r, c]
            bs[k + 1, r] = b[r]
        P_at[k + 1] = m
    m += 1
    return (Rs, bs, Ps[:m], P_at, ep_idx[:m], ep_R[:m], ep_v[:m], ep_b[:m], ep_ba[:m], ep_P[:m], pr_R[:m], pr_v[:m],
            pr_b[:m], pr_ba[:m], pr_P[:m], ep_Phi[:m], scale_sum / max(n_vel, 1), scale_max, n_zupt, n_vel)


@numba.njit(cache=True, fastmath=True)
def _mm12(A, B, out, transpose_b):
    """out = A @ B (or A @ B^T) for NX x NX arrays: loops the compiler vectorises (a BLAS call per
    12x12 product costs more than the product)."""
    for i in range(NX):
        for j in range(NX):
            out[i, j] = 0.0
        for k in range(NX):
            a = A[i, k]
            if transpose_b:
                for j in range(NX):
                    out[i, j] += a * B[j, k]
            else:
                for j in range(NX):
                    out[i, j] += a * B[k, j]


@numba.njit(cache=True, fastmath=True)
def _chol_solve(A, B, X, L):
    """X = A^-1 B for a symmetric positive definite NX x NX A, by Cholesky (A = L L^T) and two
    triangular solves; ``L`` is scratch."""
    for j in range(NX):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        d = np.sqrt(max(s, 1e-300))
        L[j, j] = d
        for i in range(j + 1, NX):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    # Both triangular solves row by row over all NX right-hand sides at once (the inner loops run
    # along rows: vectorised).
    for i in range(NX):  # L Y = B
        for c in range(NX):
            X[i, c] = B[i, c]
        for k in range(i):
            f = L[i, k]
            for c in range(NX):
                X[i, c] -= f * X[k, c]
        inv = 1.0 / L[i, i]
        for c in range(NX):
            X[i, c] *= inv
    for i in range(NX - 1, -1, -1):  # L^T X = Y
        for k in range(i + 1, NX):
            f = L[k, i]
            for c in range(NX):
                X[i, c] -= f * X[k, c]
        inv = 1.0 / L[i, i]
        for c in range(NX):
            X[i, c] *= inv


@numba.njit(cache=True)
def _rts(ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi):
    """Error-state RTS over the epochs: smoothed R, v, b, P at each epoch. Written out with scratch
    arrays (the numpy form's solve and products allocated at every epoch)."""
    m = ep_R.shape[0]
    sR = ep_R.copy()
    sv = ep_v.copy()
    sb = ep_b.copy()
    sba = ep_ba.copy()
    sP = np.empty_like(ep_P)  # every epoch is written: the last is the forward's
    sP[m - 1] = ep_P[m - 1]
    e = np.zeros(NX)
    Z = np.empty((NX, NX))
    X = np.empty((NX, NX))
    L = np.zeros((NX, NX))
    G = np.empty((NX, NX))
    Dl = np.empty((NX, NX))
    Y = np.empty((NX, NX))
    T = np.empty((3, 3))
    dR = np.empty((3, 3))
    Jr = np.empty((3, 3))
    dx = np.empty(NX)
    for j in range(m - 2, -1, -1):
        # G = P_j Phi^T (P^-_{j+1})^-1 = (P^-_{j+1}^-1 Phi P_j)^T (both covariances symmetric).
        F = ep_Phi[j + 1]  # [[A, 0, B, 0], [C, I, E, D], [0, 0, I, 0], [0, 0, 0, I]] by its blocks
        _rows_F(F[0], F[1], F[2], F[3], F[4], ep_P[j], Z)
        _chol_solve(pr_P[j + 1], Z, X, L)
        for r in range(NX):
            for c in range(NX):
                G[r, c] = X[c, r]
        _mTm3(pr_R[j + 1], sR[j + 1], T)
        r3 = _log(T)
        for i in range(3):
            e[i] = r3[i]
            e[3 + i] = sv[j + 1, i] - pr_v[j + 1, i]
            e[6 + i] = sb[j + 1, i] - pr_b[j + 1, i]
            e[9 + i] = sba[j + 1, i] - pr_ba[j + 1, i]
        for r in range(NX):
            s = 0.0
            for c in range(NX):
                s += G[r, c] * e[c]
            dx[r] = s
        _exp_jr_into(dx[0:3], dR, Jr)
        _mm3(ep_R[j], dR, T)
        for r in range(3):
            for c in range(3):
                sR[j, r, c] = T[r, c]
            sv[j, r] = ep_v[j, r] + dx[3 + r]
            sb[j, r] = ep_b[j, r] + dx[6 + r]
            sba[j, r] = ep_ba[j, r] + dx[9 + r]
        for r in range(NX):
            for c in range(NX):
                Dl[r, c] = sP[j + 1, r, c] - pr_P[j + 1, r, c]
        _mm12(G, Dl, Y, False)
        _mm12(Y, G, Z, True)
        for r in range(NX):
            for c in range(r, NX):
                val = ep_P[j, r, c] + 0.5 * (Z[r, c] + Z[c, r])
                sP[j, r, c] = val
                sP[j, c, r] = val
    return sR, sv, sb, sba, sP


@numba.njit(cache=True)
def _smoothed_samples(Rs_fwd, ep_idx, ep_R, pr_R, sR, sb, sP):
    """Full-rate smoothed attitude: the world-frame correction at each epoch (smoothed against the
    forward's filtered state there, and against its prediction at the next), interpolated linearly
    over the samples in between and applied on the left of the forward trajectory. The covariance
    is the nearer epoch's: one (6, 6) per epoch and the index of each sample's."""
    n = Rs_fwd.shape[0]
    R_out = np.empty((n, 3, 3))
    b_out = np.empty((n, 3))
    m = ep_idx.shape[0]
    P_out = np.empty((m, 6, 6))
    P_at = np.empty(n, np.int32)
    for j in range(m):
        _att_bias_block(sP[j], P_out[j])
    for r in range(3):
        for c in range(3):
            R_out[0, r, c] = sR[0, r, c]
        b_out[0, r] = sb[0, r]
    P_at[0] = 0
    dR = np.zeros((3, 3))
    Jr = np.zeros((3, 3))
    T = np.zeros((3, 3))
    cw = np.zeros(3)
    c0 = np.zeros(3)
    c1 = np.zeros(3)
    for j in range(m - 1):
        i0 = ep_idx[j]
        i1 = ep_idx[j + 1]
        _mTm3(ep_R[j], sR[j], T)
        _mv3(ep_R[j], _log(T), c0)  # world frame
        _mTm3(pr_R[j + 1], sR[j + 1], T)
        _mv3(pr_R[j + 1], _log(T), c1)
        for i in range(i0 + 1, i1 + 1):
            lam = (i - i0) / max(i1 - i0, 1)
            if i == i1:
                for r in range(3):
                    for c in range(3):
                        R_out[i, r, c] = sR[j + 1, r, c]
            else:
                for k in range(3):
                    cw[k] = (1.0 - lam) * c0[k] + lam * c1[k]
                _exp_jr_into(cw, dR, Jr)  # no allocation per sample
                for r in range(3):
                    for c in range(3):
                        R_out[i, r, c] = dR[r, 0] * Rs_fwd[i, 0, c] + dR[r, 1] * Rs_fwd[i, 1, c] + dR[r, 2] * Rs_fwd[i, 2, c]
            for r in range(3):
                b_out[i, r] = (1.0 - lam) * sb[j, r] + lam * sb[j + 1, r]
            P_at[i] = j if lam < 0.5 else j + 1
    return R_out, b_out, P_out, P_at


def run_ahrs(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R0: np.ndarray, b0: np.ndarray,
             P0_att_bias: np.ndarray, noise: GyroNoise, rest: np.ndarray, config: AhrsConfig = AhrsConfig(),
             accel_noise_density: float | None = None, v0_sigma: float = 0.05, smooth: bool = True,
             still_start: bool = True) -> AhrsResult:
    """The velocity-aided AHRS over a record, forward and (``smooth``) RTS-smoothed.

    ``P0_att_bias``: the initial 6x6 covariance of (dtheta, db) (as for the flow filter); the velocity
    starts at zero with ``v0_sigma`` (0.05 m/s at a motionless start; larger for a start in motion).
    ``rest``: per-sample motionless mask (zero-velocity and zero-rate updates); ``still_start``: the
    record begins motionless (the gyro bias was measured there; AhrsConfig.velocity_heading)."""
    t_ns = np.ascontiguousarray(t_ns, dtype=np.int64)
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    every = max(int(round(config.update_interval_s / max(dt, 1e-6))), 1)
    P0 = np.zeros((NX, NX))
    P0[0:3, 0:3] = P0_att_bias[0:3, 0:3]
    P0[0:3, 6:9] = P0_att_bias[0:3, 3:6]
    P0[6:9, 0:3] = P0_att_bias[3:6, 0:3]
    P0[6:9, 6:9] = P0_att_bias[3:6, 3:6]
    P0[3:6, 3:6] = np.eye(3) * v0_sigma**2
    P0[9:12, 9:12] = np.eye(3) * config.accel_bias_sigma**2
    heading = config.velocity_heading == "on" or (config.velocity_heading == "auto" and not still_start)
    na = accel_noise_density if accel_noise_density else config.accel_noise_density
    q_vel = na**2 + config.accel_error**2
    vel_var = config.velocity_sigma**2 * 2.0 * config.velocity_corr_s  # [m^2/s^2 * s]
    out = _forward(t_ns, np.ascontiguousarray(gyro, dtype=np.float64), np.ascontiguousarray(accel, dtype=np.float64),
                   np.ascontiguousarray(R0, dtype=np.float64), np.zeros(3), np.ascontiguousarray(b0, dtype=np.float64),
                   P0, float(noise.white**2), float(q_vel), float(noise.bias_psd), float(config.gyro_motion_noise**2),
                   np.ascontiguousarray(rest, dtype=np.int64), every, float(vel_var), float(config.zupt_sigma**2),
                   float(noise.white**2), bool(config.adaptive), float(config.adapt_time_s), float(config.adapt_cap),
                   float(config.accel_bias_walk**2), bool(config.accel_bias_consider), float(config.velocity_sigma**2),
                   bool(config.adapt_spectral), float(config.adapt_lowpass_s),
                   float(config.heading_noise**2) if heading else 0.0, not heading, bool(smooth))
    (Rs, bs, Ps, P_at, ep_idx, ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi,
     s_mean, s_max, n_zupt, n_vel) = out
    fwd = FilterOutput(Rs, bs, Ps, 0, 0, int(n_vel), int(n_zupt), float(s_mean), 1.0, float(s_max), 1.0, P_at=P_at)
    smoothed = None
    if smooth:
        sR, _, sb, _, sP = _rts(ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi)
        R_s, b_s, P_s, P_s_at = _smoothed_samples(Rs, ep_idx, ep_R, pr_R, sR, sb, sP)
        smoothed = FilterOutput(R_s, b_s, P_s, 0, 0, int(n_vel), int(n_zupt), float(s_mean), 1.0, float(s_max), 1.0,
                                P_at=P_s_at)
    return AhrsResult(fwd, smoothed, float(s_mean), float(s_max), int(n_zupt), int(n_vel))

