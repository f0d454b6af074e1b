"""Tracks on rendered ground: renewal by age, and the rotation chained from them over a long turn."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.sim.camera import R_BODY_CAM_DOWN, CameraMount, FrameRenderer, PinholeCamera, make_ground_texture
from pipeline.so3 import matrix_to_rotvec, quat_from_rotvec, quat_to_matrix
from pipeline.vision.rotation import rotation_from_flow
from pipeline.vision.flow import CameraModel, FlowConfig, _predictor, turning_warp
from pipeline.vision.tracker import KltTracker, TrackerConfig, similarity_warped

CAMERA = PinholeCamera(distortion=(-0.12, 0.05, 1e-4, -2e-4, 0.0))
MOUNT = CameraMount(R_body_cam=R_BODY_CAM_DOWN.copy(), lever_arm_m=np.zeros(3))


def _yaw(deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_rotvec(np.array([0.0, 0.0, np.radians(deg)])))


def _climb_then_turn(climb_frames: int = 60, turn_frames: int = 120, step_deg: float = 3.0):
    """Body poses of a climb from 8 to 25 m (the image zooms out) and then a hover turn on the spot."""
    poses = [(_yaw(0.0), np.array([3.0, 4.0, 8.0 + 17.0 * k / climb_frames])) for k in range(climb_frames)]
    poses += [(_yaw(step_deg * k), np.array([3.0, 4.0, 25.0])) for k in range(turn_frames + 1)]
    return poses


@pytest.fixture(scope="module")
def frames():
    renderer = FrameRenderer(CAMERA, MOUNT, make_ground_texture(1024, 0.06, seed=3), noise_std=2.0)
    rng = np.random.default_rng(0)
    poses = _climb_then_turn()
    return poses, [renderer.render(R, p, rng=rng) for R, p in poses]


def _yaw_sum_error_deg(poses, images, config: TrackerConfig, first: int) -> float:
    """Sum over the pairs from ``first`` on of (measured - true) yaw, the tracker fed every frame."""
    tracker = KltTracker(config)
    R_bc = MOUNT.R_body_cam
    err = 0.0
    for k, img in enumerate(images):
        step = tracker.step(img)
        if step is None or k <= first:
            continue
        true_c = R_bc.T @ (poses[k - 1][0].T @ poses[k][0]) @ R_bc
        fr = rotation_from_flow(step.prev, step.cur, CAMERA.K, CAMERA.dist, true_c)
        err += np.degrees(matrix_to_rotvec(R_bc @ fr.R_c0c1 @ R_bc.T)[2] - matrix_to_rotvec(poses[k - 1][0].T @ poses[k][0])[2])
    return err


def test_renewal_bounds_the_age_and_keeps_most_tracks_over_a_keyframe_baseline(frames):
    _, images = frames
    cfg = TrackerConfig()
    tracker = KltTracker(cfg)
    first_seen: dict[int, int] = {}
    alive = []
    for k, img in enumerate(images):
        step = tracker.step(img)
        if step is None:
            continue
        for i in step.ids:
            first_seen.setdefault(int(i), k - 1)
        alive.append(set(step.ids.tolist()))
        assert max(k - first_seen[int(i)] for i in step.ids) <= cfg.max_age_frames
        assert len(step.ids) >= cfg.min_tracks
    # Renewal takes one of the three cohorts at a time: over half a keyframe baseline (10 frames) a
    # keyframe keeps most of its tracks wherever it opens (the climb and the turn take a few more).
    shares = [len(alive[k] & alive[k + 10]) / len(alive[k]) for k in range(len(alive) - 10)]
    assert min(shares) >= 0.5 and np.median(shares) >= 0.6


def test_tracks_renewed_by_age_do_not_under_turn_after_a_climb(frames):
    poses, images = frames
    # 360 deg of turn after the climb: tracks that lived through the zoom follow their windows'
    # texture, not their corners, and under-turn; renewed ones stay on their features.
    renewed = _yaw_sum_error_deg(poses, images, TrackerConfig(), first=60)
    kept = _yaw_sum_error_deg(poses, images, TrackerConfig(refresh_frames=0), first=60)
    assert abs(kept) > 0.25  # the effect this guards against (-0.36 deg here)
    assert abs(renewed) < 0.15 and abs(renewed) < 0.4 * abs(kept)


def _yaw_sum_error_predicted_deg(poses, images, warp_turn_deg: float, first: int) -> float:
    """As _yaw_sum_error_deg with the tracker given the true rotation as its prediction, the previous
    frame turned by it first where it turns by more than ``warp_turn_deg`` (0: never)."""
    model = CameraModel(CAMERA.K, CAMERA.dist, MOUNT.R_body_cam)
    tracker = KltTracker(TrackerConfig())
    R_bc = MOUNT.R_body_cam
    err = 0.0
    for k, img in enumerate(images):
        true_c = R_bc.T @ (poses[k - 1][0].T @ poses[k][0]) @ R_bc if k else None
        predict = _predictor(model, true_c) if k else None
        warp = turning_warp(model, true_c, predict, np.radians(warp_turn_deg)) if k else None
        step = tracker.step(img, predict, warp)
        if step is None or k <= first:
            continue
        fr = rotation_from_flow(step.prev, step.cur, CAMERA.K, CAMERA.dist, true_c)
        err += np.degrees(matrix_to_rotvec(R_bc @ fr.R_c0c1 @ R_bc.T)[2] - matrix_to_rotvec(poses[k - 1][0].T @ poses[k][0])[2])
    return err


def test_the_previous_frame_turned_by_the_prediction_keeps_a_spin_from_under_turning(frames):
    poses, images = frames
    # The hover turn (3 deg a frame): Lucas-Kanade's window only translates, so without the warp its
    # turning texture makes the tracks slip back against the turn, pair after pair.
    plain = _yaw_sum_error_predicted_deg(poses, images, 0.0, first=60)
    warped = _yaw_sum_error_predicted_deg(poses, images, FlowConfig().warp_turn_deg, first=60)
    assert plain < -0.05  # the under-turn this guards against (-0.10 deg over 360 deg here)
    assert abs(warped) < 0.03 and abs(warped) < 0.3 * abs(plain)  # +0.009 deg


def _ground_truth_cur(renderer, pose0, pose1, prev: np.ndarray) -> np.ndarray:
    """Where the ground points seen at pixels ``prev`` from pose0 appear from pose1 (the ground is z = 0)."""
    import cv2

    R0, c0 = renderer.camera_pose(*pose0)
    R1, c1 = renderer.camera_pose(*pose1)
    x = cv2.undistortPoints(prev.reshape(-1, 1, 2).astype(np.float64), CAMERA.K, CAMERA.dist).reshape(-1, 2)
    rays = np.column_stack([x, np.ones(len(x))]) @ R0.T
    X = c0 + rays * (-c0[2] / rays[:, 2])[:, None]
    img, _ = cv2.projectPoints((X - c1) @ R1, np.zeros(3), np.zeros(3), CAMERA.K, CAMERA.dist)
    return img.reshape(-1, 2)


def test_the_carried_translation_tracks_on_the_base_level_as_the_pyramid_does():
    """A dash at 10 m (accelerating to 0.4 m, ~20 px, a frame), then a climb (the image zooms out):
    the gyro predicts none of it. Carrying each track's last residual into its guess, Lucas-Kanade
    runs without its pyramid level on almost every frame, keeps its tracks, and is as accurate."""
    renderer = FrameRenderer(CAMERA, MOUNT, make_ground_texture(1024, 0.06, seed=5), noise_std=2.0)
    rng = np.random.default_rng(1)
    x = np.cumsum(np.minimum(np.arange(40) * 0.02, 0.4))
    poses = [(_yaw(0.0), np.array([xi, 0.0, 10.0])) for xi in x]
    poses += [(_yaw(0.0), np.array([x[-1], 0.0, 10.0 + 0.33 * k])) for k in range(1, 31)]
    images = [renderer.render(R, p, rng=rng) for R, p in poses]
    model = CameraModel(CAMERA.K, CAMERA.dist, MOUNT.R_body_cam)
    levels: dict[bool, list[int]] = {True: [], False: []}
    errors: dict[bool, list[np.ndarray]] = {True: [], False: []}
    for carry in (True, False):
        tracker = KltTracker(TrackerConfig(carry_translation=carry))
        track = tracker._track

        def counted(src, img, prev, guess, lv, track=track, carry=carry):
            levels[carry].append(lv)
            return track(src, img, prev, guess, lv)

        tracker._track = counted
        for k, img in enumerate(images):
            step = tracker.step(img, _predictor(model, np.eye(3)) if k else None)
            if step is not None:
                # Tracks run low only where re-detection tops them up: the pyramid's least is 97 (the
                # dash's fastest frame, 17 px; 100 with session 28's 1-px forward-backward check).
                assert step.ids.size >= 0.9 * TrackerConfig().min_tracks
                truth = _ground_truth_cur(renderer, poses[k - 1], poses[k], step.prev)
                errors[carry].append(np.linalg.norm(step.cur - truth, axis=1))
    assert levels[False].count(0) == 0
    assert levels[True].count(0) >= 0.9 * len(images) and len(levels[True]) <= len(images) + 3
    carried, pyramid = (np.concatenate(errors[c]) for c in (True, False))
    assert carried.size >= 0.98 * pyramid.size  # no tracks lost for the missing level
    # Measured against the true image motion: median 0.042 / 0.042 px, p99 0.19 / 0.19 px.
    assert np.median(carried) <= 1.05 * np.median(pyramid) and np.quantile(carried, 0.99) <= 1.1 * np.quantile(pyramid, 0.99)


def test_the_zoom_carried_into_the_prediction_halves_a_low_climbs_track_errors():
    """A climb from 0.5 m at 5 % a frame, no rotation: Lucas-Kanade's window only translates, so the
    texture scaling within it leans every track. The plane's homography (the last pair's t/d, as the
    flow stage carries it) in the prediction and the warp leaves it the residual only."""
    renderer = FrameRenderer(CAMERA, MOUNT, make_ground_texture(1024, 0.06, seed=5), noise_std=2.0)
    rng = np.random.default_rng(1)
    heights = 0.5 * 1.05 ** np.arange(30)
    poses = [(np.eye(3), np.array([3.0, 4.0, z])) for z in heights]
    images = [renderer.render(R, p, rng=rng) for R, p in poses]
    model = CameraModel(CAMERA.K, CAMERA.dist, MOUNT.R_body_cam)
    still = np.eye(3)

    def median_error_px(zoom: bool) -> float:
        tracker, errs = KltTracker(TrackerConfig()), []
        for k, img in enumerate(images):
            predict, warp = (_predictor(model, still) if k else None), None
            if k and zoom:
                # x1 ~ (I + u n^T) x0 for the ground below (n the optical axis): u_z = d1 / d0 - 1.
                u = np.array([0.0, 0.0, heights[k] / heights[k - 1] - 1.0])
                predict = _predictor(model, still, u, np.array([0.0, 0.0, 1.0]))
                warp = turning_warp(model, still, predict, np.radians(FlowConfig().warp_turn_deg), zooming=True)
            step = tracker.step(img, predict, warp)
            if step is not None and k:
                errs.append(np.linalg.norm(step.cur - _ground_truth_cur(renderer, poses[k - 1], poses[k], step.prev), axis=1))
        return float(np.median(np.concatenate(errs)))

    plain, predicted = median_error_px(False), median_error_px(True)
    assert plain > 0.06  # the lean this guards against (0.085 px here)
    assert predicted < 0.6 * plain  # 0.041 px


@pytest.mark.parametrize("scale", [0.97, 0.995, 1.004, 1.03])
def test_a_zoom_warp_is_the_bicubic_warp_by_the_map_it_returns(frames, scale):
    """A similarity that barely turns is applied as a resize and a whole-pixel shift: the image is
    warpAffine's bicubic warp by the returned map, and that map is the zoom asked for, within half a
    pixel of shift and the small turn left out."""
    img = frames[1][70]
    h, w = img.shape
    asked = cv2.getRotationMatrix2D((300.0, 250.0), 0.1, scale)
    asked[:, 2] += (1.3, -0.7)
    out, used = similarity_warped(img, asked, np.radians(0.25))
    assert out.shape == img.shape and out.flags.c_contiguous
    ref = cv2.warpAffine(img, used, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    diff = np.abs(out.astype(int) - ref.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01  # rounding: 0.01-0.6 % of the pixels
    assert np.allclose(np.diag(used[:, :2]), scale, atol=1.5 / min(h, w)) and used[0, 1] == used[1, 0] == 0.0
    grid = np.array([[x, y, 1.0] for x in (0.0, w / 2, w - 1.0) for y in (0.0, h / 2, h - 1.0)])
    assert np.abs(grid @ used.T - grid @ asked.T).max() < 0.5 + np.radians(0.1) * np.hypot(w, h)
    # A turn from the threshold on is warped as asked.
    turned = cv2.getRotationMatrix2D((320.0, 240.0), 0.3, scale)
    out, used = similarity_warped(img, turned, np.radians(0.25))
    assert used is turned
    assert np.array_equal(out, cv2.warpAffine(img, turned, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE))


def test_a_turn_without_a_zoom_is_warped_bilinearly_and_one_with_a_zoom_bicubically(frames):
    img = frames[1][70]
    h, w = img.shape
    for scale, flags in ((1.0, cv2.INTER_LINEAR), (1.0005, cv2.INTER_LINEAR), (0.99, cv2.INTER_CUBIC),
                         (1.01, cv2.INTER_CUBIC)):
        turned = cv2.getRotationMatrix2D((320.0, 240.0), 1.2, scale)
        out, used = similarity_warped(img, turned, np.radians(0.25), bilinear_scale=0.002)
        assert used is turned
        assert np.array_equal(out, cv2.warpAffine(img, turned, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE))
