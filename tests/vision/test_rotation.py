"""Rotation from flow on known geometry, frame decoding, and the flow chain on a simulated flight."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.so3 import matrix_to_rotvec, quat_from_rotvec, quat_to_matrix
from pipeline.vision.decode import to_gray
from pipeline.vision.rotation import rotation_from_flow

K = np.array([[420.0, 0, 319.5], [0, 420.0, 239.5], [0, 0, 1.0]])
DIST = np.array([-0.12, 0.05, 1e-4, -2e-4, 0.0])


def planar_pair(rng, rv_deg, t=(0.25, 0.0, 0.02), noise_px=0.0):
    pts = np.column_stack([rng.uniform(-20, 20, 250), rng.uniform(-15, 15, 250), np.full(250, 30.0)])
    R10 = quat_to_matrix(quat_from_rotvec(np.radians(rv_deg)))
    p1 = pts @ R10.T + np.asarray(t)

    def proj(P):
        return cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, DIST)[0].reshape(-1, 2)

    u0, u1 = proj(pts), proj(p1)
    keep = np.all((u0 > 0) & (u0 < [640, 480]) & (u1 > 0) & (u1 < [640, 480]), axis=1)
    return (u0[keep] + rng.normal(0, noise_px, (keep.sum(), 2)), u1[keep] + rng.normal(0, noise_px, (keep.sum(), 2)), R10)


@pytest.mark.parametrize("rv_deg", [(0.0, 0.0, 0.0), (1.2, -0.7, 2.5), (-2.0, 1.5, -3.0)])
def test_known_rotation_is_recovered_exactly_from_exact_tracks(rv_deg):
    u0, u1, R10 = planar_pair(np.random.default_rng(1), rv_deg)
    fr = rotation_from_flow(u0, u1, K, DIST, R10.T)
    assert fr.method == "homography"
    err = np.degrees(np.linalg.norm(matrix_to_rotvec(fr.R_c0c1 @ R10)))
    assert err < 1e-4


def test_pure_rotation_without_translation():
    u0, u1, R10 = planar_pair(np.random.default_rng(2), (0.5, 0.3, -1.0), t=(0.0, 0.0, 0.0))
    fr = rotation_from_flow(u0, u1, K, DIST, None)
    assert np.degrees(np.linalg.norm(matrix_to_rotvec(fr.R_c0c1 @ R10))) < 1e-3


def test_noisy_tracks_give_the_advertised_accuracy_and_an_honest_covariance():
    rng = np.random.default_rng(3)
    errs, nees = [], []
    for _ in range(150):
        u0, u1, R10 = planar_pair(rng, rng.normal(0, 1.5, 3), noise_px=0.05)
        fr = rotation_from_flow(u0, u1, K, DIST, R10.T)
        e = matrix_to_rotvec(R10 @ fr.R_c0c1)  # small error rotation
        errs.append(np.degrees(np.linalg.norm(e)))
        nees.append(e @ np.linalg.solve(fr.cov, e))
    assert np.median(errs) < 0.01 and np.quantile(errs, 0.99) < 0.05
    assert 1.5 < np.mean(nees) < 6.0  # chi2 with 3 dof has mean 3


def test_too_few_points_is_flagged_not_guessed():
    u0, u1, R10 = planar_pair(np.random.default_rng(4), (1, 1, 1))
    fr = rotation_from_flow(u0[:5], u1[:5], K, DIST, None)
    assert fr.method == "none" and not np.all(np.isfinite(fr.cov))


@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8", "rgba8", "bgra8", "bayer_rggb8", "mono16", "yuv422", "jpeg", "png"])
def test_every_encoding_decodes_to_grey(encoding):
    rng = np.random.default_rng(0)
    grey = (rng.random((48, 64)) * 255).astype(np.uint8)
    h, w = grey.shape
    step = 0
    if encoding == "mono8":
        data = grey.tobytes()
    elif encoding in ("rgb8", "bgr8"):
        data = np.dstack([grey] * 3).tobytes()
    elif encoding in ("rgba8", "bgra8"):
        data = np.dstack([grey] * 3 + [np.full_like(grey, 255)]).tobytes()
    elif encoding == "bayer_rggb8":
        data = grey.tobytes()
    elif encoding == "mono16":
        data = (grey.astype(np.uint16) * 16).tobytes()
    elif encoding == "yuv422":
        uyvy = np.zeros((h, w, 2), np.uint8)
        uyvy[:, :, 0] = 128
        uyvy[:, :, 1] = grey
        data = uyvy.tobytes()
    else:
        data = cv2.imencode("." + ("jpg" if encoding == "jpeg" else "png"), grey)[1].tobytes()
    out = to_gray(encoding, data, w, h, step)
    assert out.shape == (h, w) and out.dtype == np.uint8
    if encoding in ("mono8", "rgb8", "bgr8", "rgba8", "bgra8", "png", "yuv422"):
        assert np.abs(out.astype(int) - grey).max() <= 1


def test_a_camera_that_does_not_translate_is_fitted_as_a_pure_rotation_and_one_that_does_is_not():
    """The F-test on the translation: tracks of a camera that only turns (a vehicle on the ground with
    its motors on, which the IMU does not call still) are fitted as a pure rotation, more accurately
    than the free plane fit, whose translation trades with the rotation; a translating camera keeps
    its translation."""
    rng = np.random.default_rng(5)
    err = {True: [], False: []}
    for _ in range(40):
        u0, u1, R10 = planar_pair(rng, rng.normal(0, 0.2, 3), t=(0.0, 0.0, 0.0), noise_px=0.2)
        for test in (True, False):
            fr = rotation_from_flow(u0, u1, K, DIST, R10.T, test_translation=test)
            err[test].append(np.degrees(np.linalg.norm(matrix_to_rotvec(R10 @ fr.R_c0c1))))
            if test:
                assert np.all(fr.u == 0.0)
    assert np.median(err[True]) < 0.5 * np.median(err[False]), (np.median(err[True]), np.median(err[False]))
    u0, u1, R10 = planar_pair(rng, (0.3, -0.2, 0.5), t=(0.25, 0.0, 0.02), noise_px=0.2)
    fr = rotation_from_flow(u0, u1, K, DIST, R10.T)
    assert np.linalg.norm(fr.u) > 1e-3
    assert np.degrees(np.linalg.norm(matrix_to_rotvec(R10 @ fr.R_c0c1))) < 0.05


def test_tracks_on_one_line_give_an_unusable_pair_not_an_error():
    """A degenerate homography (every track on one line: a road's edge, a power line) can come out
    of RANSAC non-finite or decompose into non-finite solutions; the pair is flagged, nothing raises."""
    x = np.linspace(50, 600, 60)
    for p0 in (np.column_stack([x, 0.5 * x + 20]), np.column_stack([x, np.full(60, 240.0)])):
        fr = rotation_from_flow(p0, p0 + [0.6, 0.3], K, np.zeros(5), None)  # no distortion: truly on a line
        assert fr.method == "none" and np.isinf(fr.cov).all()


def test_the_written_out_quaternion_matrix_is_scipys():
    from pipeline.so3 import unit_quat_to_matrix

    q = np.random.default_rng(5).normal(size=(50, 4))
    for qi in q:
        assert np.allclose(unit_quat_to_matrix(qi), quat_to_matrix(qi / np.linalg.norm(qi)), atol=1e-14)
    # A quarter turn about z takes x to y.
    assert np.allclose(unit_quat_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])) @ [1, 0, 0], [0, 1, 0])


@pytest.mark.parametrize("k", [3, 6, 8])
def test_the_planar_fits_normal_equations_are_a_numerical_jacobians(k):
    """refine_planar's numba kernel accumulates J^T J and J^T r point by point from the analytic
    Jacobian; here against central differences of the residual written out in numpy, priors included."""
    from pipeline.so3 import rotvec_to_matrix
    from pipeline.vision.rotation import _normal_from_angles, _planar_normal_equations

    rng = np.random.default_rng(k)
    R10 = rotvec_to_matrix(rng.normal(0, 0.02, 3))
    u, ang = rng.normal(0, 0.01, 3), np.array([0.05, 0.7])
    X0 = np.column_stack([rng.uniform(-0.7, 0.7, (60, 2)), np.ones(60)])
    x1 = rng.uniform(-0.7, 0.7, (60, 2))
    u_prior, u_w, n_prior, n_w = u + 0.002, 3.0, np.array([0.0, 0.0, 1.0]), 0.5

    def residual(p):
        nn = _normal_from_angles(ang + (p[6:8] if k == 8 else 0.0))
        q = X0 @ (rotvec_to_matrix(p[:3]) @ R10).T + np.outer(X0 @ nn, u + p[3:6])
        r = [(q[:, :2] / q[:, 2:3] - x1).ravel()]
        if k > 3:
            r.append((u + p[3:6] - u_prior) * u_w)
        if k == 8:
            r.append((nn - n_prior) * n_w)
        return np.concatenate(r)

    p0 = np.zeros(8)
    p0[3:k] = rng.normal(0, 1e-3, k - 3)  # the rotation at zero: there its left increment is exp's
    J = np.empty((residual(p0).size, k))
    for j in range(k):
        e = np.zeros(8)
        e[j] = 1e-6
        J[:, j] = (residual(p0 + e) - residual(p0 - e)) / 2e-6
    JTJ, JTr = np.zeros((k, k)), np.zeros(k)
    rss = _planar_normal_equations(p0, R10, u, ang, X0, x1, k, u_prior, u_w, n_prior, n_w, JTJ, JTr)
    r = residual(p0)
    assert rss == pytest.approx(float(r[:120] @ r[:120]), rel=1e-12)
    np.testing.assert_allclose(JTJ, J.T @ J, rtol=1e-6, atol=1e-8 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(JTr, J.T @ r, rtol=1e-6, atol=1e-8 * np.abs(J.T @ r).max())


@pytest.mark.parametrize("k", [6, 8])
def test_the_keyframe_fits_normal_equations_are_a_numerical_jacobians(k):
    """The keyframe fit's normal equations (the normal perturbed in its tangent plane, as
    keyframe.refine_normal does) against central differences of the residual written out in numpy."""
    from pipeline.so3 import rotvec_to_matrix
    from pipeline.vision.keyframe import _tangent_basis
    from pipeline.vision.rotation import plane_normal_equations

    rng = np.random.default_rng(10 + k)
    R10 = rotvec_to_matrix(rng.normal(0, 0.05, 3))
    u, n = rng.normal(0, 0.1, 3), np.array([0.03, -0.05, 1.0]) / np.linalg.norm([0.03, -0.05, 1.0])
    B = _tangent_basis(n)
    X0 = np.column_stack([rng.uniform(-0.7, 0.7, (80, 2)), np.ones(80)])
    x1 = rng.uniform(-0.7, 0.7, (80, 2))

    def residual(p):
        nn = n + B @ p[6:8] if k == 8 else n
        nn = nn / np.linalg.norm(nn)
        q = X0 @ (rotvec_to_matrix(p[:3]) @ R10).T + np.outer(X0 @ nn, u + p[3:6])
        return (q[:, :2] / q[:, 2:3] - x1).ravel()

    J = np.empty((160, k))
    for j in range(k):
        e = np.zeros(8)
        e[j] = 1e-6
        J[:, j] = (residual(e) - residual(-e)) / 2e-6
    JTJ, JTr, rss = plane_normal_equations(R10, u, n, B, X0, x1, k)
    r = residual(np.zeros(8))
    assert rss == pytest.approx(float(r @ r), rel=1e-12)
    np.testing.assert_allclose(JTJ, J.T @ J, rtol=1e-6, atol=1e-8 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(JTr, J.T @ r, rtol=1e-6, atol=1e-8 * np.abs(J.T @ r).max())


@pytest.mark.parametrize("noise_px", [0.0, 0.05])
def test_the_rotations_sensitivity_to_the_normal_prior_re_linearises_the_pair(noise_px):
    """A frame pair's fit holds the ground's normal near its prior (the plane barely shows over 50 ms),
    so a tilted prior moves the rotation, about the optical axis most in forward flight. The recorded
    sensitivity predicts that move: fitted with a prior 1.2 deg off, then corrected by d r / d n times
    the prior's error, the pair gives what the fit with the true normal gives."""
    rng = np.random.default_rng(5)
    u0, u1, R10 = planar_pair(rng, (0.3, -0.2, 0.5), t=(0.15, 0.05, 0.0), noise_px=noise_px)  # t/d 0.005
    n_true = np.array([0.0, 0.0, 1.0])
    n_bad = quat_to_matrix(quat_from_rotvec(np.radians([1.0, -0.6, 0.0]))) @ n_true
    good = rotation_from_flow(u0, u1, K, DIST, R10.T, normal_prior=n_true)
    bad = rotation_from_flow(u0, u1, K, DIST, R10.T, normal_prior=n_bad)
    assert bad.normal_sensitivity is not None and np.allclose(bad.normal_prior, n_bad)
    r_good, r_bad = matrix_to_rotvec(good.R_c0c1), matrix_to_rotvec(bad.R_c0c1)
    moved = r_bad - r_good
    assert np.degrees(abs(moved[2])) > 2e-4  # the prior's error does reach the rotation
    corrected = r_bad + bad.normal_sensitivity @ (n_true - n_bad)
    assert np.degrees(np.linalg.norm(corrected - r_good)) < 0.1 * np.degrees(np.linalg.norm(moved))
    # Without a normal prior, or without translation, there is nothing to re-linearise.
    assert rotation_from_flow(u0, u1, K, DIST, R10.T).normal_sensitivity is None
    s0, s1, S10 = planar_pair(rng, (0.3, -0.2, 0.5), t=(0.0, 0.0, 0.0))
    assert rotation_from_flow(s0, s1, K, DIST, S10.T, normal_prior=n_true, motionless=True).normal_sensitivity is None
