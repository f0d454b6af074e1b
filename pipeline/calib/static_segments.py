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

import numba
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


@dataclass
class WindowStats:
    """Per-window statistics of an IMU record that the detector needs: means per axis, the mean of
    the per-axis variances per sensor, and whether a long timing gap falls in the window. They can be
    accumulated one axis at a time (:func:`window_mean_var`), so a record longer than memory is
    detected column by column."""

    w: int  # samples per window
    dt: float  # median sample interval [s]
    g_mean: np.ndarray  # (n_win, 3)
    a_mean: np.ndarray  # (n_win, 3)
    g_var: np.ndarray  # (n_win,) mean over the axes of the within-window variance
    a_var: np.ndarray
    gap_win: np.ndarray  # (n_win,) bool


@numba.njit(cache=True)
def window_mean_var(col, w):
    """Mean and (population) variance of each complete window of ``w`` samples of one column, as
    numpy's mean / var over the reshaped windows compute them (two passes per window)."""
    n_win = col.shape[0] // w
    mean = np.empty(n_win)
    var = np.empty(n_win)
    for j in range(n_win):
        s = 0.0
        for i in range(j * w, (j + 1) * w):
            s += col[i]
        mu = s / w
        q = 0.0
        for i in range(j * w, (j + 1) * w):
            d = col[i] - mu
            q += d * d
        mean[j] = mu
        var[j] = q / w
    return mean, var


def window_size(dt: float, window_s: float = 1.0) -> int:
    return max(int(round(window_s / dt)), 4)


def gap_windows(t_ns: np.ndarray, w: int, max_gap_s: float = 0.5, chunk: int = 1 << 22) -> np.ndarray:
    """Windows in which a timing gap longer than ``max_gap_s`` starts (in chunks: no second
    record-long array)."""
    n_win = t_ns.size // w
    cut = n_win * w
    gap_win = np.zeros(n_win, dtype=bool)
    for a in range(0, max(cut - 1, 0), chunk):
        b = min(a + chunk, cut - 1)
        gaps = np.nonzero(np.diff(t_ns[a: b + 1]) > max_gap_s * 1e9)[0] + a
        gap_win[gaps // w] = True
    return gap_win


def static_segments(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, window_s: float = 1.0,
                    min_duration_s: float = 10.0, variance_factor: float = 3.0,
                    max_gap_s: float = 0.5) -> list[Segment]:
    """Static segments of an IMU record (t_ns sorted, gyro [rad/s], accel [m/s^2])."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = t_ns.size
    if n < 4:
        return []
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    w = window_size(dt, window_s)
    n_win = n // w
    if n_win < 1:
        return []
    cols = [window_mean_var(np.ascontiguousarray(x[:, c], dtype=np.float64), w) for x in (gyro, accel) for c in range(3)]
    stats = WindowStats(w, dt, np.stack([m for m, _ in cols[:3]], axis=1), np.stack([m for m, _ in cols[3:]], axis=1),
                        np.mean([v for _, v in cols[:3]], axis=0), np.mean([v for _, v in cols[3:]], axis=0),
                        gap_windows(t_ns, w, max_gap_s))
    return segments_from_windows(stats, t_ns, min_duration_s, variance_factor)


def segments_from_windows(stats: WindowStats, t_ns: np.ndarray, min_duration_s: float = 10.0,
                          variance_factor: float = 3.0) -> list[Segment]:
    """The static segments from the window statistics (``t_ns`` only for the segments' times)."""
    w, dt = stats.w, stats.dt
    g_mean, a_mean, g_var, a_var, gap_win = stats.g_mean, stats.a_mean, stats.g_var, stats.a_var, stats.gap_win
    n_win = g_var.size
    if n_win < 1:
        return []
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
