"""Static segments: where the IMU did not move, found from the data alone.

A windowed test in the spirit of the SHOE / GLRT zero-velocity detectors (Skog et al., "Zero-velocity
detection - an algorithm evaluation", IEEE TBME 57(11), 2010), made robust for calibration logs:
per window of ``window_s`` the within-window variances of gyro and accelerometer are compared with
the sensor's own noise level (estimated from the quietest windows), the window-mean rate with the
segment's bias, and the specific-force magnitude with gravity. Static windows are merged into
segments; a bump splits a segment (the parts on either side are kept if long enough); a slow tilt
shows up in the mean rate and ends the segment. Gaps longer than ``max_gap_s`` also end a segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.constants import GRAVITY

#: Absolute limits a window must stay under, whatever the noise estimate says (a log that moves all
#: the time must not be declared static because its quietest windows are loud).
MAX_GYRO_STD = 0.05  # rad/s
MAX_ACCEL_STD = 0.3  # m/s^2
MAX_ACCEL_NORM_ERROR = 0.05 * GRAVITY


@dataclass(frozen=True)
class Segment:
    start: int  # first sample index
    stop: int  # one past the last sample index
    start_ns: int
    end_ns: int

    @property
    def samples(self) -> int:
        return self.stop - self.start


def static_segments(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, window_s: float = 1.0,
                    min_duration_s: float = 10.0, variance_factor: float = 3.0,
                    max_gap_s: float = 0.5) -> list[Segment]:
    """Static segments of an IMU record (t_ns sorted, gyro [rad/s], accel [m/s^2])."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = t_ns.size
    if n < 4:
        return []
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    w = max(int(round(window_s / dt)), 4)
    n_win = n // w
    if n_win < 1:
        return []
    cut = n_win * w
    g = np.asarray(gyro[:cut], dtype=np.float64).reshape(n_win, w, 3)
    a = np.asarray(accel[:cut], dtype=np.float64).reshape(n_win, w, 3)
    g_mean = g.mean(axis=1)
    a_mean = a.mean(axis=1)
    g_var = g.var(axis=1).mean(axis=1)
    a_var = a.var(axis=1).mean(axis=1)
    # Noise level: the quietest windows are static ones (a calibration log is all quiet).
    quiet = max(n_win // 10, 1)
    g_noise = np.sort(g_var)[:quiet].mean()
    a_noise = np.sort(a_var)[:quiet].mean()
    static = (g_var <= variance_factor * g_noise) & (a_var <= variance_factor * a_noise)
    static &= (np.sqrt(g_var) < MAX_GYRO_STD) & (np.sqrt(a_var) < MAX_ACCEL_STD)
    static &= np.abs(np.linalg.norm(a_mean, axis=1) - GRAVITY) < MAX_ACCEL_NORM_ERROR
    # Rotation: the window-mean rate must stay at the bias (median over static windows) within the
    # noise of a window mean (plus a margin for bias drift).
    if static.any():
        bias = np.median(g_mean[static], axis=0)
        tol = 6.0 * np.sqrt(g_noise / w) + 2e-3
        static &= np.all(np.abs(g_mean - bias) < tol, axis=1)
    # Long timing gaps end the static run there (short ones are filled later, see calibrate).
    gaps = np.diff(t_ns) > max_gap_s * 1e9
    gap_win = np.zeros(n_win, dtype=bool)
    gap_idx = np.nonzero(gaps[: cut - 1])[0] // w
    gap_win[gap_idx] = True

    segments = []
    i = 0
    min_windows = max(int(np.ceil(min_duration_s / (w * dt))), 1)
    while i < n_win:
        if not static[i]:
            i += 1
            continue
        j = i
        while j + 1 < n_win and static[j + 1] and not gap_win[j]:
            j += 1
        if j - i + 1 >= min_windows:
            start, stop = i * w, (j + 1) * w
            segments.append(Segment(start, stop, int(t_ns[start]), int(t_ns[stop - 1])))
        i = j + 1
    return segments
