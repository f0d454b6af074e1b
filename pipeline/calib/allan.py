"""Overlapping Allan deviation with chi-square confidence intervals, for several axes and segments.

Overlapping Allan variance (IEEE Std 1139, NIST SP 1065 eq. 11), on the integral ``x`` of the rate
``y`` sampled every ``tau0``:

    AVAR(m tau0) = sum_{i=0}^{N-2m-1} (x[i+2m] - 2 x[i+m] + x[i])^2 / (2 (m tau0)^2 (N - 2m))

with ``x = [0, cumsum(y) * tau0]`` exactly as ``allantools.oadev`` builds it, so the values agree with
allantools to ~1e-12. One integral is shared by every tau and axis and a numba kernel makes one pass
per tau. The mean is removed before integrating (AVAR is blind to it) so that accelerometer axes
carrying gravity keep their precision. Several static segments are pooled without bridging their
gaps: each contributes its sums and its number of terms.

Confidence intervals use the equivalent degrees of freedom of Greenhall & Riley
(``allantools.edf_greenhall``), with the noise type at each tau identified from the local slope of
the curve, and chi-square quantiles (``allantools.confidence_interval``), not ``dev / sqrt(n)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import allantools
import numba
import numpy as np


def log_spaced_m(n_samples: int, count: int = 100, m_min: int = 1, max_fraction: float = 0.5) -> np.ndarray:
    """About ``count`` log-spaced averaging factors from ``m_min`` to a fraction of the usable length."""
    m_max = min(max(int((n_samples - 1) * max_fraction) // 2, m_min), (n_samples - 1) // 2)
    if m_max < m_min:
        return np.zeros(0, dtype=np.int64)
    m = np.unique(np.round(np.geomspace(m_min, m_max, count)).astype(np.int64))
    return m[m >= 1]


@numba.njit(cache=True, parallel=True)
def _second_difference_sums(xt, m_values):
    """sum_i (x[i+2m] - 2 x[i+m] + x[i])^2 for each m and row of xt (k, n): returns (len(m), k)."""
    k, n = xt.shape
    nm = m_values.shape[0]
    out = np.zeros((nm, k))
    for jc in numba.prange(nm * k):
        j = jc // k
        c = jc % k
        m = m_values[j]
        terms = n - 2 * m
        if terms <= 0:
            continue
        row = xt[c]
        s = 0.0
        for i in range(terms):
            d = row[i + 2 * m] - 2.0 * row[i + m] + row[i]
            s += d * d
        out[j, c] = s
    return out


def integrate_rate(y: np.ndarray, tau0: float, remove_mean: bool = True) -> np.ndarray:
    """x = [0, cumsum(y) tau0] per column (the phase of allantools' frequency2phase)."""
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    if remove_mean:
        y = y - y.mean(axis=0, keepdims=True)
    x = np.empty((y.shape[0] + 1, y.shape[1]))
    x[0] = 0.0
    np.cumsum(y, axis=0, out=x[1:])
    x[1:] *= tau0
    return x


@dataclass(frozen=True)
class AllanResult:
    """ADEV per tau and column, with the number of terms and 1-sigma (68.3 %) chi-square bounds."""

    tau: np.ndarray  # (t,) seconds
    m: np.ndarray  # (t,) averaging factors
    adev: np.ndarray  # (t, k)
    n: np.ndarray  # (t,) number of second differences (pooled over segments)
    n_samples: int
    adev_lo: np.ndarray | None = None
    adev_hi: np.ndarray | None = None
    edf: np.ndarray | None = None
    alpha: np.ndarray | None = None  # noise type (power-law exponent) used for the EDF


def allan_deviation(segments: list[np.ndarray], rate_hz: float, m: np.ndarray | None = None,
                    taus_count: int = 100, remove_mean: bool = True) -> AllanResult:
    """Overlapping ADEV of one or more uniformly sampled segments, each (n_i, k) rates.

    Averaging factors default to ~``taus_count`` log-spaced values up to half the longest segment.
    """
    tau0 = 1.0 / rate_hz
    segments = [np.atleast_2d(np.asarray(s, dtype=np.float64).T).T if np.ndim(s) == 1 else np.asarray(s, float)
                for s in segments]
    longest = max(s.shape[0] for s in segments)
    if m is None:
        m = log_spaced_m(longest + 1, taus_count)
    m = np.asarray(m, dtype=np.int64)
    k = segments[0].shape[1]
    sums = np.zeros((m.size, k))
    counts = np.zeros(m.size, dtype=np.int64)
    for seg in segments:
        x = integrate_rate(seg, tau0, remove_mean)
        sums += _second_difference_sums(np.ascontiguousarray(x.T), m)
        counts += np.maximum(x.shape[0] - 2 * m, 0)
    keep = counts > 0
    m, sums, counts = m[keep], sums[keep], counts[keep]
    tau = m * tau0
    adev = np.sqrt(sums / (2.0 * counts[:, None])) / tau[:, None]
    return AllanResult(tau=tau, m=m, adev=adev, n=counts, n_samples=int(sum(s.shape[0] for s in segments)))


@numba.njit(cache=True)
def _integrate_in_place(y, mean, tau0):
    """Overwrite ``y`` with x[1:], x = [0, cumsum(y - mean) tau0] (integrate_rate for one column; x[0]
    = 0 is implicit). The same sequential sum as numpy's cumsum, so the same bits, without a second
    array: for a 24-h log at 400 Hz the integral is 280 MB a column."""
    s = 0.0
    for i in range(y.shape[0]):
        s += y[i] - mean
        y[i] = s
    for i in range(y.shape[0]):
        y[i] *= tau0


@numba.njit(cache=True, parallel=True)
def _second_difference_sums_implicit(z, m_values):
    """_second_difference_sums for one row x = [0, z]: sum_i (x[i+2m] - 2 x[i+m] + x[i])^2 per m."""
    n = z.shape[0] + 1
    nm = m_values.shape[0]
    out = np.zeros(nm)
    for j in numba.prange(nm):
        m = m_values[j]
        terms = n - 2 * m
        if terms <= 0:
            continue
        d = z[2 * m - 1] - 2.0 * z[m - 1]  # i = 0: x[0] = 0
        s = d * d
        for i in range(1, terms):
            d = z[i + 2 * m - 1] - 2.0 * z[i + m - 1] + z[i - 1]
            s += d * d
        out[j] = s
    return out


def column_sums(pieces: list[np.ndarray], tau0: float, m_sets: list[np.ndarray],
                remove_mean: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """For one column given as uniformly sampled pieces (1-D), the second-difference sums and term
    counts of each set of averaging factors: what :func:`allan_deviation` pools, with one integral
    per piece shared by every set. Each piece is integrated in place (its values are overwritten:
    pass views of a column that is not needed afterwards, or copies), so memory holds the column
    alone: a column of a 24-h log at 400 Hz is 280 MB, all six and their integrals would be 3.3 GB."""
    out = [(np.zeros(m.size), np.zeros(m.size, dtype=np.int64)) for m in m_sets]
    for y in pieces:
        if not (isinstance(y, np.ndarray) and y.dtype == np.float64 and y.flags.c_contiguous and y.flags.writeable):
            y = np.array(y, dtype=np.float64)
        _integrate_in_place(y, float(y.mean()) if remove_mean else 0.0, tau0)
        for (sums, counts), m in zip(out, m_sets):
            m = np.asarray(m, dtype=np.int64)
            sums += _second_difference_sums_implicit(y, m)
            counts += np.maximum(y.size + 1 - 2 * m, 0)
    return out


def allan_from_sums(m: np.ndarray, sums: np.ndarray, counts: np.ndarray, tau0: float, n_samples: int) -> AllanResult:
    """The :class:`AllanResult` of pooled sums (t, k) and counts (t,) (the end of :func:`allan_deviation`)."""
    keep = counts > 0
    m, sums, counts = np.asarray(m)[keep], sums[keep], counts[keep]
    tau = m * tau0
    adev = np.sqrt(sums / (2.0 * counts[:, None])) / tau[:, None]
    return AllanResult(tau=tau, m=m, adev=adev, n=counts, n_samples=int(n_samples))


def noise_alpha_from_slope(tau: np.ndarray, adev: np.ndarray) -> np.ndarray:
    """Power-law noise exponent alpha at each tau from the local log-log slope mu of AVAR:
    alpha = -mu - 1 (white PM 2, white FM 0, flicker FM -1, random-walk FM -2), rounded and clipped."""
    if tau.size < 3:
        return np.zeros(tau.size, dtype=int)
    lt = np.log(tau)
    lv = np.log(np.maximum(adev, 1e-300) ** 2)
    mu = np.gradient(lv, lt)
    # Smooth over a few neighbours: single-tau slopes are noisy at long taus.
    kernel = np.ones(5) / 5.0
    mu = np.convolve(np.pad(mu, 2, mode="edge"), kernel, mode="valid")
    return np.clip(np.round(-mu - 1.0), -2, 2).astype(int)


def with_confidence(res: AllanResult, ci: float = 0.6826894921370859) -> AllanResult:
    """Add chi-square bounds from Greenhall's EDF (overlapping ADEV, d = 2) to an :class:`AllanResult`."""
    t, k = res.adev.shape
    lo = np.empty_like(res.adev)
    hi = np.empty_like(res.adev)
    edf = np.empty_like(res.adev)
    alpha = np.empty((t, k), dtype=int)
    # Segments are pooled: the EDF is that of one record with the pooled number of samples (an
    # approximation that errs on the generous side when many short segments are combined).
    n_eff = res.n + 2 * res.m - 1
    for c in range(k):
        alpha[:, c] = noise_alpha_from_slope(res.tau, res.adev[:, c])
        for i in range(t):
            a = int(alpha[i, c])
            try:
                e = allantools.edf_greenhall(alpha=a, d=2, m=int(res.m[i]), N=int(n_eff[i]), overlapping=True)
            except NotImplementedError:
                # allantools lacks Greenhall's formula for white PM when only a few terms remain; a
                # slope that steep there is estimation noise: use white FM's EDF.
                a = 0
                alpha[i, c] = 0
                e = allantools.edf_greenhall(alpha=0, d=2, m=int(res.m[i]), N=int(n_eff[i]), overlapping=True)
            edf[i, c] = e
            lo[i, c], hi[i, c] = allantools.confidence_interval(res.adev[i, c], e, ci=ci)
    return AllanResult(res.tau, res.m, res.adev, res.n, res.n_samples, lo, hi, edf, alpha)
