"""Calibration from static data: segments -> uniform pieces -> Allan deviation -> five-term fits.

Pure computation on arrays (no files). Timestamp jitter is ignored where it is small (the samples
are taken as uniform at the median interval); gaps of up to ``max_fill_samples`` missing samples
(and NaN samples) are filled by linear interpolation, longer gaps split a segment, and each is
counted in ``notes`` so the output says what was done.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.calib.allan import AllanResult, allan_from_sums, column_sums, log_spaced_m, with_confidence
from pipeline.calib.noise_fit import NoiseFit, noise_terms
from pipeline.calib.static_segments import Segment, WindowStats, gap_windows, segments_from_windows, window_mean_var, window_size
from pipeline.errors import FlightfuseError

SENSORS = ("gyro", "accel")
AXES = ("x", "y", "z")


class CalibrationError(FlightfuseError):
    """The data cannot give a calibration; the message says what is missing and what to do."""


@dataclass
class CalibrationResult:
    rate_hz: float
    segments: list[Segment]
    static_s: float
    allan: dict[str, AllanResult]  # per sensor, columns x, y, z
    fits: dict[str, list[NoiseFit]]  # per sensor, per axis
    notes: list[str] = field(default_factory=list)


def uniform_pieces(t_ns: np.ndarray, values: np.ndarray, seg: Segment, dt_ns: float,
                   max_fill_samples: int = 5) -> tuple[list[np.ndarray], int, int]:
    """Split a segment at gaps longer than ``max_fill_samples``; fill shorter gaps and NaNs linearly.

    Returns (pieces, filled sample count, splits).
    """
    t = t_ns[seg.start: seg.stop]
    v = values[seg.start: seg.stop]
    good = np.all(np.isfinite(v), axis=1)
    t, v = t[good], v[good]
    if t.size < 2:
        return [], 0, 0
    k = np.round((t - t[0]) / dt_ns).astype(np.int64)  # sample index on the nominal grid
    step = np.diff(k)
    breaks = np.nonzero(step > max_fill_samples + 1)[0]
    pieces, filled = [], 0
    bounds = np.concatenate([[0], breaks + 1, [t.size]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < 2:
            continue
        kk = k[a:b] - k[a]
        grid = np.arange(kk[-1] + 1)
        if grid.size != kk.size:
            piece = np.stack([np.interp(grid, kk, v[a:b, c]) for c in range(v.shape[1])], axis=1)
            filled += grid.size - np.unique(kk).size
        else:
            piece = v[a:b]
        pieces.append(piece)
    return pieces, filled, int(breaks.size)


COLUMNS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")


class ArrayColumns:
    """An IMU record in memory as a column source for :func:`calibrate_columns`."""

    def __init__(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        self.t_ns = np.asarray(t_ns, dtype=np.int64)
        self.values = {name: (gyro if name.startswith("gyro") else accel)[:, "xyz".index(name[-1])]
                       for name in COLUMNS}

    def times(self) -> np.ndarray:
        return self.t_ns

    def column(self, name: str) -> np.ndarray:
        return np.array(self.values[name], dtype=np.float64)  # a fresh copy: the caller may modify it


def calibrate(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, taus_count: int = 100,
              min_segment_s: float = 10.0, min_static_s: float = 60.0, max_fill_samples: int = 5) -> CalibrationResult:
    """Calibration of an IMU record in memory (see :func:`calibrate_columns`)."""
    return calibrate_columns(ArrayColumns(t_ns, np.asarray(gyro, dtype=np.float64), np.asarray(accel, dtype=np.float64)),
                             taus_count, min_segment_s, min_static_s, max_fill_samples)


def _interval_stats(t_ns: np.ndarray, chunk: int = 1 << 20) -> tuple[float, float]:
    """The median sample interval [ns] (exact: intervals are integers, counted per value) and the
    jitter, the std of the intervals under 1.5 medians as a fraction of the median; in chunks, so
    that no second record-long array is made."""
    values: dict[int, int] = {}
    for i in range(0, t_ns.size - 1, chunk):
        d = np.diff(t_ns[i: i + chunk + 1])
        u, c = np.unique(d, return_counts=True)
        for v, k in zip(u.tolist(), c.tolist()):
            values[v] = values.get(v, 0) + k
    keys = np.array(sorted(values), dtype=np.int64)
    cum = np.cumsum([values[k] for k in keys.tolist()])
    total = int(cum[-1])
    # numpy's median of an even count is the mean of the two middle values.
    lo = keys[np.searchsorted(cum, (total - 1) // 2 + 1)]
    hi = keys[np.searchsorted(cum, total // 2 + 1)]
    dt = 0.5 * (float(lo) + float(hi))
    small = keys < 1.5 * dt
    k, c = keys[small].astype(np.float64), np.array([values[v] for v in keys[small].tolist()], dtype=np.float64)
    mean = float(np.sum(k * c) / c.sum()) if c.sum() else 0.0
    var = float(np.sum(c * (k - mean) ** 2) / c.sum()) if c.sum() else 0.0
    return dt, float(np.sqrt(var)) / dt


def _piece_plans(t_ns: np.ndarray, good: np.ndarray, seg: Segment, dt_ns: float,
                 max_fill_samples: int, chunk: int = 1 << 20) -> tuple[list[tuple], int, int]:
    """What :func:`uniform_pieces` does, as plans that any column can be cut by: (slice,) for a run of
    consecutive good samples, (sample indices, grid positions, grid size) where samples are missing
    and are filled by interpolation. Returns (plans, filled, splits). The grid positions are worked
    out in chunks and kept only where a piece needs them (a clean record needs none)."""
    ok = good[seg.start: seg.stop]
    idx = None if ok.all() else np.nonzero(ok)[0] + seg.start  # None: every sample of the segment
    m = seg.samples if idx is None else idx.size
    if m < 2:
        return [], 0, 0

    def times(a: int, b: int) -> np.ndarray:
        return t_ns[seg.start + a: seg.start + b] if idx is None else t_ns[idx[a:b]]

    t0 = int(times(0, 1)[0])
    # Steps of the grid index k = round((t - t0) / dt) between consecutive kept samples, where not 1.
    odd_pos, odd_step = [], []
    prev = None
    for a in range(0, m, chunk):
        k = np.round((times(a, min(a + chunk, m)) - t0) / dt_ns).astype(np.int64)
        step = np.diff(k) if prev is None else np.diff(np.concatenate([[prev], k]))
        off = a if prev is None else a - 1
        w = np.nonzero(step != 1)[0]
        odd_pos.append(w + off)
        odd_step.append(step[w])
        prev = int(k[-1])
    pos, stp = np.concatenate(odd_pos), np.concatenate(odd_step)  # step between samples pos and pos + 1
    breaks = pos[stp > max_fill_samples + 1]
    plans, filled = [], 0
    bounds = np.concatenate([[0], breaks + 1, [m]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < 2:
            continue
        inner = (pos >= a) & (pos < b - 1)
        src = slice(seg.start + a, seg.start + b) if idx is None else idx[a:b]
        if not inner.any():  # consecutive grid positions: the samples as they are
            plans.append((src,) if idx is None or idx[b - 1] - idx[a] != b - a - 1 else
                         (slice(int(idx[a]), int(idx[b - 1]) + 1),))
            continue
        kk = np.round((times(a, b) - int(times(a, a + 1)[0])) / dt_ns).astype(np.int64)
        size = int(kk[-1]) + 1
        if size == kk.size:
            plans.append((src if idx is not None else np.arange(seg.start + a, seg.start + b),))
        else:
            plans.append((src if idx is not None else np.arange(seg.start + a, seg.start + b), kk, size))
            filled += size - np.unique(kk).size
    return plans, filled, int(breaks.size)


def _cut(col: np.ndarray, plan: tuple) -> np.ndarray:
    if len(plan) == 1:
        return col[plan[0]]  # a view for a slice
    src, kk, size = plan
    return np.interp(np.arange(size), kk, col[src])


def calibrate_columns(src, taus_count: int = 100, min_segment_s: float = 10.0, min_static_s: float = 60.0,
                      max_fill_samples: int = 5) -> CalibrationResult:
    """Segments, Allan deviations and five-term fits of an IMU record given as a column source
    (``times()`` -> int64 (n,), ``column(name)`` -> a fresh float64 (n,) for each of COLUMNS).

    The record is visited one column at a time, so that memory holds one column and its integral (or
    the times), never all six: a 24-h log at 400 Hz (35 M samples) then needs ~0.8 GB instead of ~10.
    The result equals the all-in-memory computation (the same windows, segments, pieces and sums)."""
    t_ns = np.asarray(src.times(), dtype=np.int64)
    n = t_ns.size
    notes: list[str] = []
    if n < 100:
        raise CalibrationError(f"only {n} IMU samples: record at least {min_static_s:.0f} s motionless")
    dt_ns, jitter = _interval_stats(t_ns)
    w = window_size(dt_ns * 1e-9)
    gaps = gap_windows(t_ns, w)
    del t_ns  # the times and a column are never held together: read again for the segments
    finite = np.ones(n, dtype=bool)
    sat = np.zeros(n, dtype=bool)
    for name in COLUMNS:
        col = src.column(name)
        finite &= np.isfinite(col)
        sat |= _saturated(col[:, None])
        del col
    n_nan = int((~finite).sum())
    if n_nan:
        if n_nan > 0.5 * n:
            raise CalibrationError(f"{n_nan} of {n} IMU samples are NaN or infinite: nothing to calibrate")
        notes.append(f"{n_nan} samples with NaN/inf were treated as missing")
    if sat.any():
        notes.append(f"{int(sat.sum())} samples sit at the sensor's limits (saturated); their windows are not static")
    rate = 1e9 / dt_ns
    good = finite & ~sat
    # The detector needs finite values: saturated samples get a wild value so that their windows fail;
    # NaN samples get the median so that a few of them do not break a segment (they are then filled
    # or split like any missing sample).
    means, variances = [], []
    for name in COLUMNS:
        col = src.column(name)
        if n_nan:
            col[~finite] = np.median(col[good]) if good.any() else 0.0
        col[sat] = 1e3
        m_, v_ = window_mean_var(col, w)
        means.append(m_)
        variances.append(v_)
        del col
    stats = WindowStats(w, dt_ns * 1e-9, np.stack(means[:3], axis=1), np.stack(means[3:], axis=1),
                        np.mean(variances[:3], axis=0), np.mean(variances[3:], axis=0), gaps)
    t_ns = np.asarray(src.times(), dtype=np.int64)
    segs = segments_from_windows(stats, t_ns, min_duration_s=min_segment_s)
    if not segs:
        raise CalibrationError(
            f"no static part of at least {min_segment_s:.0f} s in {n / rate:.0f} s of data: the IMU moved "
            "throughout; use a log with the IMU motionless (a calibration log, or a flight with a still start), "
            "or lower --min-segment")
    static_s = sum(s.samples for s in segs) / rate
    if static_s < min_static_s:
        raise CalibrationError(
            f"only {static_s:.0f} s of static data in {len(segs)} segment(s); at least {min_static_s:.0f} s are "
            "needed (white noise needs minutes, bias instability and random walk need hours)")
    plans, filled, splits = [], 0, 0
    for seg in segs:
        ps, f, sp = _piece_plans(t_ns, good, seg, dt_ns, max_fill_samples)
        plans += ps
        filled += f
        splits += sp
    if filled:
        notes.append(f"{filled} missing samples in short gaps (<= {max_fill_samples}) were filled by linear interpolation")
    if splits:
        notes.append(f"{splits} longer gaps split static segments (not bridged)")
    if jitter > 0.01:
        notes.append(f"timestamp jitter is {100 * jitter:.1f} % of the sample interval; samples were taken as uniform")
    del t_ns, finite, sat, good
    sizes = [p[0].stop - p[0].start if len(p) == 1 and isinstance(p[0], slice) else
             (p[2] if len(p) == 3 else p[0].size) for p in plans]
    longest, total = max(sizes), int(sum(sizes))
    tau0 = 1.0 / rate
    m_log = log_spaced_m(longest + 1, taus_count)
    octave = 2 ** np.arange(0, int(np.log2(max((longest - 1) // 2, 1))) + 1)
    allan, fits = {}, {}
    for sensor in SENSORS:
        sums_log, sums_oct = [], []
        counts_log = counts_oct = None
        for axis in AXES:
            col = src.column(f"{sensor}_{axis}")
            (s_log, c_log), (s_oct, c_oct) = column_sums([_cut(col, p) for p in plans], tau0, [m_log, octave])
            del col
            sums_log.append(s_log)
            sums_oct.append(s_oct)
            counts_log, counts_oct = c_log, c_oct
        res = with_confidence(allan_from_sums(m_log, np.stack(sums_log, axis=1), counts_log, tau0, total))
        oct_res = with_confidence(allan_from_sums(octave, np.stack(sums_oct, axis=1), counts_oct, tau0, total))
        allan[sensor] = res
        fits[sensor] = [noise_terms(res.tau, res.adev[:, c], res.edf[:, c], oct_res.tau, oct_res.adev[:, c],
                                    oct_res.edf[:, c]) for c in range(3)]
    return CalibrationResult(rate, segs, static_s, allan, fits, notes)


def _saturated(x: np.ndarray) -> np.ndarray:
    """Samples equal to the per-axis extreme that occur in runs of 3 or more (a clipped sensor)."""
    out = np.zeros(x.shape[0], dtype=bool)
    for c in range(x.shape[1]):
        col = x[:, c]
        fin = np.isfinite(col)
        if not fin.any():
            continue
        for extreme in (np.nanmax(col), np.nanmin(col)):
            at = fin & (col == extreme)
            if at.sum() >= 3:
                runs = at[:-2] & at[1:-1] & at[2:]
                if runs.any():
                    out |= at
    return out
