"""The comparison the product is about: gyro-only, AHRS (gyro + accel), fused (gyro + accel + flow),
initialised from the motionless start, with metrics against truth."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from pipeline.calib.static_segments import static_segments
from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, run_filter
from pipeline.estimation.smoother import combine_two_filters, run_backward
from pipeline.so3 import integrate_gyro, quat_from_matrix


#: The horizon [s] over which a warm-up drift seen during the still start sets the extra bias random
#: walk: q = rate^2 * WARMUP_TIME_S (the walk moves by the drift of that time). A random walk has too
#: much short-term freedom for a smooth drift: longer horizons let gravity errors move the bias (on
#: three simulated warm-up flights 8-15 s was best; 60 s doubled the fused error), shorter ones lag it.
WARMUP_TIME_S = 10.0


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
               segs=None) -> Initial:
    """Bias, roll and pitch from the motionless start; heading from the first truth sample if any."""
    segs = static_segments(t_ns, gyro, accel, min_duration_s=2.0) if segs is None else segs
    notes = []
    if segs and segs[0].start == 0:
        sl = slice(segs[0].start, segs[0].stop)
        static_s = segs[0].samples / (1e9 / np.median(np.diff(t_ns)))
    else:
        n = int(np.searchsorted(t_ns, t_ns[0] + 1_000_000_000))
        sl = slice(0, max(n, 2))
        static_s = 0.0
        notes.append("no motionless start: bias 0, roll/pitch from the first second's accelerometer (unreliable)")
    bias = gyro[sl].mean(axis=0) if static_s > 0 else np.zeros(3)
    f = accel[sl].mean(axis=0)
    up_b = f / np.linalg.norm(f)
    tilt, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up_b])  # body up -> world up, yaw arbitrary
    R_tilt = tilt.as_matrix()
    if truth_q0 is not None:
        yaw_truth = Rotation.from_quat(truth_q0, scalar_first=True).as_euler("ZYX")[0]
        yaw_tilt = Rotation.from_matrix(R_tilt).as_euler("ZYX")[0]
        R0 = Rotation.from_euler("z", yaw_truth - yaw_tilt).as_matrix() @ R_tilt
        heading = "first ground-truth sample"
    else:
        R0 = R_tilt
        heading = "zero (no ground truth)"
    rate, rate_sigma = bias_drift_rate(t_ns[sl], gyro[sl]) if static_s > 0 else (None, None)
    return Initial(R0, bias, static_s, heading, notes, rate, rate_sigma)


def final_prior(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, fwd: FilterOutput,
                noise: GyroNoise, segs) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """The backward filter's prior at the last sample. Bias, roll and pitch from a motionless end where
    the flight has one (information the forward pass never had), else from the forward pass widened
    (tilt +2 deg; bias 0.5 deg/s, a consumer gyro's turn-on spread, so that the backward pass learns it
    afresh and its errors stay independent of the forward's). Heading: the forward's, widened by 10 deg
    about world up; no sensor here measures yaw, so the combination takes no heading from the backward
    pass (combine_two_filters). A wider heading prior makes the EKF's linearisation invent heading
    information (30 deg: backward heading errors of 30-40 deg with a 12-deg sigma on the demo)."""
    R_end, b_end = fwd.R[-1].copy(), fwd.bias[-1].copy()
    tilt_var = fwd.P[-1][0:2, 0:2].diagonal().max() + np.radians(2.0) ** 2
    bias_P = fwd.P[-1][3:6, 3:6] + np.eye(3) * max(noise.bias_instability, np.radians(0.5)) ** 2
    source = "forward pass (no motionless end)"
    if segs and segs[-1].stop >= t_ns.size:
        sl = slice(segs[-1].start, segs[-1].stop)
        b_end = gyro[sl].mean(axis=0)
        up_b = accel[sl].mean(axis=0)
        up_b /= np.linalg.norm(up_b)
        # Tilt the forward's final attitude onto the measured gravity, keeping its heading.
        tilt, _ = Rotation.align_vectors([up_b], [R_end.T @ np.array([0.0, 0.0, 1.0])])  # in body axes
        R_end = R_end @ tilt.as_matrix().T
        tilt_var = np.radians(1.0) ** 2
        bias_P = np.eye(3) * max(noise.bias_instability, 1e-4) ** 2
        source = "motionless end"
    P = np.zeros((6, 6))
    yaw_var = float(np.array([0.0, 0.0, 1.0]) @ R_end @ fwd.P[-1][0:3, 0:3] @ R_end.T @ np.array([0.0, 0.0, 1.0]))
    P[0:3, 0:3] = R_end.T @ np.diag([tilt_var, tilt_var, yaw_var + np.radians(10.0) ** 2]) @ R_end  # world -> body
    P[3:6, 3:6] = bias_P
    return R_end, b_end, P, source


@dataclass
class FilterSetup:
    """What every run of the filter over a record starts from."""

    segs: list
    still: np.ndarray  # per-sample motionless mask (zero-rate updates)
    init: Initial
    noise: GyroNoise  # with the warm-up term when the still start drifts
    P0: np.ndarray


def filter_setup(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, noise: GyroNoise,
                 truth_q0: np.ndarray | None) -> FilterSetup:
    """Motionless segments, still-start initialisation, warm-up check (its note in init.notes) and the
    initial covariance (heading 1 deg from truth, else unknown)."""
    segs = static_segments(t_ns, gyro, accel, min_duration_s=2.0)
    init = initialise(t_ns, gyro, accel, truth_q0, segs)
    psd, note = warmup_bias_psd(init, noise)
    if note:
        init.notes.append(note)
        noise = dataclasses.replace(noise, warmup_psd=psd)
    P0 = np.diag([np.radians(1.0) ** 2] * 2 + [np.radians(1.0 if truth_q0 is not None else 180.0) ** 2]
                 + [max(noise.bias_instability, 1e-4) ** 2] * 3)
    return FilterSetup(segs, motionless_mask(t_ns, segs), init, noise, P0)


def ahrs_attitude(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, noise: GyroNoise) -> np.ndarray:
    """The gyro + accelerometer filter alone (set up as in estimate_all), heading zero: (n, 3, 3)
    body -> world. The flow stage's tilt prior."""
    su = filter_setup(t_ns, gyro, accel, noise, None)
    # No tilt floor here: the floor keeps gravity's weight up (right for consistency), while a prior
    # for the flow's plane normal is best smooth (flow p99 error 0.052 deg with the floor, 0.05 bound).
    cfg = FilterConfig(use_flow=False, accel_tilt_floor_rad=0.0)
    return run_filter(t_ns, gyro, accel, su.init.R0, su.init.bias, su.P0, su.noise, cfg, None, su.still).R


def _entry(res) -> tuple:
    sig = np.sqrt(np.maximum(np.stack([res.P[:, 0, 0], res.P[:, 1, 1], res.P[:, 2, 2]], axis=1), 0.0))
    return quat_from_matrix(res.R), res.bias, sig, res.P[:, 0:3, 0:3]


def estimate_all(t_ns, gyro, accel, noise: GyroNoise, flow: dict | None, truth_q0=None,
                 peers: bool = True) -> tuple[dict, Initial, dict]:
    """All estimators over one record: {name: (q (n,4), bias (n,3), sigma_rpy (n,3) or None, P_att or None)};
    with ``peers`` also VQF and imufusion where installed."""
    su = filter_setup(t_ns, gyro, accel, noise, truth_q0)
    init, noise, still, P0 = su.init, su.noise, su.still, su.P0
    out = {}
    q_imu = integrate_gyro(quat_from_matrix(init.R0), t_ns, gyro - init.bias)
    out["imu_only"] = (q_imu, np.tile(init.bias, (t_ns.size, 1)), None)
    info = {}
    for name, cfg in (("ahrs", FilterConfig(use_flow=False)), ("fused", FilterConfig(use_flow=True))):
        if name == "fused" and flow is None:
            continue
        res = run_filter(t_ns, gyro, accel, init.R0, init.bias, P0, noise, cfg, flow, still)
        out[name] = _entry(res)
        info[name] = {"flow_used": res.flow_used, "flow_rejected": res.flow_rejected, "accel_used": res.accel_used,
                      "zero_rate_used": res.zero_rate_used,
                      "mean_noise_scale": {"accel": round(res.accel_noise_scale, 3)}}
        if cfg.use_flow:
            info[name]["mean_noise_scale"]["flow"] = round(res.flow_noise_scale, 3)
        if name == "fused":
            R_end, b_end, P_end, source = final_prior(t_ns, gyro, accel, res, noise, su.segs)
            bwd = run_backward(t_ns, gyro, accel, R_end, b_end, P_end, noise, cfg, flow, still)
            out["fused_smoothed"] = _entry(combine_two_filters(res, bwd, cfg.accel_tilt_floor_rad))
            info["fused_smoothed"] = {"backward_prior": source, "flow_used_backward": bwd.flow_used,
                                      "flow_rejected_backward": bwd.flow_rejected, "accel_used_backward": bwd.accel_used,
                                      "zero_rate_used_backward": bwd.zero_rate_used}
    out["imu_only"] = out["imu_only"] + (None,)
    if peers:
        from pipeline.estimation.peers import run_imufusion, run_vqf

        rate = 1e9 / float(np.median(np.diff(t_ns)))
        k = min(int(init.static_s * rate), t_ns.size - 1)
        for name, fn in (("vqf", run_vqf), ("imufusion", run_imufusion)):
            res = fn(t_ns, gyro, accel, init.bias, init.R0, k)
            if res is not None:
                out[name] = (res[0], res[1], None, None)
    return out, init, info


def attitude_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Body-frame error rotation vectors log(R_true^T R_est) (n, 3) [rad]."""
    Re = Rotation.from_quat(q_est, scalar_first=True)
    Rt = Rotation.from_quat(q_true, scalar_first=True)
    return (Rt.inv() * Re).as_rotvec()


def euler_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    e = Rotation.from_quat(q_est, scalar_first=True).as_euler("ZYX")[:, ::-1] - \
        Rotation.from_quat(q_true, scalar_first=True).as_euler("ZYX")[:, ::-1]
    return (e + np.pi) % (2 * np.pi) - np.pi


def tilt_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Inclination error [rad]: the angle between the estimated and the true vertical in the body
    frame, independent of heading (the figure AHRS papers report against motion capture, e.g. VQF's
    "inclination error" on BROAD)."""
    up_e = Rotation.from_quat(q_est, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    up_t = Rotation.from_quat(q_true, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    return np.arccos(np.clip(np.sum(up_e * up_t, axis=1), -1.0, 1.0))


def truth_alignment(t_truth_ns: np.ndarray, q_truth: np.ndarray, t_ns: np.ndarray,
                    gyro: np.ndarray) -> tuple[np.ndarray, float, int, float]:
    """The constant rotation R (truth body axes -> IMU axes) that best maps the truth's body rates onto
    the gyro's (Kabsch, scipy's align_vectors, on high-passed rates: the gyro bias, constant or
    drifting slowly, is taken out by the high-pass), its angle [deg], the number of rate samples used
    and the angle's standard error [deg]. Motion capture tracks a marker body whose axes are set by hand, not the IMU's."""
    tt = np.asarray(t_truth_ns, dtype=np.int64)
    if tt.size < 10:
        return np.eye(3), 0.0, 0, float("inf")
    Rt = Rotation.from_quat(q_truth, scalar_first=True)
    dt = np.diff(tt) * 1e-9
    ok = dt > 0
    w_truth = (Rt[:-1].inv() * Rt[1:]).as_rotvec()[ok] / dt[ok, None]  # body rates between samples
    tm = (tt[:-1] + np.diff(tt) // 2)[ok]
    w_imu = np.stack([np.interp(tm, t_ns, gyro[:, i]) for i in range(3)], axis=1)
    # High-pass both (a centred 10-s mean removed): a bias that drifts after the still start would
    # otherwise read as a rotation of the axes (1.1 deg on a simulated warm-up flight).
    rate = 1e9 / float(np.median(np.diff(tm)))
    win = max(int(round(10.0 * rate)), 3)
    w_truth = w_truth - uniform_filter1d(w_truth, win, axis=0, mode="nearest")
    w_imu = w_imu - uniform_filter1d(w_imu, win, axis=0, mode="nearest")
    use = np.linalg.norm(w_truth, axis=1) > 0.05  # rotations well above the gyro noise
    if use.sum() < 100:  # not enough rotation to tell the axes apart
        return np.eye(3), 0.0, int(use.sum()), float("inf")
    R, _ = Rotation.align_vectors(w_imu[use], w_truth[use])
    # Its standard error: residual variance over the rates' excitation, sum(|w|^2 I - w w^T).
    wt = w_truth[use]
    res = w_imu[use] - R.apply(wt)
    excitation = np.sum(wt**2) * np.eye(3) - wt.T @ wt
    sigma = np.sqrt(np.mean(res**2) * np.linalg.eigvalsh(np.linalg.inv(excitation)).max())
    return R.as_matrix(), float(np.degrees(R.magnitude())), int(use.sum()), float(np.degrees(sigma))


def metrics(t_ns, q_est, q_true, P_att=None) -> dict:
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
        nees = np.einsum("ni,nij,nj->n", e_vec, np.linalg.inv(P_att), e_vec)
        m["nees_mean"] = float(np.mean(nees))
        m["nees_inside_95"] = float(np.mean(nees < 7.815))  # chi-square 3 dof, 95 %
    return m
