"""The simulated IMU errors are what the truth file says: each term's Allan deviation against theory."""

from __future__ import annotations

import allantools
import numpy as np
import pytest

from pipeline.calib import allan_model as am
from pipeline.sim.imu_model import ImuErrorStream, flicker_avar, preset

RATE = 200.0
ZERO = {f"gyro.{k}": 0.0 for k in ("quantization", "white", "bias_instability", "rate_random_walk", "rate_ramp",
                                   "turn_on_bias", "thermal_drift", "scale_factor", "vibration")}


def simulate_gyro(overrides: dict, seconds: float, seed: int = 3) -> tuple[np.ndarray, ImuErrorStream]:
    model = preset("consumer").with_overrides({**ZERO, **overrides})
    stream = ImuErrorStream(model, RATE, np.random.default_rng(seed))
    n = int(seconds * RATE)
    chunks = []
    for c in range(0, n, 10_000):  # chunked exactly as the simulator streams
        t = np.arange(c, min(c + 10_000, n)) / RATE
        chunks.append(stream.apply("gyro", t, np.zeros((t.size, 3)), np.zeros(t.size, bool)))
    return np.vstack(chunks), stream


def coverage(y: np.ndarray, taus: np.ndarray, theory, alpha: int) -> float:
    """Share of (axis, tau) points where the theoretical ADEV lies inside the 99 % chi2 interval."""
    inside = []
    for axis in range(3):
        t, ad, _, _ = allantools.oadev(y[:, axis], rate=RATE, data_type="freq", taus=taus)
        for tau, dev in zip(t, ad):
            m = int(round(tau * RATE))
            edf = allantools.edf_greenhall(alpha=alpha, d=2, m=m, N=y.shape[0], overlapping=True)
            lo, hi = allantools.confidence_interval(dev, edf, ci=0.99)
            inside.append(lo <= np.sqrt(theory(tau)) <= hi)
    return float(np.mean(inside))


def test_white_noise_matches_n_over_sqrt_tau():
    N = 2.0e-4
    y, _ = simulate_gyro({"gyro.white": N}, 900)
    taus = np.geomspace(0.01, 90, 20)
    assert coverage(y, taus, lambda tau: am.white_avar(tau, N), alpha=0) >= 0.9


def test_quantization_matches_three_q2_over_tau2():
    Q = 2.0e-6
    y, _ = simulate_gyro({"gyro.quantization": Q}, 300)
    # The integrated output carries a bounded (white) angle error: no drift.
    angle = np.cumsum(y, axis=0) / RATE
    assert np.abs(angle).max() < 8 * Q
    taus = np.geomspace(1.0 / RATE, 10.0, 12)
    assert coverage(y, taus, lambda tau: am.quantization_avar(tau, Q), alpha=2) >= 0.9


def test_bias_instability_is_flicker_with_plateau_0664_b():
    B = 5.0e-5
    y, stream = simulate_gyro({"gyro.bias_instability": B}, 4000)
    taus = np.geomspace(0.5, 400, 14)
    theory = lambda tau: flicker_avar(tau, B, stream.flicker_time_constants)  # noqa: E731
    assert coverage(y, taus, theory, alpha=-1) >= 0.85
    # The generated process has the flicker plateau 0.664 B over the band it was built for.
    band = np.geomspace(1.0, 1000.0, 30)
    plateau = np.sqrt(flicker_avar(band, B, stream.flicker_time_constants)) / B
    assert np.all(np.abs(plateau - am.BIAS_INSTABILITY_FACTOR) < 0.03 * am.BIAS_INSTABILITY_FACTOR)
    assert am.BIAS_INSTABILITY_FACTOR == pytest.approx(0.664, abs=5e-4)


def test_rate_random_walk_matches_k2_tau_over_3():
    K = 3.0e-6
    y, _ = simulate_gyro({"gyro.rate_random_walk": K}, 3000)
    taus = np.geomspace(1.0, 300, 12)
    assert coverage(y, taus, lambda tau: am.rate_random_walk_avar(tau, K), alpha=-2) >= 0.85


def test_rate_ramp_matches_r2_tau2_over_2():
    R = 2.0e-8
    y, _ = simulate_gyro({"gyro.rate_ramp": R}, 600)
    taus = np.geomspace(0.1, 100, 8)
    for axis in range(3):
        t, ad, _, _ = allantools.oadev(y[:, axis], rate=RATE, data_type="freq", taus=taus)
        np.testing.assert_allclose(ad, np.sqrt(am.rate_ramp_avar(t, R)), rtol=1e-3)


def test_all_terms_together_follow_the_five_term_model():
    terms = dict(Q=1.5e-6, N=2.0e-4, B=4.8e-5, K=3.0e-6, R=2.0e-8)
    y, stream = simulate_gyro({"gyro.quantization": terms["Q"], "gyro.white": terms["N"],
                               "gyro.bias_instability": terms["B"], "gyro.rate_random_walk": terms["K"],
                               "gyro.rate_ramp": terms["R"]}, 3000, seed=11)
    taus = np.geomspace(0.05, 300, 16)

    def theory(tau):
        return (am.quantization_avar(tau, terms["Q"]) + am.white_avar(tau, terms["N"])
                + flicker_avar(tau, terms["B"], stream.flicker_time_constants)
                + am.rate_random_walk_avar(tau, terms["K"]) + am.rate_ramp_avar(tau, terms["R"]))

    # alpha = 0 (white) is the conservative EDF choice where several noise types mix.
    assert coverage(y, taus, theory, alpha=0) >= 0.85


def test_turn_on_bias_scale_factor_and_stream_determinism():
    model = preset("consumer")
    a = ImuErrorStream(model, RATE, np.random.default_rng(5))
    b = ImuErrorStream(model, RATE, np.random.default_rng(5))
    t = np.arange(2000) / RATE
    truth = np.tile([0.1, -0.2, 0.3], (t.size, 1))
    ya = a.apply("gyro", t, truth, np.zeros(t.size, bool))
    yb = b.apply("gyro", t, truth, np.zeros(t.size, bool))
    np.testing.assert_array_equal(ya, yb)
    expected_mean = truth[0] * (1 + np.array(a.draws["gyro"]["scale_factor"])) + np.array(a.draws["gyro"]["turn_on_bias"])
    np.testing.assert_allclose(ya.mean(axis=0), expected_mean, atol=5e-4)


def test_gauss_markov_avar_limits():
    sigma, T = 1e-3, 10.0
    # tau >> T: white noise with N^2 = 2 sigma^2 T; tau << T: random walk with K^2 = 2 sigma^2 / T.
    assert am.gauss_markov_avar(np.array([1e5]), sigma, T)[0] == pytest.approx(2 * sigma**2 * T / 1e5, rel=1e-3)
    small = am.gauss_markov_avar(np.array([1e-3]), sigma, T)[0]
    assert small == pytest.approx((2 * sigma**2 / T) * 1e-3 / 3, rel=1e-3)
    # Continuity across the series/exact switch.
    u = np.array([0.9999e-3, 1.0001e-3]) * T
    v = am.gauss_markov_avar(u, sigma, T)
    assert v[0] == pytest.approx(v[1], rel=1e-3)
