"""The gyro's white noise in flight, from the floor of its spectrum while the vehicle moves.

A static calibration (Allan deviation of a log at rest) measures the sensor alone. In flight the
motors and propellers shake it: broadband vibration adds to the white noise, often several times
over (a consumer IMU on a multirotor: ~5x the angle random walk at rest). A filter that keeps the
static N then trusts the gyro too much between its measurements and blames the others (the flow,
gravity) for the disagreement.

The true rotation of a vehicle has almost no power above a few hertz, so the gyro's one-sided power
spectral density S(f) in a band well above that and below Nyquist is its noise:

    N^2 = S / 2     [rad^2/s^2/Hz],     the white-noise (ARW) level, sigma(tau) = N / sqrt(tau).

S is estimated from non-overlapping, linearly detrended, Hann-windowed frames of the moving samples
(Welch 1967), with the median over frames instead of the mean (robust to the frames of a sharp
manoeuvre; the median of a chi-square with 2 degrees of freedom is ln 2 times its mean), and then
the median over the band's frequencies (robust to the motors' tones, which fill a few bins only).
An on-chip low-pass filter below the band lowers the floor: the estimate then falls to the static
value, never below it (the caller takes the larger).

scipy.signal.welch computes the same per record; it is not used because the moving samples come in
many separate runs between motionless segments and one median over all their frames is wanted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The band searched for the noise floor, as fractions of the sampling rate (20-80 Hz at 200 Hz): above
#: a vehicle's own motion, below the anti-aliasing roll-off near Nyquist.
BAND = (0.1, 0.4)
FRAME_S = 1.28  # frame length [s] (256 samples at 200 Hz): 0.8-Hz bins
MIN_FRAMES = 20  # fewer moving frames than this: no estimate


@dataclass(frozen=True)
class MotionNoise:
    white: np.ndarray  # (3,) N per axis in motion [rad/s/sqrt(Hz)]
    frames: int  # frames the estimate is made of
    band_hz: tuple[float, float]


def moving_runs(mask: np.ndarray, min_length: int) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in ``mask`` at least ``min_length`` long."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    starts, stops = edges[0::2], edges[1::2]
    keep = (stops - starts) >= min_length
    return list(zip(starts[keep].tolist(), stops[keep].tolist()))


def detrend_linear(frames: np.ndarray) -> np.ndarray:
    """Each frame (axis 1 of a (count, n, axes) stack) less its least-squares line, as
    ``scipy.signal.detrend(frames, axis=1, type="linear")``. Written out because importing
    scipy.signal takes ~1.2 s (it pulls in scipy.stats), paid by every flow and fuse process whose
    filter setup measures the in-flight noise; the line is two sums a frame (centred abscissa:
    intercept = mean, slope = sum(t x) / sum(t^2))."""
    n = frames.shape[1]
    t = np.arange(n) - 0.5 * (n - 1)
    slope = np.einsum("n,knj->kj", t, frames) / float(t @ t)
    return frames - frames.mean(axis=1, keepdims=True) - t[None, :, None] * slope[:, None, :]


def gyro_white_in_motion(t_ns: np.ndarray, gyro: np.ndarray, moving: np.ndarray) -> MotionNoise | None:
    """The white-noise density N of each gyro axis while ``moving`` (a per-sample mask), from the
    median spectrum floor in BAND (see the module's docstring); None with too few moving frames."""
    if t_ns.size < 2:
        return None
    fs = 1e9 / float(np.median(np.diff(t_ns)))
    nper = max(int(round(FRAME_S * fs)), 32)
    runs = moving_runs(moving, nper)
    count = sum((b - a) // nper for a, b in runs)
    if count < MIN_FRAMES:
        return None
    frames = np.empty((count, nper, 3))
    i = 0
    for a, b in runs:
        k = (b - a) // nper
        frames[i:i + k] = gyro[a:a + k * nper].reshape(k, nper, 3)
        i += k
    win = np.hanning(nper)
    x = detrend_linear(frames) * win[None, :, None]
    spec = np.abs(np.fft.rfft(x, axis=1)) ** 2 * (2.0 / (fs * float(win @ win)))  # one-sided PSD per frame
    freq = np.fft.rfftfreq(nper, 1.0 / fs)
    band = (freq >= BAND[0] * fs) & (freq <= BAND[1] * fs)
    floor = np.median(np.median(spec[:, band, :], axis=0) / np.log(2.0), axis=0)
    return MotionNoise(np.sqrt(floor / 2.0), int(count), (BAND[0] * fs, BAND[1] * fs))
