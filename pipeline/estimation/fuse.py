"""The comparison the product is about: gyro-only, AHRS (gyro + accel), fused (gyro + accel + flow),
initialised from the motionless start, with metrics against truth."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pipeline.calib.static_segments import static_segments
from pipeline.calib.vibration import gyro_white_in_motion
from pipeline.constants import GRAVITY
from pipeline.estimation.ahrs import AhrsConfig, run_ahrs
from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, run_filter
from pipeline.estimation.kinematics import KinematicAcceleration, kinematic_acceleration
from pipeline.estimation.smoother import align_heading, combine_two_filters, run_backward, run_forward_backward
from pipeline.so3 import scipy_rotation, integrate_gyro, interpolate_quaternions, quat_from_matrix, quat_to_matrix, shortest_arc, skew


#: The horizon [s] over which a warm-up drift seen during the still start sets the extra bias random
#: walk: q = rate^2 * WARMUP_TIME_S (the walk moves by the drift of that time). A random walk has too
#: much short-term freedom for a smooth drift: longer horizons let gravity errors move the bias (on
#: three simulated warm-up flights 8-15 s was best; 60 s doubled the fused error), shorter ones lag it.
WARMUP_TIME_S = 10.0

#: Initial tilt and bias sigma when the record starts in motion (no still start to read them from).
NO_STILL_TILT_DEG = 10.0
NO_STILL_BIAS_RAD_S = np.radians(2.0)
NO_STILL_VELOCITY_M_S = 1.0


#: Every estimator, in the order tables and plots show them: ours, then the peers (online, offline).
ESTIMATORS = ("imu_only", "ahrs", "ahrs_smoothed", "fused", "fused_smoothed", "vqf", "vqf_offline", "imufusion",
              "px4_ekf2")


@dataclass
class Initial:
    R0: np.ndarray
    bias: np.ndarray
    static_s: float
    heading_source: str
    notes: list[str] = field(default_factory=list)
    bias_rate: np.ndarray | None = None  # gyro bias drift during the still start [rad/s^2] (None: no still start)
    bias_rate_sigma: np.ndarray | None = None  # its 1-sigma from the white noise [rad/s^2]


def motionless_mask(t_ns: np.ndarray, segs) -> np.ndarray:
    """Per-sample mask of the motionless segments."""
    still = np.zeros(t_ns.size, bool)
    for sg in segs:
        still[sg.start:sg.stop] = True
    return still


def bias_drift_rate(t_ns: np.ndarray, gyro: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope of each gyro axis over a motionless span [rad/s^2] and its 1-sigma from
    the residual white noise: sigma_slope = sigma_res / sqrt(sum (t - mean t)^2)."""
    ts = (t_ns - t_ns[0]) * 1e-9
    ts = ts - ts.mean()
    sxx = float(np.sum(ts**2))
    g = gyro - gyro.mean(axis=0)
    slope = ts @ g / sxx
    res = g - ts[:, None] * slope[None, :]
    return slope, res.std(axis=0, ddof=2) / np.sqrt(sxx)


def warmup_bias_psd(init: Initial, noise: GyroNoise) -> tuple[float, str | None]:
    """Extra bias random-walk PSD [rad^2/s^3] for a warm-up drift seen at the still start.

    A drift is taken as real when its slope is over 4 sigma of the white noise and the change it
    makes over the still start is over 3 sigma of what the Allan bias terms allow there. It is then
    assumed to go on for WARMUP_TIME_S: a random walk reaching rate * WARMUP_TIME_S in that time has
    the PSD rate^2 * WARMUP_TIME_S."""
    if init.bias_rate is None or init.static_s <= 0:
        return 0.0, None
    rate = np.abs(init.bias_rate)
    allowed = 3.0 * np.sqrt(noise.allan_bias_psd * init.static_s)
    real = (rate > 4.0 * init.bias_rate_sigma) & (rate * init.static_s > allowed)
    if not real.any():
        return 0.0, None
    r = float(rate[real].max())
    psd = r**2 * WARMUP_TIME_S
    note = (f"gyro bias drifting during the still start ({np.degrees(r) * 60:.2f} deg/s per minute): a warm-up "
            f"the noise model cannot contain; bias random walk raised from {np.sqrt(noise.allan_bias_psd):.2e} to "
            f"{np.sqrt(noise.allan_bias_psd + psd):.2e} rad/s/sqrt(s)")
    return psd, note


def initialise(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, truth_q0: np.ndarray | None,
               segs=None, accel_bias: np.ndarray | None = None) -> Initial:
    """Bias, roll and pitch from the motionless start; heading from the first truth sample if any.
    ``accel_bias`` [m/s^2, body] is taken from the still start's specific force before levelling."""
    segs = static_segments(t_ns, gyro, accel, min_duration_s=2.0) if segs is None else segs
    notes = []
    if segs and segs[0].start == 0:
        sl = slice(segs[0].start, segs[0].stop)
        static_s = segs[0].samples / (1e9 / np.median(np.diff(t_ns)))
    else:
        n = int(np.searchsorted(t_ns, t_ns[0] + 1_000_000_000))
        sl = slice(0, max(n, 2))
        static_s = 0.0
        notes.append("no motionless start: bias 0, roll/pitch from the first second's accelerometer taken into "
                     "the first sample's axes by the gyro (accelerations average out only roughly)")
    bias = gyro[sl].mean(axis=0) if static_s > 0 else np.zeros(3)
    if static_s > 0:
        f = accel[sl].mean(axis=0)
    else:
        # In motion the body turns during the second: each sample's specific force is rotated into
        # the first sample's axes by the gyro before averaging (a plain mean of a body spinning at
        # 2 rad/s points anywhere: 58 deg of initial tilt error on a re-mounted BROAD trial).
        R_0k = quat_to_matrix(integrate_gyro(np.array([1.0, 0.0, 0.0, 0.0]), t_ns[sl], gyro[sl]))
        f = np.einsum("nij,nj->i", R_0k, accel[sl]) / R_0k.shape[0]
    if accel_bias is not None:
        f = f - accel_bias
    up_b = f / np.linalg.norm(f)
    R_tilt = shortest_arc(np.array([0.0, 0.0, 1.0]), up_b)  # body up -> world up, yaw arbitrary
    if truth_q0 is not None:
        Rotation = scipy_rotation()
        # The rotation about world up that best takes R_tilt onto the truth (not Euler yaw angles,
        # which are undefined for an IMU mounted x up: EuRoC's, at gimbal lock in ZYX).
        dR = Rotation.from_quat(truth_q0, scalar_first=True).as_matrix() @ R_tilt.T
        yaw = np.arctan2(dR[1, 0] - dR[0, 1], dR[0, 0] + dR[1, 1])
        R0 = Rotation.from_euler("z", yaw).as_matrix() @ R_tilt
        heading = "first ground-truth sample"
    else:
        R0 = R_tilt
        heading = "zero (no ground truth)"
    rate, rate_sigma = bias_drift_rate(t_ns[sl], gyro[sl]) if static_s > 0 else (None, None)
    return Initial(R0, bias, static_s, heading, notes, rate, rate_sigma)


def _end_covariance(R_end: np.ndarray, tilt_var: float, yaw_var: float, bias_P: np.ndarray) -> np.ndarray:
    """The (6, 6) prior of a backward pass: tilt_var about world x and y, yaw_var about world up
    (into body axes), bias_P for the gyro bias."""
    P = np.zeros((6, 6))
    P[0:3, 0:3] = R_end.T @ np.diag([tilt_var, tilt_var, yaw_var]) @ R_end  # world -> body
    P[3:6, 3:6] = bias_P
    return P


END_HEADING_SD_RAD = np.radians(10.0)  # a backward prior's heading widening (final_prior)


def motionless_end_prior(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R_near: np.ndarray,
                         noise: GyroNoise, segs, accel_bias: np.ndarray | None = None,
                         yaw_var: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The backward filter's prior at the last sample from a motionless end (None without one): the
    gyro's mean there for its bias, the specific force's (less ``accel_bias``) for roll and pitch,
    the heading of ``R_near`` (tilted onto the measured vertical) with ``yaw_var`` plus
    END_HEADING_SD_RAD^2 about world up. Nothing here comes from the forward pass but the heading,
    which the combination takes from the forward anyway (run_forward_backward turns a pass begun
    from another heading onto it)."""
    if not (segs and segs[-1].stop >= t_ns.size):
        return None
    sl = slice(segs[-1].start, segs[-1].stop)
    b_end = gyro[sl].mean(axis=0)
    up_b = accel[sl].mean(axis=0) - (0.0 if accel_bias is None else accel_bias)
    up_b /= np.linalg.norm(up_b)
    tilt = shortest_arc(up_b, R_near.T @ np.array([0.0, 0.0, 1.0]))  # in body axes
    R_end = R_near @ tilt.T
    P = _end_covariance(R_end, np.radians(1.0) ** 2, yaw_var + END_HEADING_SD_RAD**2,
                        np.eye(3) * max(noise.bias_instability, 1e-4) ** 2)
    return R_end, b_end, P


def final_prior(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, fwd: FilterOutput,
                noise: GyroNoise, segs, accel_bias: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """The backward filter's prior at the last sample. Bias, roll and pitch from a motionless end where
    the flight has one (information the forward pass never had: motionless_end_prior), else from the
    forward pass widened (tilt +2 deg; bias 0.5 deg/s, a consumer gyro's turn-on spread, so that the
    backward pass learns it afresh and its errors stay independent of the forward's). Heading: the
    forward's, widened by 10 deg about world up; no sensor here measures yaw, so the combination
    takes no heading from the backward pass (combine_two_filters). A wider heading prior makes the
    EKF's linearisation invent heading information (30 deg: backward heading errors of 30-40 deg
    with a 12-deg sigma on the demo). ``accel_bias`` [m/s^2, body] is taken from the motionless
    end's specific force before levelling."""
    R_f = fwd.R[-1].copy()
    up = np.array([0.0, 0.0, 1.0])
    yaw_var = float(up @ R_f @ fwd.covariance(-1)[0:3, 0:3] @ R_f.T @ up)
    end = motionless_end_prior(t_ns, gyro, accel, R_f, noise, segs, accel_bias, yaw_var)
    if end is not None:
        return (*end, "motionless end")
    tilt_var = fwd.covariance(-1)[0:2, 0:2].diagonal().max() + np.radians(2.0) ** 2
    bias_P = fwd.covariance(-1)[3:6, 3:6] + np.eye(3) * max(noise.bias_instability, np.radians(0.5)) ** 2
    P = _end_covariance(R_f, tilt_var, yaw_var + END_HEADING_SD_RAD**2, bias_P)
    return R_f, fwd.bias[-1].copy(), P, "forward pass (no motionless end)"


@dataclass
class FilterSetup:
    """What every run of the filter over a record starts from."""

    segs: list
    still: np.ndarray  # per-sample motionless mask (zero-rate updates)
    init: Initial
    noise: GyroNoise  # with the warm-up term when the still start drifts
    P0: np.ndarray


def filter_setup(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, noise: GyroNoise,
                 truth_q0: np.ndarray | None, segs: list | None = None) -> FilterSetup:
    """Motionless segments (found here unless given), still-start initialisation, warm-up check (its
    note in init.notes) and the initial covariance (heading 1 deg, from the truth or zero)."""
    segs = static_segments(t_ns, gyro, accel, min_duration_s=2.0) if segs is None else segs
    init = initialise(t_ns, gyro, accel, truth_q0, segs)
    psd, note = warmup_bias_psd(init, noise)
    if note:
        init.notes.append(note)
        noise = dataclasses.replace(noise, warmup_psd=psd)
    still = motionless_mask(t_ns, segs)
    vib = gyro_white_in_motion(t_ns, gyro, ~still)
    if vib is not None and float(vib.white.max()) > noise.white:
        # The largest axis: the filter's angle noise is isotropic, and too little of it trusts the
        # gyro over the flow and gravity.
        noise = dataclasses.replace(noise, white_in_motion=float(vib.white.max()))
    # Without a motionless start the first second's accelerometer carries the motion's accelerations
    # (tilt sigma 10 deg) and the gyro's turn-on bias is unknown (2 deg/s, a consumer part's spread).
    still_start = init.static_s > 0
    tilt_sd = np.radians(1.0 if still_start else NO_STILL_TILT_DEG)
    bias_sd = max(noise.bias_instability, 1e-4) if still_start else max(noise.bias_instability, NO_STILL_BIAS_RAD_S)
    # Without a magnetometer the heading is a gauge: it starts where it is said to start (the truth's,
    # or zero) with 1 deg, whether or not there is a truth. A 180-deg prior made the run without a
    # truth another filter: the linearised yaw-tilt cross terms moved a drag-and-wind flight's first
    # pass accelerometer bias by 70 mm/s^2, and fused tilt summed over 27 simulated flights was
    # 4.92 deg against 4.74 with the truth's heading (1 deg).
    yaw_sd = np.radians(1.0)
    return FilterSetup(segs, still, init, noise, initial_covariance(init.R0, tilt_sd, yaw_sd, bias_sd))


def initial_covariance(R0: np.ndarray, tilt_sd: float, yaw_sd: float, bias_sd: float) -> np.ndarray:
    """The 6x6 covariance of (dtheta, db). Tilt and heading are world-frame notions: the body-frame
    error covariance is R0^T diag R0, so that an IMU mounted x up (EuRoC) gets its heading uncertainty
    about its x axis, not its z."""
    P0 = np.zeros((6, 6))
    P0[0:3, 0:3] = R0.T @ np.diag([tilt_sd**2, tilt_sd**2, yaw_sd**2]) @ R0
    P0[3:6, 3:6] = np.eye(3) * bias_sd**2
    return P0


def ahrs_attitude(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, noise: GyroNoise) -> np.ndarray:
    """The gyro + accelerometer filter alone (set up as in estimate_all), heading zero: (n, 3, 3)
    body -> world. The flow stage's tilt prior."""
    su = filter_setup(t_ns, gyro, accel, noise, None)
    # No tilt floor here: the floor keeps gravity's weight up (right for consistency), while a prior
    # for the flow's plane normal is best smooth (flow p99 error 0.052 deg with the floor, 0.05 bound).
    cfg = FilterConfig(use_flow=False, accel_tilt_floor_rad=0.0)
    return run_filter(t_ns, gyro, accel, su.init.R0, su.init.bias, su.P0, su.noise, cfg, None, su.still).R


@dataclass(frozen=True)
class GyroScale:
    """Gyro scale-factor errors per axis from the flow (gyro = (1 + scale) * true rate)."""

    scale: np.ndarray  # (3,) the correction applied (the fit combined with the prior; 0 where not applied)
    sigma: np.ndarray  # (3,) the fit's 1-sigma
    pairs: int  # flow pairs with rotation enough to inform it
    applied: np.ndarray  # (3,) bool: well determined and plausible, so corrected

    @property
    def residual_sigma(self) -> np.ndarray:
        """(3,) the 1-sigma of what is left of the scale once corrected: the fit combined with the
        prior by their information, (1/p^2 + 1/sigma^2)^-1/2 (the prior's p where the fit is undetermined)."""
        return 1.0 / np.sqrt(1.0 / SCALE_PRIOR_SIGMA**2 + 1.0 / self.sigma**2)  # information added; 1/inf = 0


SCALE_MIN_ROTATION_RAD = np.radians(1.0)  # pairs turning less say more about the bias than the scale
SCALE_MAX = 0.03  # a consumer MEMS gyro's scale error is ~0.5 %; beyond 3 % the fit is not believed
SCALE_MAX_SIGMA = 1e-3  # across the camera's optical axis; about it, SCALE_PRIOR_SIGMA
SCALE_PRIOR_SIGMA = FilterConfig.flow_scale_error  # a consumer MEMS gyro's scale-factor spread (0.5 %)
# The scale error the filter then allows for on an axis whose scale gyro_scale_from_flow removed: the
# combination's sigma, but never below this (the flow's own errors in fast turns grow with the turn
# too). With the prior's 0.5 % kept there the flow weighed no more than the gyro in the survey's turns
# (2-3 deg a pair: the gyro's vibration noise and 0.5 % of the turn are about equal), and the residual
# scale of the corrected gyro went into the heading: on drag_wind 11 (-0.48 % found, -0.48 % true)
# 0.3 deg of yaw by the end. Summed over 32 simulated flights fused 6.55 -> 6.37 deg (0.1 % on every
# axis, applied or not: the same sum, smoothed 5.35).
SCALE_RESIDUAL_FLOOR = 1e-3


def gyro_scale_from_flow(t_ns: np.ndarray, gyro: np.ndarray, bias: np.ndarray, flow: dict | None) -> GyroScale | None:
    """Least-squares scale factor of each gyro axis from the flow pairs that turn fast.

    The filter has no scale-factor state, and a scale error of 0.5 % costs 1.8 deg of heading in one
    full turn that no later measurement gives back (the heading has no absolute reference). The
    flow measures the rotation itself, to ~0.005 deg a pair, so over the pairs that turn by more
    than SCALE_MIN_ROTATION_RAD the model

        r_gyro_j = (I + diag(s)) r_flow_j + b_err dt_j + noise,   r_gyro = integral of (w - b0),

    is linear in (s, b_err) and solved by weighted least squares (weights from the flow's
    covariance), per axis. Where sigma is below SCALE_MAX_SIGMA and |s| below SCALE_MAX the fit is
    combined with the prior spread SCALE_PRIOR_SIGMA (s p^2 / (p^2 + sigma^2)) and applied, whether
    or not it is significant: a fit to 0.05 % is a better guess than zero (a 3-sigma test left the
    yaw scale of -0.09 % uncorrected on three simulated flights, 0.3 deg of heading per full turn).
    The rotation about a downward camera's optical axis does not depend on its focal length, so it
    is the yaw scale this finds. About that axis (``flow["optical_axis_body"]``, when the flow says
    it) the fit is combined with the prior wherever it is at least as certain as the prior: on 34
    simulated flights its sigma there was 0.02-0.15 %, and at SCALE_MAX_SIGMA one flight with few
    fast pairs (sigma 0.15 %) kept its +0.79 % uncorrected, 1 deg of heading after its spin. Across
    the axis (sigma 0.2-4 % on the same flights, where the flow trades rotation with translation)
    only a fit below SCALE_MAX_SIGMA is applied."""
    if flow is None or len(flow["t0_ns"]) == 0:
        return None
    ok = np.asarray(flow["ok"], bool)
    r_flow = np.asarray(flow["rotvec"])[ok]
    t0, t1 = np.asarray(flow["t0_ns"])[ok], np.asarray(flow["t1_ns"])[ok]
    inside = (t0 >= t_ns[0]) & (t1 <= t_ns[-1])
    fast = inside & (np.linalg.norm(r_flow, axis=1) > SCALE_MIN_ROTATION_RAD)
    if fast.sum() < 20:
        return GyroScale(np.zeros(3), np.full(3, np.inf), int(fast.sum()), np.zeros(3, bool))
    # The gyro's rotation over each pair: the integral of (w - b0), trapezoid on a cumulative sum
    # (over 50 ms the rotation's axis barely moves, so the rotation vector is this integral).
    w = gyro - bias
    dt = np.diff(t_ns) * 1e-9
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (w[1:] + w[:-1]) * dt[:, None], axis=0)])
    tt = (t_ns - t_ns[0]).astype(np.float64)

    def integral(t):
        x = (t - t_ns[0]).astype(np.float64)
        return np.column_stack([np.interp(x, tt, cum[:, i]) for i in range(3)])

    r_gyro = integral(t1[fast]) - integral(t0[fast])
    rf = r_flow[fast]
    dur = (t1[fast] - t0[fast]) * 1e-9
    var = np.asarray(flow["cov"])[ok][fast][:, [0, 1, 2], [0, 1, 2]] + (np.radians(0.005) ** 2)
    scale, sigma = np.zeros(3), np.full(3, np.inf)
    for i in range(3):
        A = np.column_stack([rf[:, i], dur])
        y = r_gyro[:, i] - rf[:, i]
        wgt = 1.0 / var[:, i]
        ATA = A.T @ (A * wgt[:, None])
        if np.linalg.cond(ATA) > 1e12:
            continue
        x = np.linalg.solve(ATA, A.T @ (y * wgt))
        res = y - A @ x
        s2 = max(float(np.sum(wgt * res**2)) / max(len(y) - 2, 1), 1.0)  # never more confident than the flow
        scale[i], sigma[i] = x[0], float(np.sqrt(np.linalg.inv(ATA)[0, 0] * s2))
    max_sigma = np.full(3, SCALE_MAX_SIGMA)
    axis = flow.get("optical_axis_body")
    if axis is not None:
        max_sigma[np.abs(np.asarray(axis, dtype=float)) > 0.9] = SCALE_PRIOR_SIGMA
    applied = (sigma < max_sigma) & (np.abs(scale) < SCALE_MAX)
    p2, s2 = SCALE_PRIOR_SIGMA**2, np.where(applied, sigma, 1.0) ** 2
    return GyroScale(np.where(applied, scale * p2 / (p2 + s2), 0.0), sigma, int(fast.sum()), applied)


ACCEL_BIAS_PREFIXES_S = (60.0, 120.0, 240.0)  # the flight's starts a first pass tries, in turn
ACCEL_BIAS_KNOWN = 0.5  # of the prior sigma (FilterConfig.accel_bias_sd): the bias counts as found


def accel_bias_from_flight(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, su: FilterSetup,
                           config: FilterConfig, flow: dict | None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The accelerometer bias (3,) [m/s^2, body], its covariance (3, 3) and the span of flight that
    found it [s]: the filter run over the flight's first 60 s, then 120 s, then 240 s, until the bias
    across the still start's vertical is known to ACCEL_BIAS_KNOWN of its prior; None if it never is
    or there is no still start.

    A still start cannot tell the accelerometer's bias from tilt: the specific force is R^T g + b_a
    either way, so roll and pitch start off by b_a / g (0.7 deg for a 0.12 m/s^2 bias, a 2.4-sigma
    draw of a consumer part) and stay so until the first turn, which the gyro and the flow measure
    while the bias turns with the body. Offline the forward filter can start from what that turn
    found (estimate_all)."""
    if su.init.static_s <= 0 or not (config.use_accel and config.estimate_accel_bias):
        return None
    up = su.init.R0.T @ np.array([0.0, 0.0, 1.0])
    across = np.eye(3) - np.outer(up, up)
    for span_s in ACCEL_BIAS_PREFIXES_S:
        n = int(np.searchsorted(t_ns, t_ns[0] + int(span_s * 1e9)))
        res = run_filter(t_ns[:n], gyro[:n], accel[:n], su.init.R0, su.init.bias, su.P0, su.noise, config, flow,
                         su.still[:n])
        P_ba = res.P_last[6:9, 6:9]
        if np.sqrt(max(np.linalg.eigvalsh(across @ P_ba @ across).max(), 0.0)) < ACCEL_BIAS_KNOWN * config.accel_bias_sd:
            # The filter's estimate is already the posterior under the prior accel_bias_sd: no further
            # shrinkage (a James-Stein shrink by its significance was tried: 0.11 deg worse summed over
            # five warm-up flights, 0.05 better over the nine dynamics flights).
            return res.accel_bias[-1].copy(), P_ba.copy(), (t_ns[n - 1] - t_ns[0]) * 1e-9
        if n >= t_ns.size:
            break
    return None


CAMERA_BIAS_MIN_UPDATES = 20  # camera tilt updates a camera-only pass needs for its vertical to count
CAMERA_BIAS_WINDOW_S = 60.0  # of ground normals the still start's camera-only passes reach into the flight [s]
# Correlation time given to the gravity windows per unit of the gravity pass's widening (its
# disagreement with the camera beyond their covariances, disagreement_scale - 1) [s]. Measured on the
# dynamics flights (seeds 1-6): the widening is 1.0 on every coupled and independent flight, the demo,
# the lawn and the kinds, 1.2-1.85 on drag_wind 1, 4 and 6; there fused / imu_only 0.26 / 0.24 /
# 0.37 -> 0.23 / 0.20 / 0.26. 1 s whatever the widening cost a warm-up flight widened by 1.07
# 0.25 -> 0.35 deg; this much costs it 0.27. (Burst correlation on every flight: see FilterConfig.)
BURST_S_PER_WIDENING = 2.0
ACCEL_BIAS_VERTICAL_SD = 0.02  # [m/s^2] the bias along the vertical from |f| - g at rest (local g unknown)


# The gravity windows' residual correlation (gravity_residual_correlation) at this lag [s], at or
# below which the windows count as independent looks, and the burst correlation time given per unit
# above it [s] (FilterConfig.accel_burst_s). Measured on the fused forward pass of 27 simulated flights:
# -0.09 to 0.10 on every coupled, independent and warm-up flight, 0.31-0.55 on the eight drag_wind
# ones (rotor drag in gusts). There fused / imu_only went 0.306 / 0.180 / 0.190 / 0.154 -> 0.242 /
# 0.158 / 0.170 / 0.103 (seeds 5, 2, 3, 8; on session 15's flows), the others within 0.003 (their burst
# is longer already, from the widening, or the same); 5 and 8 s per unit gave the same, 3 s is where
# the gain levels off. It does not find every lasting error: drag_wind 6 (0.25) and 11 (0.39) stay
# above a quarter of gyro integration (README, Fused attitude, session 16).
GRAVITY_CORRELATION_LAG_S = 0.5
GRAVITY_WHITE_RHO = 0.2
BURST_S_PER_RHO = 3.0


def gravity_residual_correlation(t_ns: np.ndarray, accel: np.ndarray, res, still: np.ndarray,
                                 lag_s: float = GRAVITY_CORRELATION_LAG_S, window_s: float = 0.1) -> float | None:
    """The lag-``lag_s`` autocorrelation of what a filter pass's gravity updates in motion leave
    unexplained: r_k = (R_k mean(f - b_a))_xy / g over each update's window of ``window_s``, on a grid
    of ``window_s``, mean removed, rho(L) = sum r_k . r_(k+L) / n_pairs / (sum |r_k|^2 / n) over the
    pairs both present (the sample autocorrelation of an irregularly observed series, Box & Jenkins,
    Time Series Analysis, sec. 2.1.4). About 0 where the windows are independent looks (vibration, brief
    accelerations), large where accelerations last seconds. None with fewer than 50 updates or 20 pairs."""
    if res.updates is None:
        return None
    used = ((res.updates & 1) > 0) & ~still
    idx = np.flatnonzero(used)
    if idx.size < 50:
        return None
    fb = accel if res.accel_bias is None else accel - res.accel_bias
    k = max(int(round(window_s * 1e9 / float(np.median(np.diff(t_ns))))), 1)
    c = np.cumsum(np.vstack([np.zeros((1, 3)), fb]), axis=0)
    lo = np.maximum(idx - k + 1, 0)
    f_mean = (c[idx + 1] - c[lo]) / (idx + 1 - lo)[:, None]
    w = np.einsum("nij,nj->ni", res.R[idx], f_mean)[:, :2] / GRAVITY
    cell = ((t_ns[idx] - t_ns[0]) // int(window_s * 1e9)).astype(np.int64)
    grid = np.full((int(cell.max()) + 1, 2), np.nan)
    grid[cell] = w
    m = ~np.isnan(grid[:, 0])
    grid -= np.nanmean(grid, axis=0)
    z = np.where(m[:, None], grid, 0.0)
    L = int(round(lag_s / window_s))
    pair = m[:-L] & m[L:]
    if pair.sum() < 20:
        return None
    return float((z[:-L] * z[L:]).sum() / pair.sum() / ((z**2).sum() / m.sum()))


def flow_outside_still(flow: dict, t_ns: np.ndarray, still: np.ndarray) -> tuple[dict, int]:
    """The flow pairs with those that lie wholly inside the motionless samples ``still`` (bool, one per
    sample of ``t_ns``) no longer ok, and how many were ok there.

    Why: where the IMU says the vehicle does not move, the zero-rate updates already hold its rotation
    at zero, and the pairs there (a camera 0.3 m over the ground on its gear, the ground's image
    magnified and soft) err one way for the whole still start: 0.0005-0.001 deg a pair on simulated
    flights with the 0.3-px forward-backward check, which the filter, trusting them above the gyro,
    turned into 0.03-0.05 deg of heading before take-off."""
    k0 = np.clip(np.searchsorted(t_ns, flow["t0_ns"]), 0, t_ns.size - 1)
    k1 = np.clip(np.searchsorted(t_ns, flow["t1_ns"]), 0, t_ns.size - 1)
    inside = still[k0] & still[k1] & flow["ok"]
    if not inside.any():
        return flow, 0
    return flow | {"ok": flow["ok"] & ~inside}, int(inside.sum())


def normal_corrected_flow(flow: dict, t_ns: np.ndarray, R: np.ndarray) -> dict:
    """The flow pairs re-linearised about the vertical of the attitudes ``R`` (n, 3, 3, body to world at
    ``t_ns``): r + (d r / d n) (down_b - n_prior), where the flow stage's fit recorded the ground normal
    it assumed (its own AHRS's, flow.parquet normal_*) and the rotation's sensitivity to it (dr_dn_*).
    A frame pair barely sees the plane's normal, so the fit holds it near that prior, and a tilt error
    there leaks into the rotation in proportion to the translation: across the optical axis in climbs
    and descents (the zoom t_z/d times the error: 2 % a frame and 0.5 deg give 0.01 deg a pair, the
    same way all through the climb, which a filter takes for gyro bias and, in the yaw spin after it,
    turns into heading), a little about it in forward flight. The flow dict unchanged where the flow
    has no sensitivities."""
    S, n0 = flow.get("normal_sensitivity"), flow.get("normal_prior")
    if S is None or n0 is None:
        return flow
    k = np.clip(np.searchsorted(t_ns, flow["t0_ns"]), 0, t_ns.size - 1)
    down = -R[k, 2, :]  # R^T (0, 0, -1): down in the body frame
    # Pairs that held no normal have S = 0 and a NaN prior: no step.
    d = np.where(np.isfinite(n0).all(axis=1)[:, None], down - n0, 0.0)
    return flow | {"rotvec": flow["rotvec"] + np.einsum("nij,nj->ni", S, d)}


def _flow_within(flow: dict, t_lo: int, t_hi: int) -> dict:
    """The flow pairs and camera tilt events that lie inside [t_lo, t_hi] [ns]."""
    m = (flow["t0_ns"] >= t_lo) & (flow["t1_ns"] <= t_hi)
    out = {k: flow[k][m] for k in ("t0_ns", "t1_ns", "rotvec", "cov", "ok")}
    if "up_t_ns" in flow:
        u = (flow["up_t_ns"] >= t_lo) & (flow["up_t_ns"] <= t_hi)
        out |= {k: flow[k][u] for k in ("up_t_ns", "up", "up_cov")}
    return out


def _camera_only_config(config: FilterConfig) -> FilterConfig:
    """The filter without gravity: flow, zero-rate updates and the ground plane's normals only."""
    return dataclasses.replace(config, use_accel=False, estimate_accel_bias=False)


def _has_camera_vertical(flow: dict | None, config: FilterConfig) -> bool:
    up_t = None if flow is None else flow.get("up_t_ns")
    return up_t is not None and up_t.size >= CAMERA_BIAS_MIN_UPDATES and config.use_camera_tilt


def accel_bias_from_camera(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, su: FilterSetup,
                           config: FilterConfig, flow: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The accelerometer bias (3,) [m/s^2, body] and its covariance (3, 3) from the camera's vertical
    at the still start, for a record that does not end motionless (one that does has the better
    :func:`accel_bias_from_net_velocity`): the filter run without gravity (flow, zero-rate and the
    ground plane's normal only), forward over the flight up to CAMERA_BIAS_WINDOW_S past its first
    ground normal and back, gives roll and pitch at the still start that no accelerometer reading has
    touched; there the specific force is R^T e_z g + b_a, so b_a = mean(f - R^T e_z g). The
    covariance is the start's tilt covariance mapped to specific force (g^2 [u]x P [u]x^T), plus
    ACCEL_BIAS_VERTICAL_SD along the vertical. None without a still start or with fewer than
    CAMERA_BIAS_MIN_UPDATES camera tilt updates.

    Why: the first pass (accel_bias_from_flight) learns the bias from gravity updates, which carry
    every acceleration that passes the gates; a multirotor wandering in gusts for 150 s leaves a mean
    of a few hundredths of m/s^2 there (0.04 / 0.06 m/s^2 on a simulated drag-and-wind flight, 0.4 deg
    of tilt at both ends). The camera's vertical has errors of its own (the climb, where the flow is
    poor, lies between the normals and the start), independent of those: estimate_all combines the
    two by their covariances. Like the camera's tilt updates, it takes the ground for level: a slope
    the flow's plane checks let through goes into the bias."""
    if su.init.static_s <= 0 or not (config.use_accel and config.estimate_accel_bias):
        return None
    if not _has_camera_vertical(flow, config):
        return None
    cfg = _camera_only_config(config)
    # The flight up to a window past the first normal; all of it where the normals span less than two
    # windows (the cost then is bounded anyway).
    window, up_t = int(CAMERA_BIAS_WINDOW_S * 1e9), flow["up_t_ns"]
    k = t_ns.size if up_t.max() - up_t.min() <= 2 * window else int(np.searchsorted(t_ns, up_t.min() + window)) + 1
    fl = _flow_within(flow, t_ns[0], t_ns[k - 1])
    fwd = run_filter(t_ns[:k], gyro[:k], accel[:k], su.init.R0, su.init.bias, su.P0, su.noise, cfg, fl, su.still[:k])
    if fwd.camera_tilt_used < CAMERA_BIAS_MIN_UPDATES:
        return None
    bwd = run_backward(t_ns[:k], gyro[:k], accel[:k], fwd.R[-1].copy(), fwd.bias[-1].copy(),
                       fwd.covariance(-1)[:6, :6].copy(), su.noise, cfg, fl, su.still[:k])
    seg0 = su.segs[0]
    R = bwd.R[seg0.start:seg0.stop]
    b = (accel[seg0.start:seg0.stop] - GRAVITY * R[:, 2, :]).mean(axis=0)  # R[:, 2, :] = R^T e_z
    up_b = bwd.R[seg0.start].T @ np.array([0.0, 0.0, 1.0])
    ux = skew(up_b)
    P = GRAVITY**2 * ux @ bwd.covariance(seg0.start)[0:3, 0:3] @ ux.T + np.outer(up_b, up_b) * ACCEL_BIAS_VERTICAL_SD**2
    return b, P


def accel_bias_from_net_velocity(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, su: FilterSetup,
                                 config: FilterConfig, flow: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The accelerometer bias (3,) [m/s^2, body] and its covariance (3, 3) from a record that starts
    and ends motionless: from the still start to the still end the velocity changes by nothing, so
    with the attitude R(t) the specific force integrates to gravity,

        int R (f - b_a) dt = delta v + g T e_z = g T e_z,   b_a = Rbar^-1 (mean_t(R f) - g e_z),

    Rbar the attitude's time mean (the strapdown velocity equation, Titterton & Weston, Strapdown
    Inertial Navigation Technology, 2nd ed., 2004, integrated from rest to rest: the principle of
    zero-velocity updates). R is the camera's: the filter without gravity (flow, zero-rate, the
    ground plane's normals) forward over the whole record, backward from its end, combined
    (smoother.combine_two_filters). Every acceleration integrates out, however long it
    lasts (rotor drag in gusts, a figure-eight, a bank), which misleads every estimate from
    gravity's windows; what is left is the camera attitude's tilt error averaged over the flight,
    where accel_bias_from_camera has it at one instant at the start (after the climb, where the flow
    is poorest). Covariance: that tilt error's, bounded by the mean of the per-sample tilt
    covariances (the variance of a mean of correlated errors is at most the mean variance), times
    g^2 across the vertical, ACCEL_BIAS_VERTICAL_SD^2 along it, mapped by Rbar^-1: a flight whose
    headings average out (Rbar small across the vertical: the bias turned through every heading
    integrates out with the accelerations) gets a loose estimate (the demo: sigma 0.19 m/s^2, Rbar's
    horizontal singular values 0.16; the drag_wind flights ~0.7). None without a still start and end
    or with fewer than CAMERA_BIAS_MIN_UPDATES camera tilt updates.

    Measured against the simulator's bias on six flights (drag_wind 12/17/20/41/42, coupled 12):
    0.010-0.037 m/s^2 of error across the vertical, against 0.014-0.070 for the camera's vertical at
    the ends and 0.014-0.11 for gravity's pass; with the truth's attitude 0.004-0.01. The covariance
    is the bound, not a fit: on 30 flights the errors are 0.53 of its sigma (a variance at half of
    it met the quarter of gyro integration on two more of 40 runs, and put the smoother above the
    forward filter on one more: not used)."""
    segs = su.segs
    if su.init.static_s <= 0 or len(segs) < 2 or segs[-1].stop < t_ns.size:
        return None
    if not (config.use_accel and config.estimate_accel_bias and _has_camera_vertical(flow, config)):
        return None
    cfg = _camera_only_config(config)
    fwd = run_filter(t_ns, gyro, accel, su.init.R0, su.init.bias, su.P0, su.noise, cfg, flow, su.still)
    if fwd.camera_tilt_used < CAMERA_BIAS_MIN_UPDATES:
        return None
    bwd = run_backward(t_ns, gyro, accel, fwd.R[-1].copy(), fwd.bias[-1].copy(), fwd.covariance(-1)[:6, :6].copy(),
                       su.noise, cfg, flow, su.still)
    both = combine_two_filters(fwd, bwd)
    # From the still start's last sample to the still end's first: the velocity is zero all through a
    # motionless segment, so any instant of it would do, and the camera-only attitude is poorest there
    # (farthest from the ground's normals). Error across the vertical on 30 simulated flights, rms:
    # 0.0218 m/s^2, against 0.0253 from the segments' middles.
    i0, i1 = segs[0].stop - 1, segs[-1].start
    R = np.asarray(both.R[i0:i1 + 1])
    # Trapezoid weights: a dropped sample leaves a longer interval, not a missing one.
    dt = np.diff(t_ns[i0:i1 + 1]).astype(np.float64)
    w = np.zeros(R.shape[0])
    w[:-1] += 0.5 * dt
    w[1:] += 0.5 * dt
    w /= w.sum()
    R_mean = np.einsum("n,nij->ij", w, R)
    f_world = np.einsum("n,nij,nj->i", w, R, accel[i0:i1 + 1])
    b = np.linalg.solve(R_mean, f_world - GRAVITY * np.array([0.0, 0.0, 1.0]))
    P_tilt = np.einsum("n,nij,njk,nlk->il", w, R, both.covariances(slice(0, 3))[i0:i1 + 1], R)  # world axes
    ez = skew(np.array([0.0, 0.0, 1.0]))
    P_f = GRAVITY**2 * ez @ P_tilt @ ez.T + np.diag([0.0, 0.0, ACCEL_BIAS_VERTICAL_SD**2])
    Ri = np.linalg.inv(R_mean)
    P = Ri @ P_f @ Ri.T
    return b, 0.5 * (P + P.T)


SPIN_BLOCK_S = 0.5  # the block means accel_bias_from_spin fits [s]
SPIN_MIN_RATE = np.radians(10.0)  # the rate about world up a block must keep [rad/s]
SPIN_MAX_HORIZONTAL = 0.5  # [m/s^2] a block's world-horizontal specific force at most (a hover's)
SPIN_MIN_TURN = np.pi  # what a run of such blocks must turn about world up [rad]
SPIN_MIN_BLOCKS = 8
# A turn that leaves the bias looser than this [m/s^2] (0.15 deg of tilt) is not used: what widens it
# is accelerations that last (gusts in the hover), which alias onto the turn's circle beyond what the
# lag-one correlation allows for (drag_wind spins: sigma 0.04-0.08, errors 0.12-0.21 m/s^2; calm
# hovers 0.013-0.015 and errors within 2 sigma).
SPIN_MAX_SD = 0.025
SPIN_UNKNOWN_VAR = 1e2  # [m^2/s^4] the spin's "variance" of the bias along body z: no information


def accel_bias_from_spin(t_ns: np.ndarray, accel: np.ndarray, R: np.ndarray,
                         still: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The accelerometer bias across the vertical (body x, y) [m/s^2] from turns about the vertical
    in a hover (a yaw spin), its covariance (3, 3; z left unknown) and the blocks used; None without
    such a turn or where it leaves the bias looser than SPIN_MAX_SD. The indexing principle of
    strapdown alignment (Titterton & Weston, Strapdown Inertial Navigation Technology, 2nd ed.,
    2004): the world-horizontal specific force of a
    near-level body is a + g e + (R b_a)_h, the tilt error e and a hover's mean acceleration a
    constant over the turn, while the bias turns with the body and draws a circle of radius |b_h|.
    Least squares of SPIN_BLOCK_S block means on one constant per run of turning blocks and the
    shared b_x, b_y; ``R`` (n, 3, 3) only has to be right over each run (gyro integration is: a
    constant tilt error goes into the run's constant, the heading does not matter). Runs: blocks in
    motion turning faster than SPIN_MIN_RATE about world up with less than SPIN_MAX_HORIZONTAL of
    horizontal specific force (a turn in forward flight carries its centripetal acceleration, which
    turns with the body as the bias does), SPIN_MIN_TURN in all. The covariance is the fit's residual
    variance times (1 + rho) / (1 - rho), rho the residuals' lag-one correlation: accelerations that
    last over blocks (gusts) are fewer independent looks."""
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    m = max(int(round(SPIN_BLOCK_S / dt)), 1)
    nb = t_ns.size // m
    if nb < SPIN_MIN_BLOCKS:
        return None
    sl = slice(0, nb * m)
    fw = np.einsum("nij,nj->ni", R[sl], accel[sl]).reshape(nb, m, 3).mean(axis=1)
    Rm = R[sl].reshape(nb, m, 3, 3).mean(axis=1)
    moving = ~still[sl].reshape(nb, m).any(axis=1)
    heading = np.unwrap(np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0]))
    turn = np.gradient(heading)  # per block
    ok = moving & (np.abs(turn) > SPIN_MIN_RATE * m * dt) & (np.hypot(fw[:, 0], fw[:, 1]) < SPIN_MAX_HORIZONTAL)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    runs = [(a, b) for a, b in zip(edges[0::2], edges[1::2])
            if b - a >= SPIN_MIN_BLOCKS and abs(heading[b - 1] - heading[a]) >= SPIN_MIN_TURN]
    if not runs:
        return None
    rows = np.concatenate([np.arange(a, b) for a, b in runs])
    A = np.zeros((2 * rows.size, 2 * len(runs) + 2))
    for r, (a, b) in enumerate(runs):
        at = np.flatnonzero((rows >= a) & (rows < b))
        A[2 * at, 2 * r] = 1.0
        A[2 * at + 1, 2 * r + 1] = 1.0
    A[0::2, -2:] = Rm[rows, 0, :2]
    A[1::2, -2:] = Rm[rows, 1, :2]
    y = fw[rows, :2].reshape(-1)
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    res = (y - A @ sol).reshape(-1, 2)
    dof = y.size - A.shape[1]
    if dof < 4:
        return None
    same_run = np.concatenate([np.arange(a, b - 1) for a, b in runs])  # consecutive blocks of one run
    pos = np.searchsorted(rows, same_run)
    rho = float(np.sum(res[pos] * res[pos + 1]) / max(np.sum(res**2), 1e-30) * res.shape[0] / max(pos.size, 1))
    rho = min(max(rho, 0.0), 0.9)
    cov = float(res.reshape(-1) @ res.reshape(-1)) / dof * (1 + rho) / (1 - rho) * np.linalg.inv(A.T @ A)[-2:, -2:]
    if np.sqrt(np.linalg.eigvalsh(cov).max()) > SPIN_MAX_SD:
        return None
    b = np.array([sol[-2], sol[-1], 0.0])
    P = np.zeros((3, 3))
    P[:2, :2] = cov
    P[2, 2] = SPIN_UNKNOWN_VAR
    return b, P, int(rows.size)


def without_tilt_events(flow: dict, t_ns: np.ndarray) -> dict:
    """The flow dict without the camera tilt measurements at the times ``t_ns``."""
    keep = ~np.isin(flow["up_t_ns"], t_ns)
    return flow | {k: flow[k][keep] for k in ("up_t_ns", "up", "up_cov")}


def combine_estimates(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Two independent Gaussian estimates (mean, covariance) of one vector combined by information."""
    Ia, Ib = np.linalg.inv(a[1]), np.linalg.inv(b[1])
    P = np.linalg.inv(Ia + Ib)
    return P @ (Ia @ a[0] + Ib @ b[0]), 0.5 * (P + P.T)


def disagreement_scale(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """max(1, chi^2 / dof) of the difference of two estimates (mean, covariance) of one vector: the
    factor by which the suspect one's covariance is widened when they disagree by more than their
    covariances allow (the Birge ratio, applied to the estimate whose model leaves an error out)."""
    d = a[0] - b[0]
    return max(1.0, float(d @ np.linalg.solve(a[1] + b[1], d)) / d.size)


def kinematic_summary(t_ns: np.ndarray, kin: KinematicAcceleration | None) -> dict | None:
    """metrics.json's account of the acceleration taken out of gravity's specific force: its spans (start
    and stop from the record's start [s], pairs, the distance scale and its sigma [m], used), the seconds
    covered and its RMS there [m/s^2]. None where the flow has no translation (older than session 28)."""
    if kin is None:
        return None
    c = kin.covered
    return {"spans": [{"start_s": round((sp.start_ns - int(t_ns[0])) * 1e-9, 2),
                       "stop_s": round((sp.stop_ns - int(t_ns[0])) * 1e-9, 2), "pairs": sp.pairs,
                       "distance_m": round(sp.distance_m, 3), "sigma_m": round(sp.sigma_m, 3), "used": sp.used}
                      for sp in kin.spans],
            "covered_s": round(float(c.sum()) / max(c.size, 1) * (int(t_ns[-1]) - int(t_ns[0])) * 1e-9, 1),
            "rms_m_s2": [round(float(v), 4) for v in np.sqrt((kin.accel[c] ** 2).mean(axis=0))] if c.any() else None,
            "frame": "body (FLU)"}


def _entry(res) -> tuple:
    P = res.covariances(slice(0, 3))
    sig = np.sqrt(np.maximum(np.stack([P[:, 0, 0], P[:, 1, 1], P[:, 2, 2]], axis=1), 0.0))
    return quat_from_matrix(res.R), res.bias, sig, P


def estimate_all(t_ns, gyro, accel, noise: GyroNoise, flow: dict | None, truth_q0=None,
                 peers: bool = True, ahrs_config: AhrsConfig | None = AhrsConfig(),
                 accel_noise_density: float | None = None, segs: list | None = None) -> tuple[dict, Initial, dict]:
    """All estimators over one record: {name: (q (n,4), bias (n,3), sigma_rpy (n,3) or None, P_att or None)};
    with ``peers`` also VQF and imufusion where installed. ``segs``: the record's motionless segments
    (static_segments, 2 s at least) when the caller has them already."""
    su = filter_setup(t_ns, gyro, accel, noise, truth_q0, segs)
    init, noise, still, P0 = su.init, su.noise, su.still, su.P0
    out = {}
    q_imu = integrate_gyro(quat_from_matrix(init.R0), t_ns, gyro - init.bias)
    out["imu_only"] = (q_imu, np.tile(init.bias, (t_ns.size, 1)), None)
    info = {}
    if ahrs_config is not None:
        v0_sd = 0.05 if init.static_s > 0 else NO_STILL_VELOCITY_M_S
        # P0's heading is the 1-deg gauge (filter_setup): a 180-deg prior lets the linearised AHRS
        # invent heading from the velocity bound (30 deg of yaw walk at rest after a 5-s wiggle on a
        # PX4 log).
        ar = run_ahrs(t_ns, gyro, accel, init.R0, init.bias, P0, noise, still, ahrs_config,
                      accel_noise_density=accel_noise_density, v0_sigma=v0_sd, still_start=init.static_s > 0)
        out["ahrs"] = _entry(ar.forward)
        out["ahrs_smoothed"] = _entry(ar.smoothed)
        info["ahrs"] = {"zero_velocity_updates": ar.zupt_updates, "velocity_updates": ar.velocity_updates,
                        "mean_noise_scale": {"velocity": round(ar.velocity_noise_scale_mean, 3)},
                        "max_noise_scale": {"velocity": round(ar.velocity_noise_scale_max, 3)},
                        "noise_scale_cap": ahrs_config.adapt_cap}
        info["ahrs_smoothed"] = {"method": "Rauch-Tung-Striebel over the forward filter's update epochs"}
    if flow is not None:
        # The zero-rate updates keep the rotation where the vehicle is motionless; the flow there
        # is left out (flow_outside_still says why).
        flow, flow_still = flow_outside_still(flow, t_ns, still)
        cfg = FilterConfig(use_flow=True)
        gs = gyro_scale_from_flow(t_ns, gyro, init.bias, flow)
        gyro_f = gyro
        if gs is not None and gs.applied.any():
            # The flow-informed filters see the gyro with its scale error removed, and allow for what
            # is left of it on those axes only (SCALE_RESIDUAL_FLOOR).
            gyro_f = gyro / (1.0 + np.where(gs.applied, gs.scale, 0.0))
            cfg = dataclasses.replace(cfg, flow_scale_error_axes=tuple(float(v) for v in np.where(
                gs.applied, np.maximum(gs.residual_sigma, SCALE_RESIDUAL_FLOOR), cfg.flow_scale_error)))
        # The vehicle's own acceleration from the flow's translation, scaled by the accelerometer
        # (pipeline.estimation.kinematics), taken out of the specific force that every gravity
        # measurement below reads: in motion it then reads the vertical, not the vertical tilted by
        # whatever acceleration the gates let through (rotor drag in gusts, a figure-eight's 0.3-0.6
        # m/s^2 under an attitude that does not follow it). First about the AHRS's smoothed attitude (a
        # tilt error is a constant of the scale's fit, and the derivative is taken in the world frame),
        # again below about the first fused passes'.
        lever = flow.get("camera_position_body_m", np.zeros(3))
        rough = ar.smoothed if ahrs_config is not None and ar.smoothed is not None else None
        kin = kinematic_acceleration(t_ns, gyro_f, accel, quat_to_matrix(q_imu) if rough is None else rough.R,
                                     np.tile(init.bias, (t_ns.size, 1)) if rough is None else rough.bias, flow, lever)
        accel_g = accel if kin is None else accel - kin.accel  # kin.accel is zero where not covered
        # Offline, the forward filter starts from the accelerometer bias the flight's first turns found,
        # the camera's attitude gives (from rest to rest the specific force integrates to gravity; without
        # a motionless end, the camera's vertical at the still start) and a turn about the vertical in a
        # hover gives (re-levelled with it): its prior twice their covariance, as those data are used again.
        found = accel_bias_from_flight(t_ns, gyro_f, accel_g, su, cfg, flow)
        from_camera = accel_bias_from_net_velocity(t_ns, gyro_f, accel_g, su, cfg, flow)
        camera_source = "net velocity" if from_camera is not None else None
        if from_camera is None:
            from_camera = accel_bias_from_camera(t_ns, gyro_f, accel_g, su, cfg, flow)
            camera_source = "still start's vertical" if from_camera is not None else None
        R0_f, ba0, P_ba0, widened = init.R0, None, None, None
        if found is not None or from_camera is not None:
            if found is None:
                ba0, P_ba = from_camera
            elif from_camera is None:
                ba0, P_ba = found[0], found[1]
            else:
                # The gravity updates' estimate and the camera's, whose errors come from
                # different things (accelerations; the camera attitude's tilt error). Gravity's is
                # widened where the two disagree: rotor drag in gusts passes every gate and put
                # 2-3 sigma into it on drag_wind flights (0.06-0.14 m/s^2), never the camera's.
                # Judged across the vertical (body x, y, as the turns' estimate below): along it both
                # are loose (gravity's 0.1-0.13 m/s^2) and agree, and its degree of freedom only
                # dilutes the ratio (drag_wind 73: 1.86 over three, 2.78 over x, y, whose differences
                # are 1.7 and 1.6 sigma).
                widened = disagreement_scale((found[0][:2], found[1][:2, :2]),
                                             (from_camera[0][:2], from_camera[1][:2, :2]))
                ba0, P_ba = combine_estimates((found[0], widened * found[1]), from_camera)
        spin = accel_bias_from_spin(t_ns, accel_g, quat_to_matrix(q_imu), still)
        spin_widened = None
        if spin is not None:
            # The turns' estimate across the vertical, from neither gravity's windows in motion nor
            # the camera: widened where it disagrees with theirs (gusts during the turn).
            other = (ba0, P_ba) if ba0 is not None else (np.zeros(3), np.eye(3) * cfg.accel_bias_sd**2)
            spin_widened = disagreement_scale((spin[0][:2], spin[1][:2, :2]), (other[0][:2], other[1][:2, :2]))
            ba0, P_ba = combine_estimates((spin[0], spin_widened * spin[1]), other)
        if ba0 is not None:
            P_ba0 = 2.0 * P_ba
            R0_f = initialise(t_ns, gyro, accel_g, truth_q0, su.segs, accel_bias=ba0).R0
        if widened is not None and widened > 1.0:
            # Gravity's pass disagreed with the camera: its windows carried accelerations that last.
            # Both passes then count a burst of windows once per correlation time, the longer the
            # more they disagreed (FilterConfig.accel_burst_s; where they agree, nothing changes).
            # The first pass above counted every window as its own look: with the burst correlation
            # its 60-240 s never know the bias well enough to be used, and where it was misled the
            # camera's estimate says so.
            cfg = dataclasses.replace(cfg, accel_burst_s=BURST_S_PER_WIDENING * (widened - 1.0))
        # A motionless end gives the backward pass a prior of its own (tilt from gravity less the bias
        # the start found, gyro bias at rest; any heading, turned onto the forward's afterwards): then
        # the two passes run at once (run_forward_backward). Else it starts from the forward's end.
        end = motionless_end_prior(t_ns, gyro_f, accel_g, quat_to_matrix(q_imu[-1]), noise, su.segs, ba0)

        def common(cfg: FilterConfig, fl: dict) -> dict:
            return {"t_ns": t_ns, "gyro": gyro_f, "accel": accel_g, "noise": noise, "config": cfg, "flow": fl,
                    "still": still, "accel_bias0": ba0, "accel_bias_cov0": P_ba0}

        def from_end(cfg: FilterConfig, fl: dict) -> dict:  # the backward pass from the motionless end
            return common(cfg, fl) | {"R_end": end[0], "b_end": end[1], "P_end": end[2]}

        def passes(cfg: FilterConfig) -> tuple[FilterOutput, FilterOutput | None]:
            forward = common(cfg, flow) | {"R0": R0_f, "b0": init.bias, "P0": P0}
            if end is None:
                return run_filter(**forward), None
            return run_forward_backward(forward, from_end(cfg, flow))

        res, bwd = passes(cfg)
        rho = gravity_residual_correlation(t_ns, accel_g, res, still, GRAVITY_CORRELATION_LAG_S)
        burst_from = "widening" if cfg.accel_burst_s > 0 else None
        if rho is not None and BURST_S_PER_RHO * (rho - GRAVITY_WHITE_RHO) > cfg.accel_burst_s:
            # What gravity leaves unexplained lasts: accelerations that pass every gate for seconds
            # (rotor drag in gusts). Run again, the windows of a burst counting as one look per
            # correlation time (FilterConfig.accel_burst_s), the backward pass as well.
            cfg = dataclasses.replace(cfg, accel_burst_s=BURST_S_PER_RHO * (rho - GRAVITY_WHITE_RHO))
            burst_from = "correlation"
            res, bwd = passes(cfg)
        relinearised = None
        if flow.get("normal_sensitivity") is not None or kin is not None:
            first = res if bwd is None else combine_two_filters(res, bwd, cfg.accel_tilt_floor_rad)
            if flow.get("normal_sensitivity") is not None:
                # The flow pairs re-linearised about these passes' smoothed vertical, better than the
                # flow stage's AHRS prior (gravity in motion carries the accelerations; keyframe normals
                # only every 0.25 s in the survey). Offline, as the priors above: the forward pass then
                # stands on pairs corrected with the whole record's vertical.
                rotvec_before = flow["rotvec"]
                flow = normal_corrected_flow(flow, t_ns, first.R)
                step = flow["rotvec"] - rotvec_before
                relinearised = {"about": "forward vertical" if bwd is None else "smoothed vertical",
                                "pairs": int(np.isfinite(flow["normal_prior"]).all(axis=1).sum()),
                                "rms_deg": [round(float(v), 5) for v in np.degrees(np.sqrt((step**2).mean(axis=0)))],
                                "frame": "body (FLU)"}
            if kin is not None:
                # The vehicle's acceleration again, about these passes' attitude and gyro bias.
                kin = kinematic_acceleration(t_ns, gyro_f, accel, first.R, first.bias, flow, lever)
                accel_g = accel - kin.accel
            res, bwd = passes(cfg)
        out["fused"] = _entry(res)
        info["fused_updates"] = res.updates  # per sample, bit flags (FilterOutput.updates); not JSON
        info["fused"] = {"flow_used": res.flow_used, "flow_rejected": res.flow_rejected, "accel_used": res.accel_used,
                         "zero_rate_used": res.zero_rate_used,
                         "tilt_updates": {"camera": res.camera_tilt_used, "accelerometer": res.accel_used,
                                          "camera_rejected": res.camera_tilt_rejected},
                         "mean_noise_scale": {"accel": round(res.accel_noise_scale, 3),
                                              "flow": round(res.flow_noise_scale, 3)},
                         "max_noise_scale": {"accel": round(res.accel_noise_scale_max, 3),
                                             "flow": round(res.flow_noise_scale_max, 3)},
                         # The flow pairs' step re-linearised about the first passes' vertical, or None
                         # (a flow.parquet older than session 27 recorded no normal prior).
                         "flow_relinearised": relinearised,
                         # Ok pairs left out because the IMU found the vehicle motionless over them.
                         "flow_left_out_motionless": flow_still,
                         "kinematic_acceleration": kinematic_summary(t_ns, kin),
                         # What the filter took the gyro's white noise to be at rest and in motion.
                         "gyro_white_rad_s_sqrt_hz": {"at_rest": noise.white, "in_motion": noise.white_moving}}
        if res.accel_bias is not None and cfg.estimate_accel_bias:
            info["fused"]["accel_bias_m_s2"] = {
                "start": [round(float(v), 4) for v in res.accel_bias[0]],
                "start_from_first_s": None if found is None else round(found[2], 1),
                "start_from_camera_vertical": from_camera is not None,
                # How the camera's estimate was made: "net velocity" (accel_bias_from_net_velocity),
                # "still start's vertical" (accel_bias_from_camera) or None.
                "start_from_camera_by": camera_source,
                # The turns in a hover (accel_bias_from_spin): blocks used, its x, y and widening, or None.
                "start_from_turns": None if spin is None else {
                    "blocks": spin[2], "seconds": round(spin[2] * SPIN_BLOCK_S, 1),
                    "bias_xy": [round(float(v), 4) for v in spin[0][:2]],
                    "sigma_xy": [round(float(np.sqrt(spin[1][i, i])), 4) for i in range(2)],
                    "widened_by": round(spin_widened, 2)},
                "first_pass_widened_by": None if widened is None else round(widened, 2),
                "gravity_burst_s": round(cfg.accel_burst_s, 3), "gravity_burst_from": burst_from,
                "gravity_residual_correlation": None if rho is None else round(rho, 3),
                "end": [round(float(v), 4) for v in res.accel_bias[-1]], "frame": "body (FLU)"}
        if gs is not None:
            info["fused"]["gyro_scale_from_flow"] = {
                "scale": [round(float(v), 6) for v in gs.scale], "sigma": [round(float(v), 6) for v in gs.sigma],
                "pairs": gs.pairs, "applied": [bool(v) for v in gs.applied],
                # The scale error each flow pair's covariance then allows for, per axis.
                "allowed_in_flow": [round(float(v), 6) for v in cfg.flow_scale_errors]}
        # Ground normals the forward pass refused are left out of the backward pass too: both passes
        # must stand on the same measurements for their combination to be a smoother, and a bad normal
        # the backward pass happens to accept carries it off for seconds (a climb's normal 2.3 deg off,
        # 4.7 sigma, within the gate of the backward's state and not the forward's: the smoothed tilt
        # 0.5 deg off through the climb). Then the backward pass from a motionless end runs again, alone.
        refused = res.camera_rejected_t_ns
        flow_b = flow if refused is None or not refused.size else without_tilt_events(flow, refused)
        source, ba_end = "motionless end", ba0
        if bwd is not None and flow_b is not flow:
            bwd = run_backward(**from_end(cfg, flow_b))
            bwd = dataclasses.replace(bwd, R=align_heading(bwd.R, res.R[-1]))
        if bwd is None:
            R_end, b_end, P_end, source = final_prior(t_ns, gyro_f, accel_g, res, noise, su.segs)
            ba_end = None
            bwd = run_backward(t_ns, gyro_f, accel_g, R_end, b_end, P_end, noise, cfg, flow_b, still)
        out["fused_smoothed"] = _entry(combine_two_filters(res, bwd, cfg.accel_tilt_floor_rad))
        info["fused_smoothed"] = {"backward_prior": source, "flow_used_backward": bwd.flow_used,
                                  "flow_rejected_backward": bwd.flow_rejected, "accel_used_backward": bwd.accel_used,
                                  "zero_rate_used_backward": bwd.zero_rate_used,
                                  # The backward pass's accelerometer bias prior (the start's, ba0), or None.
                                  "backward_accel_bias_m_s2": None if ba_end is None else
                                  [round(float(v), 4) for v in ba_end]}
    out["imu_only"] = out["imu_only"] + (None,)
    if peers:
        from pipeline.estimation.peers import run_imufusion, run_vqf, run_vqf_offline

        rate = 1e9 / float(np.median(np.diff(t_ns)))
        k = min(int(init.static_s * rate), t_ns.size - 1)
        for name, fn in (("vqf", run_vqf), ("vqf_offline", run_vqf_offline), ("imufusion", run_imufusion)):
            res = fn(t_ns, gyro, accel, init.bias, init.R0, k)
            if res is not None:
                out[name] = (res[0], res[1], None, None)
    return out, init, info


def attitude_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Body-frame error rotation vectors log(R_true^T R_est) (n, 3) [rad]."""
    Rotation = scipy_rotation()
    Re = Rotation.from_quat(q_est, scalar_first=True)
    Rt = Rotation.from_quat(q_true, scalar_first=True)
    return (Rt.inv() * Re).as_rotvec()


def euler_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    Rotation = scipy_rotation()
    e = Rotation.from_quat(q_est, scalar_first=True).as_euler("ZYX")[:, ::-1] - \
        Rotation.from_quat(q_true, scalar_first=True).as_euler("ZYX")[:, ::-1]
    return (e + np.pi) % (2 * np.pi) - np.pi


def tilt_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Inclination error [rad]: the angle between the estimated and the true vertical in the body
    frame, independent of heading (the figure AHRS papers report against motion capture, e.g. VQF's
    "inclination error" on BROAD)."""
    Rotation = scipy_rotation()
    up_e = Rotation.from_quat(q_est, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    up_t = Rotation.from_quat(q_true, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    return np.arccos(np.clip(np.sum(up_e * up_t, axis=1), -1.0, 1.0))


#: The truth-IMU clock offsets searched when aligning the axes [s] (motion capture and IMU clocks are
#: synchronised to a few milliseconds at best).
ALIGN_MAX_OFFSET_S = 0.05
ALIGN_OFFSET_STEP_S = 0.00025


def _high_pass(w: np.ndarray, win: int) -> np.ndarray:
    from scipy.ndimage import uniform_filter1d  # ~0.4 s to import: only the truth alignment needs it

    return w - uniform_filter1d(w, win, axis=0, mode="nearest")


def truth_alignment(t_truth_ns: np.ndarray, q_truth: np.ndarray, t_ns: np.ndarray,
                    gyro: np.ndarray) -> tuple[np.ndarray, float, int, float, float]:
    """The constant rotation R (truth body axes -> IMU axes) that best maps the truth's body rates onto
    the gyro's (Kabsch, scipy's align_vectors, on high-passed rates: the gyro bias, constant or
    drifting slowly, is taken out by the high-pass), its angle [deg], the number of rate samples used,
    the angle's standard error [deg] and the truth-IMU clock offset [s] it was fitted at. Motion
    capture tracks a marker body whose axes are set by hand, not the IMU's.

    The clock offset is searched first (the one whose rates fit best, within ALIGN_MAX_OFFSET_S): a
    few milliseconds between the clocks would otherwise read as a rotation of the axes, since w(t + d)
    ~ w(t) + d dw/dt and a turning rate vector correlates with its derivative (measured on BROAD's
    trials, already aligned by their authors: 0.6-1.6 deg found without the search). The offset is
    reported, never applied to the truth."""
    Rotation = scipy_rotation()
    tt = np.asarray(t_truth_ns, dtype=np.int64)
    none = (np.eye(3), 0.0, 0, float("inf"), 0.0)
    if tt.size < 10:
        return none
    Rt = Rotation.from_quat(q_truth, scalar_first=True)
    dt = np.diff(tt) * 1e-9
    ok = dt > 0
    w_truth = (Rt[:-1].inv() * Rt[1:]).as_rotvec()[ok] / dt[ok, None]  # body rates between samples
    tm = (tt[:-1] + np.diff(tt) // 2)[ok]
    # High-pass both (a centred 10-s mean removed): a bias that drifts after the still start would
    # otherwise read as a rotation of the axes (1.1 deg on a simulated warm-up flight).
    rate = 1e9 / float(np.median(np.diff(tm)))
    win = max(int(round(10.0 * rate)), 3)
    w_truth = _high_pass(w_truth, win)
    use = np.linalg.norm(w_truth, axis=1) > 0.05  # rotations well above the gyro noise
    if use.sum() < 100:  # not enough rotation to tell the axes apart
        return none[:2] + (int(use.sum()),) + none[3:]
    wt = w_truth[use]

    def fit(offset_s: float):
        tq = tm + int(round(offset_s * 1e9))
        w_imu = np.stack([np.interp(tq, t_ns, gyro[:, i]) for i in range(3)], axis=1)
        w_imu = _high_pass(w_imu, win)[use]
        R, _ = Rotation.align_vectors(w_imu, wt)
        return R, w_imu, float(np.mean((w_imu - R.apply(wt)) ** 2))

    offsets = np.arange(-ALIGN_MAX_OFFSET_S, ALIGN_MAX_OFFSET_S + 1e-12, ALIGN_OFFSET_STEP_S)
    # Coarse on the rate magnitudes (rotation-free), then the rotation fit near the best.
    coarse = []
    nt = np.linalg.norm(wt, axis=1)
    for off in offsets[::8]:
        tq = tm + int(round(off * 1e9))
        wi = _high_pass(np.stack([np.interp(tq, t_ns, gyro[:, i]) for i in range(3)], axis=1), win)[use]
        coarse.append(np.mean((np.linalg.norm(wi, axis=1) - nt) ** 2))
    best = offsets[::8][int(np.argmin(coarse))]
    fine = offsets[np.abs(offsets - best) <= 8 * ALIGN_OFFSET_STEP_S]
    fits = [fit(off) for off in fine]
    i = int(np.argmin([f[2] for f in fits]))
    R, w_imu, _ = fits[i]
    # Its standard error: residual variance over the rates' excitation, sum(|w|^2 I - w w^T).
    res = w_imu - R.apply(wt)
    excitation = np.sum(wt**2) * np.eye(3) - wt.T @ wt
    sigma = np.sqrt(np.mean(res**2) * np.linalg.eigvalsh(np.linalg.inv(excitation)).max())
    return R.as_matrix(), float(np.degrees(R.magnitude())), int(use.sum()), float(np.degrees(sigma)), float(fine[i])


def rest_tilt_residual(t_ns: np.ndarray, accel: np.ndarray, segs, t_truth_ns: np.ndarray,
                       q_truth: np.ndarray) -> float | None:
    """RMS angle [deg] between the accelerometer's mean direction over each motionless segment and
    the truth's vertical in its body axes there: at rest the accelerometer reads the vertical in the
    IMU's own axes, an independent check of how the truth's axes sit on the IMU's (None: no rest
    covered by the truth)."""
    Rotation = scipy_rotation()
    angles = []
    for sg in segs:
        mid = (sg.start_ns + sg.end_ns) // 2
        if mid < t_truth_ns[0] or mid > t_truth_ns[-1]:
            continue
        f = accel[sg.start:sg.stop].mean(axis=0)
        f = f / np.linalg.norm(f)
        ok, q = interpolate_quaternions(t_truth_ns, q_truth, np.array([mid], dtype=np.int64))
        if not ok[0]:
            continue
        up = Rotation.from_quat(q[0], scalar_first=True).inv().apply([0.0, 0.0, 1.0])
        angles.append(np.arccos(np.clip(f @ up, -1.0, 1.0)))
    return float(np.degrees(np.sqrt(np.mean(np.square(angles))))) if angles else None


#: The truth's own attitude error [deg] added to the filters' covariance for NEES: optical motion
#: capture gives orientation to ~0.1-0.2 deg (marker noise, body flex, the marker-to-IMU alignment);
#: a simulated truth is exact, and the filters' sigmas there (0.3-1 deg) make the term negligible.
TRUTH_SIGMA_DEG = 0.15


def metrics(t_ns, q_est, q_true, P_att=None, truth_sigma_deg: float = TRUTH_SIGMA_DEG) -> dict:
    """Errors of an estimate against the truth at the same stamps: RMSE and max of roll, pitch, yaw,
    tilt and total angle [deg], heading drift [deg/min]; with the estimator's attitude covariance
    ``P_att`` (body-frame error, rad^2) also the NEES (3 dof) and its tilt part (2 dof, the world
    x/y components: what gravity observes, heading left out), each with the share inside its 95 %
    bound. The truth's own error (``truth_sigma_deg``, isotropic) is added to P_att: NEES compares
    the estimate with a reference that is itself uncertain."""
    Rotation = scipy_rotation()
    e_rpy = np.degrees(euler_errors(q_est, q_true))
    e_vec = attitude_errors(q_est, q_true)
    total = np.degrees(np.linalg.norm(e_vec, axis=1))
    tilt = np.degrees(tilt_errors(q_est, q_true))
    minutes = (t_ns - t_ns[0]) * 1e-9 / 60.0
    drift = float(np.polyfit(minutes, e_rpy[:, 2], 1)[0]) if t_ns.size > 2 else float("nan")
    m = {
        "rmse_deg": {"roll": float(np.sqrt(np.mean(e_rpy[:, 0] ** 2))), "pitch": float(np.sqrt(np.mean(e_rpy[:, 1] ** 2))),
                     "yaw": float(np.sqrt(np.mean(e_rpy[:, 2] ** 2))), "total": float(np.sqrt(np.mean(total**2))),
                     "tilt": float(np.sqrt(np.mean(tilt**2)))},
        "max_deg": {"roll": float(np.abs(e_rpy[:, 0]).max()), "pitch": float(np.abs(e_rpy[:, 1]).max()),
                    "yaw": float(np.abs(e_rpy[:, 2]).max()), "total": float(total.max()), "tilt": float(tilt.max())},
        "heading_drift_deg_per_min": drift,
    }
    if P_att is not None:
        P = P_att + np.eye(3) * np.radians(truth_sigma_deg) ** 2
        nees = np.einsum("ni,nij,nj->n", e_vec, np.linalg.inv(P), e_vec)
        m["nees_mean"] = float(np.mean(nees))
        m["nees_inside_95"] = float(np.mean(nees < 7.815))  # chi-square 3 dof, 95 %
        # Tilt: the error and covariance in world axes (the true body-to-world rotation), x and y.
        Rt = Rotation.from_quat(q_true, scalar_first=True).as_matrix()
        e_w = np.einsum("nij,nj->ni", Rt, e_vec)[:, :2]
        P_w = (Rt @ P @ np.swapaxes(Rt, 1, 2))[:, :2, :2]
        nees_t = np.einsum("ni,nij,nj->n", e_w, np.linalg.inv(P_w), e_w)
        m["nees_tilt_inside_95"] = float(np.mean(nees_t < 5.991))  # chi-square 2 dof, 95 %
        m["nees_truth_sigma_deg"] = truth_sigma_deg
    return m
