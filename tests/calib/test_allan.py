"""Allan calibration on simulated static data with known noise terms."""

from __future__ import annotations

import allantools
import numpy as np
import pytest

from pipeline.calib.allan import allan_deviation, with_confidence
from pipeline.calib.calibrate import CalibrationError, calibrate
from pipeline.calib.noise_fit import noise_terms
from pipeline.calib.static_segments import static_segments
from pipeline.sim.imu_model import ImuErrorStream, preset
from pipeline.sim.trajectory import GRAVITY, SurveyPlan, survey_flight

RATE = 200.0
OFF = ("quantization", "rate_ramp", "thermal_drift", "turn_on_bias", "scale_factor", "vibration")
#: Terms chosen so that each dominates over a decade or more of tau in two hours:
#: N up to ~2 s, B from ~2 s to ~50 s, K beyond.
TRUTH = {"white": 5.0e-5, "bias_instability": 4.85e-5, "rate_random_walk": 8.0e-6}


def static_gyro(seconds: float, seed: int, truth=TRUTH) -> np.ndarray:
    over = {f"gyro.{k}": 0.0 for k in OFF} | {f"gyro.{k}": v for k, v in truth.items()}
    stream = ImuErrorStream(preset("consumer").with_overrides(over), RATE, np.random.default_rng(seed))
    n = int(seconds * RATE)
    parts = []
    for c in range(0, n, 50_000):
        t = np.arange(c, min(c + 50_000, n)) / RATE
        parts.append(stream.apply("gyro", t, np.zeros((t.size, 3)), np.zeros(t.size, bool)))
    return np.vstack(parts)


def fit_axes(y: np.ndarray):
    n = y.shape[0] + 1
    octave = 2 ** np.arange(0, int(np.log2((n - 1) // 2)) + 1)
    res = with_confidence(allan_deviation([y], RATE, m=octave))
    return [noise_terms(res.tau, res.adev[:, c], res.edf[:, c]) for c in range(y.shape[1])]


def test_adev_equals_allantools_to_1e9():
    y = static_gyro(600, seed=1)
    res = allan_deviation([y], RATE, taus_count=60)
    for c in range(3):
        tau, ad, _, ns = allantools.oadev(y[:, c], rate=RATE, data_type="freq", taus=res.tau)
        np.testing.assert_allclose(tau, res.tau)
        np.testing.assert_allclose(res.adev[:, c], ad, rtol=1e-9)
        np.testing.assert_array_equal(res.n, ns)
    # With gravity on the axis, removing the mean first keeps precision; allantools agrees to its own.
    acc = np.random.default_rng(0).normal(0, 2e-3, 120_000) + GRAVITY
    r2 = allan_deviation([acc], RATE, taus_count=30)
    _, ad2, _, _ = allantools.oadev(acc, rate=RATE, data_type="freq", taus=r2.tau)
    np.testing.assert_allclose(r2.adev[:, 0], ad2, rtol=1e-6)


def test_two_hour_log_recovers_n_b_k():
    fits = fit_axes(static_gyro(7200, seed=3))
    for f in fits:
        assert f.terms["white"].value == pytest.approx(TRUTH["white"], rel=0.05)
        assert f.terms["bias_instability"].value == pytest.approx(TRUTH["bias_instability"], rel=0.25)
        k = f.terms["rate_random_walk"]
        assert k.resolved and k.value == pytest.approx(TRUTH["rate_random_walk"], rel=0.30)


def test_intervals_cover_the_truth_at_their_nominal_rate():
    hits = {"white": [], "bias_instability": []}
    for seed in range(16):
        for f in fit_axes(static_gyro(1200, seed=100 + seed)):
            for name in hits:
                t = f.terms[name]
                hits[name].append(t.lo <= TRUTH[name] <= t.hi)
    for name, h in hits.items():
        # 48 trials of a 95 % interval: below 85 % would happen by chance with probability < 1 %.
        assert np.mean(h) >= 0.85, (name, np.mean(h))


def test_unresolvable_term_is_an_upper_bound_not_a_number():
    fits = fit_axes(static_gyro(600, seed=5, truth={"white": 2e-4, "bias_instability": 4.85e-5,
                                                       "rate_random_walk": 3e-6}))
    for f in fits:
        k = f.terms["rate_random_walk"]
        assert not k.resolved and np.isnan(k.value)
        assert k.upper_bound > 0


def test_static_segments_of_a_flight_are_its_still_start_and_end():
    plan = SurveyPlan(duration_s=200.0, static_start_s=30.0, static_end_s=25.0)
    traj = survey_flight(plan)
    t = np.arange(0, plan.duration_s, 1 / RATE)
    model = preset("consumer")
    stream = ImuErrorStream(model, RATE, np.random.default_rng(0))
    on = traj.motors_on(t)
    gyro = stream.apply("gyro", t, traj.angular_velocity(t), on)
    accel = stream.apply("accel", t, traj.specific_force(t), on)
    t_ns = np.round(t * 1e9).astype(np.int64)
    segs = static_segments(t_ns, gyro, accel, min_duration_s=10.0)
    assert len(segs) == 2
    assert segs[0].start_ns == 0 and abs(segs[0].end_ns * 1e-9 - 30.0) < 1.5
    assert abs(segs[1].start_ns * 1e-9 - (plan.duration_s - 25.0)) < 2.5


def test_a_bump_splits_a_segment_and_a_slow_tilt_ends_it():
    n = int(300 * RATE)
    rng = np.random.default_rng(1)
    t_ns = (np.arange(n) * 5_000_000).astype(np.int64)
    gyro = rng.normal(0, 3e-3, (n, 3))
    accel = rng.normal(0, 2e-2, (n, 3)) + [0, 0, GRAVITY]
    bump = slice(int(100 * RATE), int(100.3 * RATE))
    gyro[bump] += 0.5
    accel[bump] += 3.0
    tilt = slice(int(200 * RATE), n)
    gyro[tilt, 0] += np.radians(0.5)  # a slow, steady 0.5 deg/s tilt
    segs = static_segments(t_ns, gyro, accel)
    spans = [(s.start_ns * 1e-9, s.end_ns * 1e-9) for s in segs]
    assert len(segs) == 2, spans
    assert spans[0][1] < 100.5 and 99 < spans[1][0] < 102 and spans[1][1] < 201


def test_bad_input_gets_a_clear_message():
    t_ns = (np.arange(20_000) * 5_000_000).astype(np.int64)
    rng = np.random.default_rng(2)
    moving_g = rng.normal(0, 0.5, (20_000, 3))
    moving_a = rng.normal(0, 2.0, (20_000, 3)) + [0, 0, GRAVITY]
    with pytest.raises(CalibrationError, match="no static part"):
        calibrate(t_ns, moving_g, moving_a)
    still_g = rng.normal(0, 3e-3, (20_000, 3))
    still_a = rng.normal(0, 2e-2, (20_000, 3)) + [0, 0, GRAVITY]
    with pytest.raises(CalibrationError, match="only 100 s of static data"):
        calibrate(t_ns, still_g, still_a, min_static_s=300)
    nan_g = np.full((20_000, 3), np.nan)
    with pytest.raises(CalibrationError, match="NaN"):
        calibrate(t_ns, nan_g, still_a)


def test_nans_gaps_and_saturation_are_handled_and_said():
    n = int(600 * RATE)
    rng = np.random.default_rng(3)
    t_ns = (np.arange(n) * 5_000_000).astype(np.int64)
    g = rng.normal(0, 2e-4 * np.sqrt(RATE), (n, 3))
    a = rng.normal(0, 2e-3 * np.sqrt(RATE), (n, 3)) + [0, 0, GRAVITY]
    g[1000:1003] = np.nan
    drop = np.ones(n, dtype=bool)
    drop[5000:5002] = False  # a 2-sample gap: filled
    drop[60_000:61_000] = False  # a 5 s gap: splits
    a[90_000:90_010, 0] = a[:, 0].max() + 1.0  # clipped at the top of the range
    res = calibrate(t_ns[drop], g[drop], a[drop])
    text = " ".join(res.notes)
    assert "NaN" in text and "filled" in text and "split" in text and "saturated" in text
    n_fit = res.fits["gyro"][0].terms["white"].value
    assert n_fit == pytest.approx(2e-4, rel=0.05)
