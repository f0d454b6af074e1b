"""Theoretical Allan variance of the IEEE Std 952 noise terms (one function per term).

Reference: IEEE Std 952-1997 (R2008), Annex C, Table C.1; El-Sheimy, Hou, Niu, "Analysis and
Modeling of Inertial Sensors Using Allan Variance", IEEE TIM 57(1), 2008.
Units shown for a gyro; for an accelerometer replace rad by m/s.
"""

from __future__ import annotations

import numpy as np

#: Allan deviation of flicker rate noise sits at this multiple of B: sqrt(2 ln 2 / pi).
BIAS_INSTABILITY_FACTOR = float(np.sqrt(2.0 * np.log(2.0) / np.pi))  # 0.6643


def quantization_avar(tau: np.ndarray, Q: float) -> np.ndarray:
    """sigma^2(tau) = 3 Q^2 / tau^2, Q [rad] (angle quantization), log-log slope -1 in deviation."""
    tau = np.asarray(tau, dtype=np.float64)
    return 3.0 * Q**2 / tau**2


def white_avar(tau: np.ndarray, N: float) -> np.ndarray:
    """sigma^2(tau) = N^2 / tau, N [rad/s/sqrt(Hz)] (angle random walk), slope -1/2."""
    tau = np.asarray(tau, dtype=np.float64)
    return N**2 / tau


def bias_instability_avar(tau: np.ndarray, B: float) -> np.ndarray:
    """sigma^2 = (2 ln 2 / pi) B^2, B [rad/s], flicker (1/f) rate noise, slope 0 (tau >> 1/f0)."""
    tau = np.asarray(tau, dtype=np.float64)
    return np.full_like(tau, (2.0 * np.log(2.0) / np.pi) * B**2)


def rate_random_walk_avar(tau: np.ndarray, K: float) -> np.ndarray:
    """sigma^2(tau) = K^2 tau / 3, K [rad/s^2/sqrt(Hz)] (rate random walk), slope +1/2."""
    tau = np.asarray(tau, dtype=np.float64)
    return K**2 * tau / 3.0


def rate_ramp_avar(tau: np.ndarray, R: float) -> np.ndarray:
    """sigma^2(tau) = R^2 tau^2 / 2, R [rad/s^2] (rate ramp), slope +1."""
    tau = np.asarray(tau, dtype=np.float64)
    return R**2 * tau**2 / 2.0


def gauss_markov_avar(tau: np.ndarray, sigma: float, T: float) -> np.ndarray:
    """First-order Gauss-Markov rate noise of stationary std ``sigma`` and correlation time ``T``.

    sigma^2(tau) = (sigma^2 T^2 / tau^2) (2u - 3 + 4 e^-u - e^-2u), u = tau / T; from the structure
    function D(tau) = 2 sigma^2 T^2 (u - 1 + e^-u) of the integrated process, AVAR = (4 D(tau) - D(2 tau)) / 2 tau^2.
    It tends to white noise of N^2 = 2 sigma^2 T for tau >> T and peaks near tau = 1.89 T.
    """
    tau = np.asarray(tau, dtype=np.float64)
    u = tau / T
    with np.errstate(over="ignore", invalid="ignore"):
        exact = (sigma**2 / u**2) * (2 * u - 3 + 4 * np.exp(-u) - np.exp(-2 * u))
    # For u << 1 the bracket cancels to (2/3) u^3 - u^4 / 2: use the series (random-walk-like).
    series = sigma**2 * (2.0 * u / 3.0 - u**2 / 2.0)
    return np.where(u < 1e-3, series, exact)


def five_term_avar(tau: np.ndarray, Q: float = 0.0, N: float = 0.0, B: float = 0.0, K: float = 0.0,
                   R: float = 0.0) -> np.ndarray:
    """The IEEE 952 model: 3Q^2/tau^2 + N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3 + R^2 tau^2/2."""
    return (quantization_avar(tau, Q) + white_avar(tau, N) + bias_instability_avar(tau, B)
            + rate_random_walk_avar(tau, K) + rate_ramp_avar(tau, R))
