"""Camera-IMU time offset from the data: the shift that best aligns flow rotations with the gyro.

Consecutive ok flow measurements are chained into spans of ``span_pairs`` frame pairs (half a second
at 20 fps): over one frame interval a motor-vibration tone on the gyro integrates to a phase-dependent
error that would ripple the cost with the tone's period, while over a span the time signal (rate
change x shift x span) grows and the ripple does not. For a candidate shift d, the gyro's rotation
over [t0 + d, t1 + d] of each span is compared with the chained flow rotation; the robust sum of
squared differences is minimised over d (a grid, then a parabola through the best three points). This is the cross-correlation of the flow rotation rate with the
gyro rate, done on rotations so that irregular frame intervals need no resampling. The convention
is Kalibr's: t_imu = t_cam + timeshift_cam_imu.
"""

from __future__ import annotations

import numpy as np

from pipeline.so3 import matrix_to_rotvec, rotvec_to_matrix
from pipeline.vision.gyro_prior import GyroAttitude


def chain_spans(t0: np.ndarray, t1: np.ndarray, r: np.ndarray, ok: np.ndarray,
                span_pairs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compose runs of consecutive ok pairs (t1 of one = t0 of the next) into spans of rotations."""
    s0, s1, rs = [], [], []
    i, n = 0, t0.size
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and ok[j + 1] and t0[j + 1] == t1[j] and j + 1 - i < span_pairs:
            j += 1
        if j - i + 1 >= max(span_pairs // 2, 1):
            R = np.eye(3)
            for k in range(i, j + 1):
                R = R @ rotvec_to_matrix(r[k])
            s0.append(t0[i]), s1.append(t1[j]), rs.append(matrix_to_rotvec(R))
        i = j + 1
    return np.array(s0, np.int64), np.array(s1, np.int64), np.array(rs).reshape(-1, 3)


def estimate_time_offset(gyro: GyroAttitude, t0_cam: np.ndarray, t1_cam: np.ndarray, r_flow: np.ndarray,
                         ok: np.ndarray, search_s: float = 0.1, step_s: float = 0.002,
                         span_pairs: int = 10) -> tuple[float, float, int]:
    """(offset [s], 1-sigma [s], spans used); NaN when the flow does not constrain it."""
    ok = ok & np.all(np.isfinite(r_flow), axis=1)
    if ok.sum() < 20:
        return float("nan"), float("nan"), int(ok.sum())
    t0, t1, r = chain_spans(t0_cam, t1_cam, r_flow, ok, span_pairs)
    # Only spans with motion carry information about time.
    moving = np.linalg.norm(r, axis=1) > np.radians(0.5)
    if moving.sum() < 10:
        return float("nan"), float("nan"), int(moving.sum())
    t0, t1, r = t0[moving], t1[moving], r[moving]

    def cost(d: float) -> float:
        shift = int(round(d * 1e9))
        res = np.linalg.norm(gyro.relative(t0 + shift, t1 + shift) - r, axis=1)
        c = np.radians(0.2)
        return float(np.sum(np.where(res < c, res**2, 2 * c * res - c**2)))  # Huber

    grid = np.arange(-search_s, search_s + 1e-12, step_s)
    costs = np.array([cost(d) for d in grid])
    i = int(np.clip(np.argmin(costs), 1, grid.size - 2))
    c0, c1, c2 = costs[i - 1: i + 2]
    denom = c0 - 2 * c1 + c2
    if denom <= 0:
        return float(grid[i]), float("nan"), int(t0.size)
    best = grid[i] + 0.5 * step_s * (c0 - c2) / denom
    # Curvature of the cost -> 1-sigma, with the residual scale of the fit.
    resid = cost(best) / max(t0.size - 1, 1)
    sigma = float(np.sqrt(2.0 * resid / (denom / step_s**2))) if denom > 0 else float("nan")
    return float(best), sigma, int(t0.size)
