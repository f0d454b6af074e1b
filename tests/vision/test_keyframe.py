"""The ground's normal over a keyframe baseline, on known geometry: a plane, two camera poses."""

from __future__ import annotations

import numpy as np

from pipeline.so3 import rotvec_to_matrix
from pipeline.vision.keyframe import KeyframeConfig, keyframe_measurement

K = np.array([[420.0, 0.0, 319.5], [0.0, 420.0, 239.5], [0.0, 0.0, 1.0]])
DIST = np.zeros(5)


def _views(normal_c0, height, R_c1c0, t_c1, n=150, noise_px=0.1, seed=0, bump=None):
    """Pixels of n points on the plane n.X = height (camera-0 frame) in both views."""
    rng = np.random.default_rng(seed)
    px = np.column_stack([rng.uniform(20, 620, n), rng.uniform(20, 460, n)])
    rays = np.column_stack([(px - K[:2, 2]) / 420.0, np.ones(n)])
    depth = height / (rays @ normal_c0)
    X0 = rays * depth[:, None]
    if bump is not None:
        X0[: n // 2] *= bump  # half the points off the plane (trees, a roof)
    X1 = X0 @ R_c1c0.T + t_c1
    p0 = X0[:, :2] / X0[:, 2:3] * 420.0 + K[:2, 2]
    p1 = X1[:, :2] / X1[:, 2:3] * 420.0 + K[:2, 2]
    return p0 + rng.normal(0, noise_px, p0.shape), p1 + rng.normal(0, noise_px, p1.shape)


def _rotation_error_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0))))


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_the_normal_of_a_tilted_view_is_found_to_its_covariance():
    # The camera is tilted 4 deg from the plane's normal and moves 5 m at 25 m height (parallax 0.2),
    # rotating by 3 deg on the way.
    n0 = rotvec_to_matrix(np.radians([4.0, -2.0, 0.0])) @ np.array([0.0, 0.0, 1.0])
    R_c1c0 = rotvec_to_matrix(np.radians([1.0, 2.0, 2.0]))
    errs, sig = [], []
    for seed in range(20):
        p0, p1 = _views(n0, 25.0, R_c1c0, np.array([4.0, 3.0, 0.0]), seed=seed)
        m = keyframe_measurement(p0, p1, K, DIST, R_c1c0.T, R_c1c0 @ n0)
        assert m.ok and m.rot_ok, m.reason
        assert abs(m.parallax - 0.2) < 0.01
        errs.append(_angle_deg(m.normal_c1, R_c1c0 @ n0))
        sig.append(np.degrees(np.sqrt(np.trace(m.cov_c1) / 2.0)))
        # The rotation since the keyframe comes with it.
        assert _rotation_error_deg(m.R_c0c1, R_c1c0.T) < 0.05
    assert np.median(errs) < 0.1
    # The covariance is honest (cov_scale covers the correlated errors of real tracks; with the
    # independent noise here it is conservative, not optimistic).
    assert np.median(np.array(errs) / np.array(sig)) < 1.2


def test_without_parallax_there_is_no_normal_but_still_a_rotation():
    n0 = np.array([0.0, 0.0, 1.0])
    R_c1c0 = rotvec_to_matrix(np.radians([0.5, -1.0, 3.0]))
    p0, p1 = _views(n0, 25.0, R_c1c0, np.zeros(3))
    m = keyframe_measurement(p0, p1, K, DIST, R_c1c0.T, R_c1c0 @ n0)
    assert not m.ok and m.reason.startswith("too little parallax")
    assert m.rot_ok
    assert _rotation_error_deg(m.R_c0c1, R_c1c0.T) < 0.02


def test_a_scene_that_is_not_one_plane_and_a_slope_are_flagged():
    n0 = np.array([0.0, 0.0, 1.0])
    R_c1c0 = np.eye(3)
    p0, p1 = _views(n0, 25.0, R_c1c0, np.array([5.0, 0.0, 0.0]), bump=0.8)
    m = keyframe_measurement(p0, p1, K, DIST, np.eye(3), n0)
    assert not m.ok and m.reason.startswith("not one plane"), m.reason
    # A level-looking camera over a 10-deg slope: the normal is measured well, but it is not the vertical.
    slope = rotvec_to_matrix(np.radians([10.0, 0.0, 0.0])) @ n0
    p0, p1 = _views(slope, 25.0, R_c1c0, np.array([5.0, 0.0, 0.0]))
    m = keyframe_measurement(p0, p1, K, DIST, np.eye(3), n0, KeyframeConfig())
    assert not m.ok and m.reason.startswith("ground not level"), m.reason


def test_a_measured_normal_carried_in_the_priors_world_frame_comes_back_in_the_camera_frame():
    from pipeline.so3 import quat_from_rotvec
    from pipeline.vision.gyro_prior import GyroAttitude, TiltPrior

    t = (np.arange(100) * 10_000_000).astype(np.int64)
    q = np.array([quat_from_rotvec(np.array([0.01, -0.02, 0.3]) * k / 100) for k in range(100)])
    R_bc = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    prior = TiltPrior(GyroAttitude(t, q), np.eye(3), R_bc)
    n = np.array([0.02, -0.01, 1.0]) / np.linalg.norm([0.02, -0.01, 1.0])
    d_w = prior.to_world(int(t[40]), n)
    np.testing.assert_allclose(prior.ground_normal_cam(int(t[40]), d_w), n, atol=1e-12)
    # Without a measurement the prior's own down, (0, 0, -1) in its world frame.
    np.testing.assert_allclose(prior.to_world(int(t[70]), prior.ground_normal_cam(int(t[70]))), [0, 0, -1.0], atol=1e-12)


def test_translation_adds_variance_across_the_optical_axis_only():
    from pipeline.vision.flow import CameraModel, FlowConfig, finish_flow
    from pipeline.vision.rotation import FlowRotation

    R_bc = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    model = CameraModel(np.array([[420.0, 0, 320], [0, 420.0, 240], [0, 0, 1]]), np.zeros(5), R_bc)
    cov = np.eye(3) * np.radians(0.005) ** 2
    rows = [(k * 50_000_000, (k + 1) * 50_000_000,
             FlowRotation(np.eye(3), cov, 150, 150, 0.2, "homography", np.array([0.01 * (k % 2), 0.0, 0.0])), [])
            for k in range(20)]
    cfg = FlowConfig(keyframe=None, time_offset=0.0)
    res = finish_flow(rows, model, None, cfg)
    still, moving = res.cov[0], res.cov[1]
    np.testing.assert_allclose(still, cfg.cov_scale * cov, rtol=1e-9)
    extra = np.diag(moving - still)
    np.testing.assert_allclose(extra[:2], (np.radians(cfg.translation_error_deg) * 0.01) ** 2, rtol=1e-9)
    assert abs(extra[2]) < 1e-18  # the heading (about the optical axis, body z) keeps its variance
    assert res.ok.all()


def test_a_zooming_pair_is_used_about_the_optical_axis_only():
    from pipeline.vision.flow import CameraModel, FlowConfig, finish_flow
    from pipeline.vision.rotation import FlowRotation

    R_bc = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    model = CameraModel(np.array([[420.0, 0, 320], [0, 420.0, 240], [0, 0, 1]]), np.zeros(5), R_bc)
    cov = np.eye(3) * np.radians(0.005) ** 2
    cfg = FlowConfig(keyframe=None, time_offset=0.0)
    # Odd pairs climb near the ground (5 % zoom a frame, beyond max_zoom), even ones 1 %.
    zooms = [0.01 if k % 2 == 0 else 0.05 for k in range(20)]
    rows = [(k * 50_000_000, (k + 1) * 50_000_000,
             FlowRotation(np.eye(3), cov, 150, 150, 0.2, "homography", np.array([0.0, 0.0, z])), [])
            for k, z in enumerate(zooms)]
    res = finish_flow(rows, model, None, cfg)
    assert res.ok[0::2].all() and not res.ok[1::2].any()
    assert res.axial_ok[1::2].all() and not res.axial_ok[0::2].any()
    assert all(r.endswith("used about the optical axis only") for r in np.array(res.reason)[1::2])
    base = cfg.cov_scale * np.radians(0.005) ** 2
    slow, fast = np.diag(res.cov[0]) - base, np.diag(res.cov[1]) - base
    # The zoom's bias term goes across the optical axis (body x, y here), never about it (body z).
    # (with the translation's term: here the translation is the zoom, |u| = t_z / d)
    np.testing.assert_allclose(slow[:2], (np.radians(cfg.zoom_error_deg) * 0.01) ** 2
                               + (np.radians(cfg.translation_error_deg) * 0.01) ** 2, rtol=1e-9)
    assert abs(slow[2]) < 1e-18 and abs(fast[2]) < 1e-18
    # Beyond max_zoom the across-axis variance is wide: only the heading is taken from the pair.
    assert np.all(fast[:2] > np.radians(cfg.axial_across_deg) ** 2)


def test_a_baseline_zooming_near_the_ground_gives_no_normal():
    # A climb from 1 to 1.5 m over a keyframe baseline (t/d 0.5 along the optical axis), a plane
    # tilted 3 deg: the tracks' drift through that much zoom bends the perspective the normal is
    # read from (on simulated climbs such normals erred by ~2 deg, 6 sigma), so none is given.
    n0 = rotvec_to_matrix(np.radians([3.0, 0.0, 0.0])) @ np.array([0.0, 0.0, 1.0])
    p0, p1 = _views(n0, 1.0, np.eye(3), np.array([0.02, 0.0, 0.5]))
    m = keyframe_measurement(p0, p1, K, DIST, np.eye(3), n0)
    assert not m.ok and m.reason.startswith("zooming"), m.reason
    assert m.rot_ok  # the rotation is still measured
    # The same plane over a climb of a tenth of the height keeps its normal's check to the others.
    p0, p1 = _views(n0, 25.0, np.eye(3), np.array([4.0, 3.0, 2.5]))
    assert keyframe_measurement(p0, p1, K, DIST, np.eye(3), n0).ok
