"""Camera-IMU time offset from the data: the shift that best aligns flow rotations with the gyro.

For a candidate shift d, the gyro's rotation over [t0 + d, t1 + d] is compared with each flow
measurement; the robust sum of squared differences is minimised over d (a grid, then a parabola
through the best three points). This is the cross-correlation of the flow rotation rate with the
gyro rate, done on rotations so that irregular frame intervals need no resampling. The convention
is Kalibr's: t_imu = t_cam + timeshift_cam_imu.
"""

from __future__ import annotations

import numpy as np

from pipeline.vision.gyro_prior import GyroAttitude


def estimate_time_offset(gyro: GyroAttitude, t0_cam: np.ndarray, t1_cam: np.ndarray, r_flow: np.ndarray,
                         ok: np.ndarray, search_s: float = 0.1, step_s: float = 0.002) -> tuple[float, float, int]:
    """(offset [s], 1-sigma [s], pairs used); NaN when the flow does not constrain it."""
    ok = ok & np.all(np.isfinite(r_flow), axis=1)
    if ok.sum() < 20:
        return float("nan"), float("nan"), int(ok.sum())
    t0, t1, r = t0_cam[ok], t1_cam[ok], r_flow[ok]
    # Only pairs with motion carry information about time.
    moving = np.linalg.norm(r, axis=1) > np.radians(0.05)
    if moving.sum() < 20:
        return float("nan"), float("nan"), int(moving.sum())
    t0, t1, r = t0[moving], t1[moving], r[moving]

    def cost(d: float) -> float:
        shift = int(round(d * 1e9))
        res = np.linalg.norm(gyro.relative(t0 + shift, t1 + shift) - r, axis=1)
        c = np.radians(0.05)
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
