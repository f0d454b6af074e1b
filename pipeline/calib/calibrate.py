"""Calibration from static data: segments -> uniform pieces -> Allan deviation -> five-term fits.

Pure computation on arrays (no files). Timestamp jitter is ignored where it is small (the samples
are taken as uniform at the median interval); gaps of up to ``max_fill_samples`` missing samples
(and NaN samples) are filled by linear interpolation, longer gaps split a segment, and each is
counted in ``notes`` so the output says what was done.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.calib.allan import AllanResult, allan_deviation, with_confidence
from pipeline.calib.noise_fit import NoiseFit, noise_terms
from pipeline.calib.static_segments import Segment, static_segments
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


def calibrate(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, taus_count: int = 100,
              min_segment_s: float = 10.0, min_static_s: float = 60.0, max_fill_samples: int = 5) -> CalibrationResult:
    t_ns = np.asarray(t_ns, dtype=np.int64)
    gyro = np.asarray(gyro, dtype=np.float64)
    accel = np.asarray(accel, dtype=np.float64)
    notes: list[str] = []
    if t_ns.size < 100:
        raise CalibrationError(f"only {t_ns.size} IMU samples: record at least {min_static_s:.0f} s motionless")
    finite = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    n_nan = int((~finite).sum())
    if n_nan:
        if n_nan > 0.5 * t_ns.size:
            raise CalibrationError(f"{n_nan} of {t_ns.size} IMU samples are NaN or infinite: nothing to calibrate")
        notes.append(f"{n_nan} samples with NaN/inf were treated as missing")
    sat = _saturated(gyro) | _saturated(accel)
    if sat.any():
        notes.append(f"{int(sat.sum())} samples sit at the sensor's limits (saturated); their windows are not static")
    dt_ns = float(np.median(np.diff(t_ns)))
    rate = 1e9 / dt_ns
    g_clean = np.where(finite[:, None] & ~sat[:, None], gyro, np.nan)
    a_clean = np.where(finite[:, None] & ~sat[:, None], accel, np.nan)
    # The detector needs finite values: saturated samples get a wild value so that their windows fail;
    # NaN samples get the median so that a few of them do not break a segment (they are then filled
    # or split like any missing sample).
    det_g = np.where(sat[:, None], 1e3, np.where(finite[:, None], gyro, np.nanmedian(g_clean, axis=0)))
    det_a = np.where(sat[:, None], 1e3, np.where(finite[:, None], accel, np.nanmedian(a_clean, axis=0)))
    segs = static_segments(t_ns, det_g, det_a, min_duration_s=min_segment_s)
    if not segs:
        raise CalibrationError(
            f"no static part of at least {min_segment_s:.0f} s in {t_ns.size / rate:.0f} s of data: the IMU moved "
            "throughout; use a log with the IMU motionless (a calibration log, or a flight with a still start), "
            "or lower --min-segment")
    static_s = sum(s.samples for s in segs) / rate
    if static_s < min_static_s:
        raise CalibrationError(
            f"only {static_s:.0f} s of static data in {len(segs)} segment(s); at least {min_static_s:.0f} s are "
            "needed (white noise needs minutes, bias instability and random walk need hours)")
    pieces: dict[str, list[np.ndarray]] = {"gyro": [], "accel": []}
    filled = splits = 0
    both = np.concatenate([g_clean, a_clean], axis=1)
    for seg in segs:
        ps, f, sp = uniform_pieces(t_ns, both, seg, dt_ns, max_fill_samples)
        filled += f
        splits += sp
        for p in ps:
            pieces["gyro"].append(p[:, :3])
            pieces["accel"].append(p[:, 3:])
    if filled:
        notes.append(f"{filled} missing samples in short gaps (<= {max_fill_samples}) were filled by linear interpolation")
    if splits:
        notes.append(f"{splits} longer gaps split static segments (not bridged)")
    jitter = float(np.std(np.diff(t_ns)[np.diff(t_ns) < 1.5 * dt_ns])) / dt_ns
    if jitter > 0.01:
        notes.append(f"timestamp jitter is {100 * jitter:.1f} % of the sample interval; samples were taken as uniform")
    allan, fits = {}, {}
    for sensor in SENSORS:
        ps = pieces[sensor]
        longest = max(p.shape[0] for p in ps)
        res = with_confidence(allan_deviation(ps, rate, taus_count=taus_count))
        octave = 2 ** np.arange(0, int(np.log2(max((longest - 1) // 2, 1))) + 1)
        oct_res = with_confidence(allan_deviation(ps, rate, m=octave))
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
