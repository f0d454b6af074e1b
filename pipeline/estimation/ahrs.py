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
from pipeline.estimation.eskf import FilterOutput, GyroNoise, _exp_jr_into, _log
from pipeline.so3 import rotvec_to_matrix as _exp
from pipeline.so3 import skew as _skew


@dataclass(frozen=True)
class AhrsConfig:
    """The velocity-aided AHRS's settings (SI)."""

    update_interval_s: float = 0.05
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
def _rows_F(A, B, C, D, X, out):
    """out = F X for F = [[A, 0, B, 0], [C, I, 0, D], [0, 0, I, 0], [0, 0, 0, I]] (3x3 blocks) and a
    12-column X: only the attitude and velocity rows change (about 1/8 of a dense product)."""
    ncol = X.shape[1]
    for c in range(ncol):
        for r in range(3):
            a = 0.0
            v = X[3 + r, c]
            for k in range(3):
                a += A[r, k] * X[k, c] + B[r, k] * X[6 + k, c]
                v += C[r, k] * X[k, c] + D[r, k] * X[9 + k, c]
            out[r, c] = a
            out[3 + r, c] = v
        for r in range(6, NX):
            out[r, c] = X[r, c]


@numba.njit(cache=True)
def _propagate(R, v, b, ba, P, w, f, dt, q_ang, q_vel, q_bias, q_abias, q_head, Phi, track_phi, S, W):
    """One IMU step of dt with the rate ``w`` and specific force ``f`` held over it: nominal (R, v) and
    the 12x12 covariance P <- F P F^T + Q, and Phi <- F Phi when tracked, with

        F = [[dR^T, 0, -Jr dt, 0], [-R [f]x dt, I, 0, -R dt], [0, 0, I, 0], [0, 0, 0, I]]

    applied block by block (a dense 12x12 product per sample cost 10x the rest of the filter).
    ``S`` (7, 3, 3) and ``W`` (2, 12, 12) are scratch: the loop allocates nothing."""
    dR, Jr, A, B, C, D = S[0], S[1], S[2], S[3], S[4], S[5]
    x = (w[0] - b[0]) * dt
    y = (w[1] - b[1]) * dt
    z = (w[2] - b[2]) * dt
    phi = S[6, 0]  # scratch row: no allocation per sample
    phi[0], phi[1], phi[2] = x, y, z
    _exp_jr_into(phi, dR, Jr)
    fx, fy, fz = f[0] - ba[0], f[1] - ba[1], f[2] - ba[2]
    # The specific force at mid-step in the world frame: R exp(phi / 2) f ~ R (f + phi x f / 2).
    mx = fx + 0.5 * (y * fz - z * fy)
    my = fy + 0.5 * (z * fx - x * fz)
    mz = fz + 0.5 * (x * fy - y * fx)
    for i in range(3):
        v[i] += (R[i, 0] * mx + R[i, 1] * my + R[i, 2] * mz - (GRAVITY if i == 2 else 0.0)) * dt
    for r in range(3):
        # R [f]x: column c of [f]x is f x e_c.
        C[r, 0] = -(R[r, 1] * fz - R[r, 2] * fy) * dt
        C[r, 1] = -(R[r, 2] * fx - R[r, 0] * fz) * dt
        C[r, 2] = -(R[r, 0] * fy - R[r, 1] * fx) * dt
        for c in range(3):
            A[r, c] = dR[c, r]
            B[r, c] = -Jr[r, c] * dt
            D[r, c] = -R[r, c] * dt
    FP, Pn = W[0], W[1]
    _rows_F(A, B, C, D, P, FP)
    _rows_F(A, B, C, D, FP.T, Pn)  # (F (F P)^T) = F P^T F^T = F P F^T (P symmetric)
    if track_phi:
        _rows_F(A, B, C, D, Phi, FP)
        Phi[:, :] = FP
    # New attitude.
    for r in range(3):
        r0 = R[r, 0] * dR[0, 0] + R[r, 1] * dR[1, 0] + R[r, 2] * dR[2, 0]
        r1 = R[r, 0] * dR[0, 1] + R[r, 1] * dR[1, 1] + R[r, 2] * dR[2, 1]
        r2 = R[r, 0] * dR[0, 2] + R[r, 1] * dR[1, 2] + R[r, 2] * dR[2, 2]
        R[r, 0], R[r, 1], R[r, 2] = r0, r1, r2
    # Heading noise about the world vertical (u = R^T e_z in body axes): the velocity bound's
    # heading information holds only as far as the true velocity is near zero.
    for r in range(3):
        for c in range(3):
            Pn[r, c] += q_head * dt * R[2, r] * R[2, c]
    for i in range(3):
        Pn[i, i] += q_ang * dt
        Pn[3 + i, 3 + i] += q_vel * dt
        Pn[6 + i, 6 + i] += q_bias * dt
        Pn[9 + i, 9 + i] += q_abias * dt
    for r in range(NX):
        for c in range(r, NX):
            val = 0.5 * (Pn[r, c] + Pn[c, r])
            P[r, c] = val
            P[c, r] = val


@numba.njit(cache=True)
def _update(R, v, b, ba, P, y, H, Rm, consider, no_heading):
    """Kalman update for a 3-row measurement linear in the error state; the error is folded into the
    nominal state (reset). Joseph form for the covariance (the zero-velocity updates are sharp)."""
    PHt = P @ H.T
    S = H @ PHt + Rm
    K = PHt @ np.linalg.inv(S)
    if no_heading:
        # No heading from this measurement: the gain's part about the world vertical (u = R^T e_z,
        # body axes) is removed for the attitude and the gyro bias; Joseph's form keeps P right.
        u = R[2, :]
        for c in range(K.shape[1]):
            pa = u[0] * K[0, c] + u[1] * K[1, c] + u[2] * K[2, c]
            pb = u[0] * K[6, c] + u[1] * K[7, c] + u[2] * K[8, c]
            for i in range(3):
                K[i, c] -= pa * u[i]
                K[6 + i, c] -= pb * u[i]
    if consider:
        # Schmidt-Kalman: the accelerometer bias is a "consider" state, never estimated (no gain),
        # while its uncertainty stays in the covariance (Joseph form holds for any gain), so the tilt
        # never reads more certain than an accelerometer bias allows.
        K[9:12, :] = 0.0
    dx = K @ y
    R[:, :] = R @ _exp(dx[0:3])
    for i in range(3):
        v[i] += dx[3 + i]
        b[i] += dx[6 + i]
        ba[i] += dx[9 + i]
    IKH = np.eye(NX) - K @ H
    Pn = IKH @ P @ IKH.T + K @ Rm @ K.T
    for r in range(NX):
        for c in range(NX):
            P[r, c] = 0.5 * (Pn[r, c] + Pn[c, r])


@numba.njit(cache=True)
def _forward(t_ns, gyro, accel, R0, v0, b0, P0, q_ang, q_vel, q_bias, motion_q, rest, every, vel_var, zupt_var,
             q_white, adapt_on, adapt_time, adapt_cap, q_abias, consider, vel_sigma2, spectral, lp_time, q_head, no_heading):
    n = t_ns.shape[0]
    Rs = np.zeros((n, 3, 3))
    bs = np.zeros((n, 3))
    Ps = np.zeros((n, 6, 6))
    m_max = n // every + 2
    ep_idx = np.zeros(m_max, np.int64)
    ep_R = np.zeros((m_max, 3, 3))  # filtered at the epoch
    ep_v = np.zeros((m_max, 3))
    ep_b = np.zeros((m_max, 3))
    ep_ba = np.zeros((m_max, 3))
    ep_P = np.zeros((m_max, NX, NX))
    pr_R = np.zeros((m_max, 3, 3))  # predicted at the epoch (before its update)
    pr_v = np.zeros((m_max, 3))
    pr_b = np.zeros((m_max, 3))
    pr_ba = np.zeros((m_max, 3))
    pr_P = np.zeros((m_max, NX, NX))
    ep_Phi = np.zeros((m_max, NX, NX))  # transition from the previous epoch to this one
    R = R0.copy()
    v = v0.copy()
    b = b0.copy()
    P = P0.copy()
    ba = np.zeros(3)  # accelerometer bias
    Phi = np.eye(NX)
    S = np.zeros((7, 3, 3))
    W = np.zeros((2, NX, NX))
    H = np.zeros((3, NX))
    Hb = np.zeros((3, NX))
    for i in range(3):
        H[i, 3 + i] = 1.0
        Hb[i, 6 + i] = 1.0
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
            _propagate(R, v, b, ba, P, gyro[k + 1], accel[k + 1], dt, q_a, q_vel, q_bias, q_abias, q_head, Phi, True, S, W)
        gyr_sum += gyro[k + 1]
        rest_n += rest[k + 1]
        acc_n += 1
        if acc_n >= every or k + 1 == n - 1:
            m += 1
            ep_idx[m] = k + 1
            pr_R[m] = R
            pr_v[m] = v
            pr_b[m] = b
            pr_ba[m] = ba
            pr_P[m] = P
            ep_Phi[m] = Phi
            dtw = (t_ns[k + 1] - t_ns[k + 1 - acc_n]) * 1e-9
            if rest_n == acc_n:
                # At rest: the velocity is zero and the mean gyro reading is the bias (N^2 / T).
                _update(R, v, b, ba, P, -v, H, np.eye(3) * zupt_var, consider, no_heading)
                _update(R, v, b, ba, P, gyr_sum / acc_n - b, Hb, np.eye(3) * (q_white / max(dtw, 1e-6)), consider, False)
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
                _update(R, v, b, ba, P, -v, H, np.eye(3) * (base * scale), consider, no_heading)
                n_vel += 1
            ep_R[m] = R
            ep_v[m] = v
            ep_b[m] = b
            ep_ba[m] = ba
            ep_P[m] = P
            Phi[:, :] = np.eye(NX)
            gyr_sum[:] = 0.0
            rest_n = 0
            acc_n = 0
        Rs[k + 1] = R
        bs[k + 1] = b
        _att_bias_block(P, Ps[k + 1])
    m += 1
    return (Rs, bs, Ps, ep_idx[:m], ep_R[:m], ep_v[:m], ep_b[:m], ep_ba[:m], ep_P[:m], pr_R[:m], pr_v[:m],
            pr_b[:m], pr_ba[:m], pr_P[:m], ep_Phi[:m], scale_sum / max(n_vel, 1), scale_max, n_zupt, n_vel)


@numba.njit(cache=True)
def _rts(ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi):
    """Error-state RTS over the epochs: smoothed R, v, b, P at each epoch."""
    m = ep_R.shape[0]
    sR = ep_R.copy()
    sv = ep_v.copy()
    sb = ep_b.copy()
    sba = ep_ba.copy()
    sP = ep_P.copy()
    e = np.zeros(NX)
    for j in range(m - 2, -1, -1):
        # G = P_j Phi^T (P^-_{j+1})^-1 = (P^-_{j+1}^-1 Phi P_j)^T (both covariances symmetric).
        G = np.linalg.solve(pr_P[j + 1], ep_Phi[j + 1] @ ep_P[j]).T
        e[0:3] = _log(pr_R[j + 1].T @ sR[j + 1])
        e[3:6] = sv[j + 1] - pr_v[j + 1]
        e[6:9] = sb[j + 1] - pr_b[j + 1]
        e[9:12] = sba[j + 1] - pr_ba[j + 1]
        dx = G @ e
        sR[j] = ep_R[j] @ _exp(dx[0:3])
        sv[j] = ep_v[j] + dx[3:6]
        sb[j] = ep_b[j] + dx[6:9]
        sba[j] = ep_ba[j] + dx[9:12]
        Pn = ep_P[j] + G @ (sP[j + 1] - pr_P[j + 1]) @ G.T
        sP[j] = 0.5 * (Pn + Pn.T)
    return sR, sv, sb, sba, sP


@numba.njit(cache=True)
def _smoothed_samples(Rs_fwd, ep_idx, ep_R, pr_R, sR, sb, sP):
    """Full-rate smoothed attitude: the world-frame correction at each epoch (smoothed against the
    forward's filtered state there, and against its prediction at the next), interpolated linearly
    over the samples in between and applied on the left of the forward trajectory."""
    n = Rs_fwd.shape[0]
    R_out = np.zeros((n, 3, 3))
    b_out = np.zeros((n, 3))
    P_out = np.zeros((n, 6, 6))
    m = ep_idx.shape[0]
    R_out[0] = sR[0]
    dR = np.zeros((3, 3))
    Jr = np.zeros((3, 3))
    cw = np.zeros(3)
    for j in range(m - 1):
        i0 = ep_idx[j]
        i1 = ep_idx[j + 1]
        c0 = ep_R[j] @ _log(ep_R[j].T @ sR[j])  # world frame
        c1 = pr_R[j + 1] @ _log(pr_R[j + 1].T @ sR[j + 1])
        for i in range(i0, i1 + 1):
            lam = (i - i0) / max(i1 - i0, 1)
            if i == i1:
                R_out[i] = sR[j + 1]
            elif i == i0:
                R_out[i] = sR[j]
            else:
                for k in range(3):
                    cw[k] = (1.0 - lam) * c0[k] + lam * c1[k]
                _exp_jr_into(cw, dR, Jr)  # no allocation per sample
                for r in range(3):
                    for c in range(3):
                        R_out[i, r, c] = dR[r, 0] * Rs_fwd[i, 0, c] + dR[r, 1] * Rs_fwd[i, 1, c] + dR[r, 2] * Rs_fwd[i, 2, c]
            b_out[i] = (1.0 - lam) * sb[j] + lam * sb[j + 1]
            _att_bias_block(sP[j] if lam < 0.5 else sP[j + 1], P_out[i])
    return R_out, b_out, P_out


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
                   float(config.heading_noise**2) if heading else 0.0, not heading)
    (Rs, bs, Ps, ep_idx, ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi,
     s_mean, s_max, n_zupt, n_vel) = out
    fwd = FilterOutput(Rs, bs, Ps, 0, 0, int(n_vel), int(n_zupt), float(s_mean), 1.0, float(s_max), 1.0)
    smoothed = None
    if smooth:
        sR, _, sb, _, sP = _rts(ep_R, ep_v, ep_b, ep_ba, ep_P, pr_R, pr_v, pr_b, pr_ba, pr_P, ep_Phi)
        R_s, b_s, P_s = _smoothed_samples(Rs, ep_idx, ep_R, pr_R, sR, sb, sP)
        smoothed = FilterOutput(R_s, b_s, P_s, 0, 0, int(n_vel), int(n_zupt), float(s_mean), 1.0, float(s_max), 1.0)
    return AhrsResult(fwd, smoothed, float(s_mean), float(s_max), int(n_zupt), int(n_vel))

