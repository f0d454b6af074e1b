"""The comparison the product is about: gyro-only, AHRS (gyro + accel), fused (gyro + accel + flow),
initialised from the motionless start, with metrics against truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.calib.static_segments import static_segments
from pipeline.estimation.eskf import FilterConfig, GyroNoise, run_filter
from pipeline.so3 import integrate_gyro, quat_from_matrix


@dataclass
class Initial:
    R0: np.ndarray
    bias: np.ndarray
    static_s: float
    heading_source: str
    notes: list[str] = field(default_factory=list)


def initialise(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, truth_q0: np.ndarray | None) -> Initial:
    """Bias, roll and pitch from the motionless start; heading from the first truth sample if any."""
    segs = static_segments(t_ns, gyro, accel, min_duration_s=2.0)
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
    return Initial(R0, bias, static_s, heading, notes)


def _entry(res) -> tuple:
    sig = np.sqrt(np.maximum(np.stack([res.P[:, 0, 0], res.P[:, 1, 1], res.P[:, 2, 2]], axis=1), 0.0))
    return quat_from_matrix(res.R), res.bias, sig, res.P[:, 0:3, 0:3]


def estimate_all(t_ns, gyro, accel, noise: GyroNoise, flow: dict | None, truth_q0=None,
                 peers: bool = True) -> tuple[dict, Initial, dict]:
    """All estimators over one record: {name: (q (n,4), bias (n,3), sigma_rpy (n,3) or None, P_att or None)};
    with ``peers`` also VQF and imufusion where installed."""
    init = initialise(t_ns, gyro, accel, truth_q0)
    out = {}
    q_imu = integrate_gyro(quat_from_matrix(init.R0), t_ns, gyro - init.bias)
    out["imu_only"] = (q_imu, np.tile(init.bias, (t_ns.size, 1)), None)
    P0 = np.diag([np.radians(1.0) ** 2] * 2 + [np.radians(1.0 if truth_q0 is not None else 180.0) ** 2]
                 + [max(noise.bias_instability, 1e-4) ** 2] * 3)
    info = {}
    for name, cfg in (("ahrs", FilterConfig(use_flow=False)), ("fused", FilterConfig(use_flow=True))):
        if name == "fused" and flow is None:
            continue
        res = run_filter(t_ns, gyro, accel, init.R0, init.bias, P0, noise, cfg, flow)
        out[name] = _entry(res)
        info[name] = {"flow_used": res.flow_used, "flow_rejected": res.flow_rejected, "accel_used": res.accel_used}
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


def metrics(t_ns, q_est, q_true, P_att=None) -> dict:
    e_rpy = np.degrees(euler_errors(q_est, q_true))
    e_vec = attitude_errors(q_est, q_true)
    total = np.degrees(np.linalg.norm(e_vec, axis=1))
    minutes = (t_ns - t_ns[0]) * 1e-9 / 60.0
    drift = float(np.polyfit(minutes, e_rpy[:, 2], 1)[0]) if t_ns.size > 2 else float("nan")
    m = {
        "rmse_deg": {"roll": float(np.sqrt(np.mean(e_rpy[:, 0] ** 2))), "pitch": float(np.sqrt(np.mean(e_rpy[:, 1] ** 2))),
                     "yaw": float(np.sqrt(np.mean(e_rpy[:, 2] ** 2))), "total": float(np.sqrt(np.mean(total**2)))},
        "max_deg": {"roll": float(np.abs(e_rpy[:, 0]).max()), "pitch": float(np.abs(e_rpy[:, 1]).max()),
                    "yaw": float(np.abs(e_rpy[:, 2]).max()), "total": float(total.max())},
        "heading_drift_deg_per_min": drift,
    }
    if P_att is not None:
        nees = np.einsum("ni,nij,nj->n", e_vec, np.linalg.inv(P_att), e_vec)
        m["nees_mean"] = float(np.mean(nees))
        m["nees_inside_95"] = float(np.mean(nees < 7.815))  # chi-square 3 dof, 95 %
    return m
