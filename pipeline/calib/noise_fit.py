"""Fit of the IEEE Std 952 five-term model to an Allan variance curve, with a confidence interval per term.

Model (IEEE Std 952-1997 Annex C; El-Sheimy et al. 2008):

    AVAR(tau) = 3 Q^2 / tau^2 + N^2 / tau + (2 ln 2 / pi) B^2 + K^2 tau / 3 + R^2 tau^2 / 2

linear in c = (Q^2, N^2, B^2, K^2, R^2) >= 0, so it is solved by weighted non-negative least squares
(scipy's Lawson-Hanson ``nnls``) on the variance. The fit uses octave-spaced taus, whose estimates
are close to independent; each point is weighted by the inverse variance of an AVAR estimate with
its equivalent degrees of freedom, Var = 2 AVAR^2 / edf, evaluated at the model (iteratively
reweighted), so that points with few terms count little. Each term's interval comes from the
covariance of the weighted fit over the terms that are active. A term is *resolved* when it is
significantly above zero (lower 95 % bound > 0) and dominates the model somewhere in the fitted tau
range; otherwise it is reported with its 95 % upper bound only, never as a made-up value.

The classical read-outs of Kalibr-style tools are returned too: N from the -1/2 line at tau = 1 s,
K from the +1/2 line at tau = 3 s, B as the minimum / 0.664 and the tau of the minimum, whose
Gauss-Markov correlation time is tau_min / 1.89 (where a first-order GM process peaks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from pipeline.calib.allan_model import BIAS_INSTABILITY_FACTOR

TERMS = ("quantization", "white", "bias_instability", "rate_random_walk", "rate_ramp")
SYMBOLS = ("Q", "N", "B", "K", "R")
Z95 = 1.959963984540054
#: Overlapping ADEV at neighbouring octaves are positively correlated (more so the longer the noise's
#: memory), which the weighted fit treats as independent. These factors on each term's standard error
#: restore the nominal 95 % coverage; they were found by Monte Carlo over simulated logs with white,
#: flicker and random-walk noise (``benchmarks/bench_allan.py --coverage`` re-measures them).
#: The five terms are asymptotes, not an exact curve (flicker noise, for one, never has a perfectly flat
#: plateau), which biases a term by a few tenths of a percent where others overlap it; a relative floor
#: on each term's standard error keeps the interval honest when hours of data make it very narrow.
MODEL_FLOOR = 0.0025
SE_INFLATION = {"quantization": 1.3, "white": 1.3, "bias_instability": 1.7, "rate_random_walk": 2.2, "rate_ramp": 2.2}
GM_PEAK_RATIO = 1.8926  # argmax_tau of a first-order Gauss-Markov ADEV is 1.89 T


def design_matrix(tau: np.ndarray) -> np.ndarray:
    tau = np.asarray(tau, dtype=np.float64)
    return np.stack([3.0 / tau**2, 1.0 / tau, np.full_like(tau, 2.0 * np.log(2.0) / np.pi), tau / 3.0, tau**2 / 2.0],
                    axis=1)


@dataclass(frozen=True)
class TermEstimate:
    name: str
    value: float  # best estimate; NaN when the data cannot resolve the term
    lo: float  # 95 % interval (0 .. upper bound when not resolved)
    hi: float
    resolved: bool
    upper_bound: float  # 95 % upper bound (the honest number when not resolved)
    fit: float  # the raw non-negative least-squares value (what the plotted model uses)


@dataclass(frozen=True)
class NoiseFit:
    terms: dict[str, TermEstimate]
    tau_range: tuple[float, float]
    classical: dict[str, float]

    def value(self, name: str) -> float:
        return self.terms[name].value

    def model_adev(self, tau: np.ndarray) -> np.ndarray:
        c = np.array([self.terms[n].fit ** 2 for n in TERMS])
        return np.sqrt(design_matrix(tau) @ c)


def fit_five_terms(tau: np.ndarray, avar: np.ndarray, edf: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted NNLS of the five-term model; returns (c, covariance of c, active mask)."""
    A = design_matrix(tau)
    scale = 1.0 / np.sqrt(np.sum(A**2, axis=0))  # column scaling: the terms span 20 orders of magnitude
    model = avar.copy()
    c = np.zeros(5)
    for _ in range(iterations):
        w = np.sqrt(edf / 2.0) / np.maximum(model, 1e-300)  # 1 / std of each AVAR estimate
        As = A * scale[None, :] * w[:, None]
        bs = avar * w
        cs, _ = nnls(As, bs, maxiter=2000)
        c = cs * scale
        model = np.maximum(A @ c, 1e-300)
    w = np.sqrt(edf / 2.0) / model
    active = c > 0
    cov = np.zeros((5, 5))
    if active.any():
        Aw = (A[:, active] * scale[None, active]) * w[:, None]
        try:
            cov_s = np.linalg.inv(Aw.T @ Aw)
        except np.linalg.LinAlgError:
            cov_s = np.linalg.pinv(Aw.T @ Aw)
        idx = np.nonzero(active)[0]
        cov[np.ix_(idx, idx)] = cov_s * np.outer(scale[active], scale[active])
    # Inactive terms: the upper bound is how large the term could be before the fit worsened by a
    # 95 % margin, from its own column alone against the residual scale.
    for j in np.nonzero(~active)[0]:
        aj = A[:, j] * w
        cov[j, j] = 1.0 / max(float(aj @ aj), 1e-300)
    return c, cov, active


def _interp_loglog(tau: np.ndarray, adev: np.ndarray, at: float) -> float:
    if at <= tau[0]:
        return float(adev[0])
    if at >= tau[-1]:
        return float(adev[-1])
    return float(np.exp(np.interp(np.log(at), np.log(tau), np.log(adev))))


def classical_readouts(tau: np.ndarray, adev: np.ndarray) -> dict[str, float]:
    """Kalibr / allan_variance_ros style read-outs from the curve itself."""
    i_min = int(np.argmin(adev))
    tau_min = float(tau[i_min])
    # -1/2 line through the curve's short-tau part, read at tau = 1 s (the smallest line that touches it
    # from below is the white-noise asymptote).
    short = slice(0, max(i_min, 1))
    n_line = float(np.min(adev[short] * np.sqrt(tau[short])))
    long = slice(i_min, tau.size)
    k_line = float(np.min(adev[long] * np.sqrt(3.0 / tau[long]))) if i_min < tau.size - 1 else float("nan")
    return {
        "N_at_1s": n_line,
        "adev_at_1s": _interp_loglog(tau, adev, 1.0),
        "K_at_3s": k_line,
        "B_min_over_0664": float(adev[i_min] / BIAS_INSTABILITY_FACTOR),
        "adev_min": float(adev[i_min]),
        "tau_min_s": tau_min,
        "correlation_time_s": tau_min / GM_PEAK_RATIO,
    }


def noise_terms(tau: np.ndarray, adev: np.ndarray, edf: np.ndarray, fit_tau: np.ndarray | None = None,
                fit_adev: np.ndarray | None = None, fit_edf: np.ndarray | None = None) -> NoiseFit:
    """Five-term fit (on ``fit_*``, octave taus, when given) and classical read-outs (on the full curve)."""
    ft, fa, fe = (fit_tau, fit_adev, fit_edf) if fit_tau is not None else (tau, adev, edf)
    avar = fa**2
    c, cov, active = fit_five_terms(ft, avar, fe)
    A = design_matrix(ft)
    contrib = A * c[None, :]
    share = contrib / np.maximum(contrib.sum(axis=1, keepdims=True), 1e-300)
    terms = {}
    for j, name in enumerate(TERMS):
        s = float(np.sqrt(max(cov[j, j], 0.0))) * SE_INFLATION[name]
        s = float(np.hypot(s, 2.0 * MODEL_FLOOR * c[j]))  # floor on the amplitude: d(c) = 2 c d(sqrt c)/sqrt c
        lo_c = c[j] - Z95 * s
        hi_c = c[j] + Z95 * s
        dominant = bool(np.any(share[:, j] > 0.5))
        resolved = bool(active[j] and lo_c > 0 and dominant)
        upper = float(np.sqrt(max(hi_c, 0.0)))
        fit = float(np.sqrt(c[j]))
        if resolved:
            terms[name] = TermEstimate(name, fit, float(np.sqrt(lo_c)), upper, True, upper, fit)
        else:
            terms[name] = TermEstimate(name, float("nan"), 0.0, upper, False, upper, fit)
    return NoiseFit(terms, (float(ft[0]), float(ft[-1])), classical_readouts(tau, adev))
