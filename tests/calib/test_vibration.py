"""The gyro's white noise in motion from its spectrum's floor (pipeline.calib.vibration)."""

from __future__ import annotations

import numpy as np

from pipeline.calib.vibration import gyro_white_in_motion, moving_runs


def _gyro(n: int, sigma: float, rng) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(n) * 5_000_000).astype(np.int64)  # 200 Hz
    ts = t * 1e-9
    motion = 0.4 * np.sin(2 * np.pi * 0.3 * ts)[:, None] + 0.2 * np.cos(2 * np.pi * 1.1 * ts)[:, None]
    tone = 0.05 * np.sin(2 * np.pi * 73.0 * ts)[:, None]  # a motor's tone: a few bins, ignored
    return t, motion + tone + rng.standard_normal((n, 3)) * sigma


def test_the_white_noise_under_motion_and_a_motor_tone_is_recovered():
    rng = np.random.default_rng(0)
    t, g = _gyro(200 * 120, 0.01, rng)
    res = gyro_white_in_motion(t, g, np.ones(t.size, bool))
    # White noise of per-sample sigma s at rate f has N = s / sqrt(f).
    np.testing.assert_allclose(res.white, 0.01 / np.sqrt(200.0), rtol=0.06)
    assert res.band_hz == (20.0, 80.0)


def test_only_the_moving_samples_count_and_too_few_give_no_estimate():
    rng = np.random.default_rng(1)
    t, g = _gyro(200 * 120, 0.002, rng)
    moving = np.zeros(t.size, bool)
    moving[6000:] = True
    g[6000:] += rng.standard_normal((t.size - 6000, 3)) * 0.02  # vibration only once the motors run
    res = gyro_white_in_motion(t, g, moving)
    np.testing.assert_allclose(res.white, np.hypot(0.002, 0.02) / np.sqrt(200.0), rtol=0.06)
    few = np.zeros(t.size, bool)
    few[:2000] = True  # 10 s: 7 frames
    assert gyro_white_in_motion(t, g, few) is None


def test_moving_runs_keeps_the_long_runs():
    m = np.array([1, 1, 0, 1, 1, 1, 0, 0, 1, 1, 1, 1], bool)
    assert moving_runs(m, 3) == [(3, 6), (8, 12)]
    assert moving_runs(np.zeros(5, bool), 1) == []


def test_the_linear_detrend_is_scipys():
    from scipy.signal import detrend

    from pipeline.calib.vibration import detrend_linear

    rng = np.random.default_rng(3)
    x = rng.normal(size=(40, 256, 3)) + rng.normal(size=(40, 1, 3)) * np.linspace(-2.0, 5.0, 256)[None, :, None] + 7.0
    np.testing.assert_allclose(detrend_linear(x), detrend(x, axis=1, type="linear"), atol=1e-12)
