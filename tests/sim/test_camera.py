"""Rendered frames are geometrically exact: the plane homography from true poses maps tracked points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.sim.camera import CameraMount, FrameRenderer, PinholeCamera, make_ground_texture, misaligned_mount
from pipeline.sim.trajectory import SurveyPlan, survey_flight


@pytest.fixture(scope="module")
def texture():
    return make_ground_texture(1024, 0.06, seed=3)


def homography_from_poses(r: FrameRenderer, R1, p1, R2, p2) -> np.ndarray:
    """Image-1 -> image-2 homography (undistorted pixels) induced by the ground plane z = 0."""
    K = r.camera.K
    H1 = K @ r.ground_homography(*r.camera_pose(R1, p1))
    H2 = K @ r.ground_homography(*r.camera_pose(R2, p2))
    return H2 @ np.linalg.inv(H1)


@pytest.mark.parametrize("distortion", [(0.0,) * 5, (-0.12, 0.05, 1e-4, -2e-4, 0.0)])
@pytest.mark.parametrize("gap_s", [0.05, 0.3])
def test_true_homography_maps_tracked_points_within_half_a_pixel(texture, distortion, gap_s):
    cam = PinholeCamera(distortion=distortion)
    mount = misaligned_mount(1.5, (0.05, -0.02, -0.08), 0.0, np.random.default_rng(1))
    r = FrameRenderer(cam, mount, texture, noise_std=1.0)
    traj = survey_flight(SurveyPlan(duration_s=200.0))
    t1 = 70.3  # in a banked turn of the survey
    ts = np.array([t1, t1 + gap_s])
    R, p = traj.rotation(ts), traj.position(ts)
    rng = np.random.default_rng(0)
    img1, img2 = r.render(R[0], p[0], 1.0, rng), r.render(R[1], p[1], 1.0, rng)

    pts1 = cv2.goodFeaturesToTrack(img1, 300, 0.01, 12, blockSize=7)
    pts2, st, _ = cv2.calcOpticalFlowPyrLK(img1, img2, pts1, None, winSize=(21, 21), maxLevel=3,
                                           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3))
    back, st2, _ = cv2.calcOpticalFlowPyrLK(img2, img1, pts2, None, winSize=(21, 21), maxLevel=3)
    good = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts1, axis=2).ravel() < 0.1)
    assert good.sum() > 100

    und1 = cv2.undistortPoints(pts1[good], cam.K, cam.dist, P=cam.K).reshape(-1, 2)
    und2 = cv2.undistortPoints(pts2[good], cam.K, cam.dist, P=cam.K).reshape(-1, 2)
    H = homography_from_poses(r, R[0], p[0], R[1], p[1])
    pred = cv2.perspectiveTransform(und1.reshape(-1, 1, 2), H).reshape(-1, 2)
    err = np.linalg.norm(pred - und2, axis=1)
    motion = np.linalg.norm(und2 - und1, axis=1)
    assert np.median(motion) > 1.0  # the frames really differ
    assert np.median(err) < 0.1
    assert np.quantile(err, 0.99) < 0.5


def test_static_mount_extrinsics_are_consistent():
    mount = CameraMount()
    T = mount.T_cam_imu
    # The optical axis (camera z) points down the body z axis.
    np.testing.assert_allclose(mount.R_body_cam @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    # T_cam_imu maps the camera centre (lever arm, body frame) to the camera origin.
    np.testing.assert_allclose(T[:3, :3] @ mount.lever_arm_m + T[:3, 3], 0.0, atol=1e-12)


def test_texture_is_periodic_and_textured(texture):
    tex = texture.levels[0]
    # Wrap-around continuity: the step across the seam is like any other neighbouring step.
    seam = np.abs(tex[:, 0].astype(float) - tex[:, -1].astype(float)).mean()
    inner = np.abs(np.diff(tex.astype(float), axis=1)).mean()
    assert seam < 2.0 * inner
    assert tex.std() > 40
