"""Vignetting from the tracks' brightness: known fall-offs are found, none is invented."""

from __future__ import annotations

import numpy as np

from pipeline.vision.vignetting import _terms, flat_field, vignetting_from_tracks

K = np.array([[420.0, 0.0, 319.5], [0.0, 420.0, 239.5], [0.0, 0.0, 1.0]])


def _observations(coeffs, n_tracks=3000, frames=40, seed=0):
    """Tracks crossing the image (each 10 frames, a random drift), a gain per frame, a radiance per track."""
    rng = np.random.default_rng(seed)
    rows = []
    gain = rng.uniform(0.8, 1.2, frames)
    for k in range(n_tracks):
        f0 = rng.integers(0, frames - 10)
        start = rng.uniform([20, 20], [620, 460])
        step = rng.normal(0, 8, 2)
        radiance = rng.uniform(40, 200)
        for j in range(10):
            x, y = np.clip(start + j * step, 0, [639, 479])
            v = np.exp(_terms(np.array([x]), np.array([y]), K) @ coeffs)[0]
            rows.append((f0 + j, k, x, y, gain[f0 + j] * v * radiance * (1 + rng.normal(0, 0.01))))
    return np.array(rows)


def test_a_known_fall_off_is_found_and_none_is_invented():
    truth = np.array([-0.2, -0.35, -0.05])
    o = _observations(truth)
    est = vignetting_from_tracks(o[:, 0].astype(int), o[:, 1].astype(int), o[:, 2], o[:, 3], o[:, 4], K)
    corner = _terms(np.array([0.0]), np.array([0.0]), K)
    assert abs((corner @ est).item() - (corner @ truth).item()) < 0.01  # V at the corner to 1 %
    o = _observations(np.zeros(3), seed=1)
    est = vignetting_from_tracks(o[:, 0].astype(int), o[:, 1].astype(int), o[:, 2], o[:, 3], o[:, 4], K)
    assert abs((corner @ est).item()) < 0.01
    gain = flat_field((480, 640), K, truth)
    assert abs(gain[240, 320] - 1.0) < 1e-3 and gain[0, 0] > 1.2


def test_too_few_observations_correct_nothing():
    o = _observations(np.array([-0.2, -0.3, 0.0]), n_tracks=50)
    est = vignetting_from_tracks(o[:, 0].astype(int), o[:, 1].astype(int), o[:, 2], o[:, 3], o[:, 4], K)
    assert not np.any(est) and flat_field((480, 640), K, est) is None


def test_brightness_at_the_tracks_is_the_blurred_image_interpolated_there():
    """smoothed_brightness against the whole frame blurred (sigma 2 px, in floating point, edges
    repeated) and interpolated bilinearly at the same points, written out here."""
    import cv2

    from pipeline.vision.flow import smoothed_brightness

    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160)).astype(np.uint8), (0, 0), 1.0)
    blurred = cv2.GaussianBlur(img.astype(np.float64), (13, 13), 2.0, borderType=cv2.BORDER_REPLICATE)
    xy = rng.uniform([0, 0], [159, 119], (500, 2))
    x0, y0 = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    ax, ay = xy[:, 0] - x0, xy[:, 1] - y0
    x1, y1 = np.minimum(x0 + 1, 159), np.minimum(y0 + 1, 119)
    ref = ((1 - ay) * ((1 - ax) * blurred[y0, x0] + ax * blurred[y0, x1])
           + ay * ((1 - ax) * blurred[y1, x0] + ax * blurred[y1, x1]))
    inner = (xy[:, 0] < 158) & (xy[:, 1] < 118)  # the last column / row: a sample beyond it is repeated
    assert np.abs(smoothed_brightness(img, xy)[inner] - ref[inner]).max() < 1e-9


def test_the_first_pass_measures_the_still_start_and_says_where_the_spans_start():
    """measure_first_pass: the pairs inside the still start are measured there (and not again), the
    spans restart at its last frame; without a still start nothing is measured and they start at 0."""
    import cv2

    from pipeline.vision.flow import CameraModel, FlowConfig, measure_first_pass
    from pipeline.vision.gyro_prior import GyroAttitude

    rng = np.random.default_rng(6)
    img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320)).astype(np.uint8), (0, 0), 1.5)
    frames = [(k * 50_000_000, img) for k in range(40)]  # 2 s at 20 fps, the camera at rest
    model = CameraModel(np.array([[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]]), np.zeros(5), np.eye(3))
    t = np.arange(0, 2_100_000_000, 5_000_000, dtype=np.int64)
    gyro = GyroAttitude.from_imu(t, np.zeros((t.size, 3)))
    still_1s = np.array([[0, 1_000_000_000]], dtype=np.int64)
    first = measure_first_pass(iter(frames), model, gyro, FlowConfig(), still=still_1s)
    assert first.restart == 20 and len(first.rows) == 20  # pairs 0-1 ... 19-20 end inside the second
    assert [r[1] for r in first.rows] == [k * 50_000_000 for k in range(1, 21)]
    assert first.vignetting is None  # the image never moves
    first = measure_first_pass(iter(frames), model, gyro, FlowConfig(), still=None)
    assert first.restart == 0 and not first.rows
