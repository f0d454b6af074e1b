"""Frame stream -> body-frame measurements: the rotation between consecutive frames and, over
keyframe baselines, the ground's normal (the vertical: a tilt reference); tracks, frames, time, quality."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from pipeline.so3 import matrix_to_rotvec
from pipeline.vision.keyframe import KeyframeConfig, KeyframeMeasurement, keyframe_measurement
from pipeline.vision.gyro_prior import GyroAttitude, TiltPrior
from pipeline.vision.rotation import rotation_from_flow
from pipeline.vision.time_offset import estimate_time_offset
from pipeline.vision.tracker import TURN_WARP_DEG, KltTracker, TrackerConfig
from pipeline.vision.vignetting import MIN_OBSERVATIONS, flat_field, vignetting_from_tracks


@dataclass(frozen=True)
class CameraModel:
    K: np.ndarray
    dist: np.ndarray
    R_body_cam: np.ndarray  # camera -> body rotation (from T_cam_imu)
    timeshift_s: float = 0.0  # t_imu = t_cam + timeshift
    # The camera's optical centre in the body frame [m] (from T_cam_imu): the lever arm between what
    # the flow's translation sees and what the accelerometer feels.
    position_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def from_camchain(cam: dict) -> "CameraModel":
        fu, fv, cu, cv = cam["intrinsics"]
        K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]])
        d = list(cam.get("distortion_coeffs") or [])
        dist = np.array((d + [0.0] * 5)[:5] if cam.get("distortion_model", "radtan") in ("radtan", "plumb_bob") else [0.0] * 5)
        T = np.asarray(cam.get("T_cam_imu") if cam.get("T_cam_imu") is not None else np.eye(4), dtype=float)
        # T_cam_imu maps body points into the camera: the camera's centre is where it maps to 0.
        return CameraModel(K, dist, T[:3, :3].T, float(cam.get("timeshift_cam_imu") or 0.0), -T[:3, :3].T @ T[:3, 3])


@dataclass
class FlowConfig:
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    # The vignetting is measured from the tracks' brightness over this many frames in which the image
    # moves, with at least vignetting_observations track observations (pipeline.vision.vignetting):
    # the flight's first, in the flow stage's first pass (measure_first_pass), or each span's when
    # measure_pairs is given none; then the frames are flattened. 0: never. Its error is the model's
    # and the ground's, not the data's: against the simulator's true fall-off the log V rms summed
    # over nine flights was 0.172 from 300 frames and 0.164 from 150 (fused and the flow's errors
    # unchanged), and the first pass tracks 150 frames fewer (~0.55 s of the demo's stage).
    vignetting_frames: int = 150
    # In moving frames (the fit needs MIN_OBSERVATIONS of tracks seen twice): low texture observes longer.
    vignetting_observations: int = 3 * MIN_OBSERVATIONS // 2
    min_inliers: int = 25
    min_inlier_ratio: float = 0.5
    max_residual_px: float = 1.0
    max_sigma_deg: float = 0.1
    # Gate against the gyro: over one frame interval the gyro's rotation is good to ~0.01 deg (white
    # noise ~0.003 deg, motor vibration ~0.01 deg, a 0.5 deg/s bias 0.025 deg at 20 fps). The gate is
    # gate_factor x the median flow-gyro disagreement of the flight (its typical size, whatever the
    # IMU), kept within [gate_min_deg, gate_max_deg].
    gate_factor: float = 3.0
    gate_min_deg: float = 0.05
    gate_max_deg: float = 0.5
    # Tracking errors of neighbouring features are correlated (a smooth patch biases them alike), so
    # the least-squares covariance is optimistic; this factor, measured on simulated flights (median
    # NEES of ok measurements), makes it honest.
    cov_scale: float = 2.0
    # Scale change between frames (|t_z / d|: a climb or descent near the ground): the rotation across
    # the optical axis is then biased, by about zoom_error_deg x |t_z/d| degrees (measured on
    # simulated climbs: 0.02-0.06 deg a pair at 3-6 % zoom a frame), the same way for a whole climb;
    # that is added to the covariance of those two axes. The rotation about the optical axis, which
    # a zoom (radial) does not trade with, errs by 0.002 deg rms on such pairs: beyond max_zoom a
    # pair is used about that axis alone (axial_ok; its covariance across it widened by
    # axial_across_deg), not flagged, so that a climb does not lose the heading.
    zoom_error_deg: float = 1.0
    max_zoom: float = 0.03
    axial_across_deg: float = 5.0
    # Translation (u = t/d, the fit's) trades with the rotation about the axes across the optical axis
    # (a small tilt and a small shift move the image alike; the plane's perspective separates them only
    # partly): errors of ~0.5 deg x |u| a pair were measured in forward flight, the same sign for a
    # whole leg, which the filter would integrate as gyro bias. This much times |u| is added to the
    # variance of those two axes for the filter (after the quality flags, which judge the fit alone):
    # where the vehicle translates, tilt comes from gravity and the ground's normal, and the flow
    # keeps the heading (about the optical axis, which the ambiguity leaves alone). Most of that
    # fixed part came from tracks the forward-backward check let through at 1 px (TrackerConfig.
    # fb_threshold_px); at 0.3 px it is 0.08-0.26 deg x |u| (0.18-0.44 before), and on 42 simulated
    # flights fused summed 7.375 deg at 6 deg, 7.267 at 4, 7.195 at 3, 7.128 at 2, 7.195 at 1 (at
    # 1 px: 7.576 at 6 deg, 8.761 at 1).
    translation_error_deg: float = 2.0
    smooth_translation: bool = False  # prior: t/d changes little between pairs (lags when accelerating)
    normal_sigma_deg: float = 3.0  # trust in the tilt prior (gyro drift since the still start)
    # The keyframes' measured ground normals correct the tilt prior of the next frames for this long
    # [s], trusted to normal_sigma_measured_deg. Every degree of error in the prior's normal leaks
    # into the pair's rotation in proportion to the translation (u = t/d: in a 2 %-a-frame climb a
    # 1-deg error is 0.01 deg a pair, the same way for the whole climb; in forward flight the same
    # into yaw), which chained pairs then integrate as if it were gyro bias.
    measured_normal_hold_s: float = 3.0
    normal_sigma_measured_deg: float = 0.5
    time_offset: str | float = "auto"  # "auto" (estimate), "camchain", or seconds
    # Rotation and ground normal over keyframe baselines (pipeline.vision.keyframe); None: not measured.
    keyframe: KeyframeConfig | None = field(default_factory=KeyframeConfig)
    keyframe_gate_deg: float = 1.0  # keyframe rotations further than this from the gyro's are flagged
    # Where the camera turns about its optical axis by more than this between frames [deg], the
    # previous frame is turned by the gyro's prediction before tracking (KltTracker.step's warp).
    warp_turn_deg: float = TURN_WARP_DEG
    # Where the last pair's plane fit zoomed by more than this (|t_z / d| a frame: a climb or descent
    # near the ground), the prediction and the warp also carry that pair's translation over the plane
    # (its zoom), which the gyro cannot see: Lucas-Kanade's translational window then no longer sees
    # its texture scale within it, which leaned the tracks (0 or None: never).
    warp_zoom: float | None = 0.005


@dataclass
class FlowResult:
    t0_ns: np.ndarray
    t1_ns: np.ndarray
    rotvec: np.ndarray  # (n, 3) body frame, R_b0b1
    cov: np.ndarray  # (n, 3, 3) body frame
    tracks: np.ndarray
    inliers: np.ndarray
    residual_px: np.ndarray
    method: list[str]
    ok: np.ndarray
    reason: list[str]
    time_offset_s: float
    time_offset_estimate_s: float
    time_offset_sigma_s: float
    time_offset_source: str
    gyro_disagreement_deg: np.ndarray
    # Pairs not ok as a whole whose rotation about the optical axis is (zooming beyond max_zoom): their
    # covariance across the axis is wide. The filter takes them with the ok ones.
    axial_ok: np.ndarray
    # Keyframe measurements (columns of keyframes.parquet: t0_ns, t1_ns, rotvec, cov, ok, reason, and
    # up, up_cov, up_ok, up_reason: world up in the body frame at t1 from the ground's normal).
    keyframes: dict | None = None
    # The vignetting measured and flattened (pipeline.vision.vignetting): per pair whether its frames
    # were flat, and the distinct coefficients (a, b, c) of log V = a x^2 + b y^2 + c r^4 (one set for
    # the flight from the flow stage; one per span when each span measured its own).
    flattened: np.ndarray | None = None
    vignetting: list | None = None
    # The ground's normal each pair's fit took as its prior (body frame at t0, down; NaN where none)
    # and the rotation vector's sensitivity to it (n, 3, 3), body frame: the fuse stage re-linearises
    # the pairs about its own vertical (pipeline.estimation.fuse.normal_corrected_flow).
    normal_prior: np.ndarray | None = None
    normal_sensitivity: np.ndarray | None = None
    # The camera's displacement over each pair divided by its distance to the ground plane at t0, in the
    # body frame at t1 (n, 3) [1]: the plane fit's t/d (zero where the fit found no translation, NaN
    # where there was no plane fit). Times the distance it is the camera's metric displacement: the
    # fuse stage takes accelerations from it (pipeline.estimation.kinematics).
    translation: np.ndarray | None = None


def _predictor(model: CameraModel, R_c0c1: np.ndarray, u: np.ndarray | None = None,
               n: np.ndarray | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Pixels of the previous frame -> their predicted pixels in the next: the rotation R_c0c1 alone,
    or with ``u`` (t/d) and the plane's normal ``n`` the plane's homography R10 + u n^T."""
    H = R_c0c1.T if u is None else R_c0c1.T + np.outer(u, n)

    def predict(pts: np.ndarray) -> np.ndarray:
        x = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), model.K, model.dist).reshape(-1, 2)
        X = np.column_stack([x, np.ones(x.shape[0])]) @ H.T
        img, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), model.K, model.dist)
        return img.reshape(-1, 2)

    return predict


def _gyro_prediction(model: CameraModel, gyro: GyroAttitude | None, prev_t: int | None, t_cam: int,
                     shift_ns: int) -> tuple[np.ndarray | None, Callable | None]:
    """The gyro's rotation of the camera between two frames (R_c0c1) and the tracker's prediction from
    it; (None, None) without a gyro covering both instants."""
    if prev_t is None or gyro is None:
        return None, None
    t0, t1 = prev_t + shift_ns, t_cam + shift_ns
    if not gyro.covers(np.array([t0, t1])).all():
        return None, None
    prior_c = model.R_body_cam.T @ gyro.relative_matrix(t0, t1) @ model.R_body_cam
    return prior_c, _predictor(model, prior_c)


_BLUR_RADIUS = 6  # GaussianBlur's own kernel for sigma 2 px on 8-bit images: 13 taps
_BLUR_G = cv2.getGaussianKernel(2 * _BLUR_RADIUS + 1, 2.0, cv2.CV_64F).ravel()


def smoothed_brightness(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The image blurred by a Gaussian (sigma 2 px) and interpolated bilinearly at the points ``xy``
    (n, 2), computed at the points alone: per point, the 14 x 14 pixels under the Gaussian weighed by
    the Gaussian convolved with the bilinear weights (separable). Equal to GaussianBlur-then-remap in
    floating point (at the image's edge the pixels are repeated); the whole-frame blur was 0.9 ms a
    frame of the first pass, this is ~0.05 ms."""
    return _smoothed_brightness(np.ascontiguousarray(img), np.ascontiguousarray(xy, dtype=np.float64), _BLUR_G)


@numba.njit(cache=True, nogil=True)
def _smoothed_brightness(img, xy, g):
    h, w = img.shape
    m = g.size + 1
    out = np.empty(xy.shape[0])
    wx = np.empty(m)
    wy = np.empty(m)
    r = g.size // 2
    for n in range(xy.shape[0]):
        fx, fy = np.floor(xy[n, 0]), np.floor(xy[n, 1])
        ax, ay = xy[n, 0] - fx, xy[n, 1] - fy
        for j in range(m):
            wx[j] = (1.0 - ax) * (g[j] if j < g.size else 0.0) + ax * (g[j - 1] if j > 0 else 0.0)
            wy[j] = (1.0 - ay) * (g[j] if j < g.size else 0.0) + ay * (g[j - 1] if j > 0 else 0.0)
        x0, y0 = int(fx) - r, int(fy) - r
        acc = 0.0
        for i in range(m):
            row = min(max(y0 + i, 0), h - 1)
            s = 0.0
            for j in range(m):
                s += wx[j] * img[row, min(max(x0 + j, 0), w - 1)]
            acc += wy[i] * s
        out[n] = acc
    return out


def _observe_brightness(obs: list[np.ndarray], i: int, step, img: np.ndarray) -> bool:
    """Appends the tracks' brightness in frame ``i`` (frame, track, x, y, brightness) to ``obs``, each
    smoothed over a few pixels (its window's texture averaged out); whether the image moved."""
    bright = smoothed_brightness(img, step.cur)
    obs.append(np.column_stack([np.full(step.ids.size, i), step.ids, step.cur, bright]))
    return bool(np.median(np.abs(step.cur - step.prev).sum(axis=1)) > 0.5)


def _vignetting_of(obs: list[np.ndarray], model: CameraModel) -> np.ndarray:
    o = np.vstack(obs)
    return vignetting_from_tracks(o[:, 0].astype(np.int64), o[:, 1].astype(np.int64), o[:, 2], o[:, 3], o[:, 4],
                                  model.K)


def _measuring_shift_s(model: CameraModel, cfg: FlowConfig) -> float:
    """The camera-IMU offset the pairs are measured with (the gyro prior's): camera.yaml's unless a
    value is given; the estimate from the data only comes after (finish_flow)."""
    return model.timeshift_s if cfg.time_offset in ("auto", "camchain") else float(cfg.time_offset)


def _tracked(tracker: KltTracker, img: np.ndarray, prev_mean: float | None, predict, warp=None, levels=None):
    """One tracker step on ``img`` gain-matched to the previous frame's mean brightness (None: the
    first frame); (step, the matched image, img's mean)."""
    cur_mean = cv2.mean(img)[0]
    img_m = gain_matched(prev_mean, img, cur_mean) if prev_mean is not None else img
    return tracker.step(img_m, predict, warp, levels), img_m, cur_mean


def turning_warp(model: CameraModel, prior_c: np.ndarray | None, predict, min_turn_rad: float,
                 zooming: bool = False) -> np.ndarray | None:
    """The predicted image motion between two frames as a similarity (2, 3) where the camera turns
    about its optical axis by more than ``min_turn_rad`` between them or the prediction zooms
    (``zooming``), else None."""
    if prior_c is None:
        return None
    turning = min_turn_rad > 0 and abs(np.arctan2(prior_c[1, 0], prior_c[0, 0])) >= min_turn_rad
    if not (turning or zooming):
        return None
    w, h = 2.0 * model.K[0, 2] + 1.0, 2.0 * model.K[1, 2] + 1.0  # the principal point near the centre
    grid = np.array([[x, y] for x in (0.2 * w, 0.5 * w, 0.8 * w) for y in (0.2 * h, 0.5 * h, 0.8 * h)])
    A, _ = cv2.estimateAffinePartial2D(grid.astype(np.float32), predict(grid).astype(np.float32), method=cv2.LMEDS)
    return A


@dataclass
class FirstPass:
    """The flow stage's first pass (:func:`measure_first_pass`)."""

    rows: list  # the leading motionless pairs, measured (as measure_pairs' rows)
    vignetting: np.ndarray | None  # log V coefficients (a, b, c); None: too few moving frames
    restart: int  # index of the frame the second (flattened) pass starts from: its pairs follow the rows'


def measure_first_pass(frames: Iterable[tuple[int, np.ndarray]], model: CameraModel, gyro: GyroAttitude | None,
                       cfg: FlowConfig, tilt: TiltPrior | None = None, still: np.ndarray | None = None) -> FirstPass:
    """The flight's vignetting (log V = a x^2 + b y^2 + c r^4, pipeline.vision.vignetting) from the
    tracks' brightness over its first ``cfg.vignetting_frames`` moving frames, so that every span of
    the flight is flattened from its first frame (estimated in each span, the first 300 moving frames
    of every span were not). Past the leading motionless pairs it only tracks: those pairs are
    measured here, unflattened, and not again, since where the image does not move the vignetting
    cannot lean a track (its window's weights only matter to a displacement). On the demo that is a
    still start of 500 frames that used to be tracked twice (2.5-3 s of the stage on one core)."""
    rows, vignetting, restart = _measure(frames, model, gyro, cfg, None, tilt, still, None, first_pass=True)
    return FirstPass(rows, vignetting, restart)


def gain_matched(prev_mean: float, cur: np.ndarray, cur_mean: float) -> np.ndarray:
    """``cur`` (mean brightness ``cur_mean``) scaled to the previous frame's mean brightness:
    Lucas-Kanade assumes constant brightness and an auto-exposure step would bias it. The means
    are the caller's (cv2.mean, 10x numpy's on a uint8 image), each frame's computed once."""
    m0, m1 = prev_mean, cur_mean
    if m1 <= 1.0 or abs(m0 / m1 - 1.0) < 0.02:
        return cur
    return cv2.convertScaleAbs(cur, alpha=m0 / m1)


def compute_flow(frames: Iterable[tuple[int, np.ndarray]], model: CameraModel, gyro: GyroAttitude | None,
                 config: FlowConfig | None = None, progress: Callable[[int], None] | None = None,
                 tilt: TiltPrior | None = None, still: np.ndarray | None = None,
                 vignetting: np.ndarray | None = None) -> FlowResult:
    """Rotation measurements between consecutive frames ``(t_cam_ns, grey image)``.

    ``tilt`` (optional) supplies the ground's normal in the camera frame as a prior for the planar fit.
    """
    cfg = config or FlowConfig()
    return finish_flow(measure_pairs(frames, model, gyro, cfg, progress, tilt, still, vignetting), model, gyro, cfg)


def measure_pairs(frames: Iterable[tuple[int, np.ndarray]], model: CameraModel, gyro: GyroAttitude | None,
                  cfg: FlowConfig, progress: Callable[[int], None] | None = None,
                  tilt: TiltPrior | None = None, still: np.ndarray | None = None,
                  vignetting: np.ndarray | None = None) -> list[tuple[int, int, object]]:
    """The per-frame work (tracking and one rotation fit per consecutive pair): ``(t0_cam, t1_cam, fit)``.

    Independent spans of a frame sequence can be measured in parallel and their lists concatenated
    (the tracks restart at each span's first frame); :func:`finish_flow` then needs them all.
    ``still``: motionless intervals on the IMU clock (m, 2) [ns]; a pair inside one is fitted as a
    pure rotation. ``vignetting``: the flight's coefficients (:func:`measure_first_pass`), the frames
    flattened from the first; None: measured here over the span's first moving frames."""
    return _measure(frames, model, gyro, cfg, progress, tilt, still, vignetting)[0]


def _measure(frames, model: CameraModel, gyro: GyroAttitude | None, cfg: FlowConfig, progress, tilt, still, vignetting,
             first_pass: bool = False) -> tuple[list, np.ndarray | None, int]:
    """measure_pairs' loop: (rows, the vignetting measured, the first pass's restart frame). With
    ``first_pass`` it stops once the vignetting is measured, and fits only the leading motionless
    pairs (:func:`measure_first_pass`)."""
    tracker = KltTracker(cfg.tracker)
    rows = []
    shift_ns = int(round(_measuring_shift_s(model, cfg) * 1e9))
    kcfg = cfg.keyframe
    keys: list[tuple] = []  # open keyframes, staggered: (frame index, t_cam, track ids, pixels)
    prev_t = None
    prev_img = None
    prev_mean = 0.0
    observing = cfg.vignetting_frames > 0 and vignetting is None
    obs: list[np.ndarray] = []
    moving_frames = 0
    observed = 0  # track observations in the moving frames
    flat = None  # the flat field, once the vignetting is measured
    given = vignetting
    vignetting = np.zeros(3) if given is None else np.asarray(given, dtype=float)
    u_prev = None
    essential_wait = 0  # frames before the essential-matrix fallback may be tried again
    down_w, down_t = None, None  # the latest measured ground normal, in the tilt prior's world frame
    restart = None  # first pass: the first moving pair's first frame
    zoom_un = None  # the last pair's (t/d, the plane's normal) where it zoomed by more than cfg.warp_zoom
    i = -1
    for i, (t_cam, img) in enumerate(frames):
        prior_c, predict = _gyro_prediction(model, gyro, prev_t, t_cam, shift_ns)
        zooming = prior_c is not None and zoom_un is not None and restart is None
        if zooming:
            # Over one frame t/d changes little: the last pair's, turned into this pair's first frame.
            predict = _predictor(model, prior_c, prior_c.T @ zoom_un[0], zoom_un[1])
        if given is not None and i == 0:
            flat = flat_field(img.shape[:2], model.K, vignetting)
        if flat is not None:
            img = cv2.multiply(img, flat, dtype=cv2.CV_8U)
        # Past the leading still frames the first pass tracks as it always did (no warp, no fit): its
        # brightness observations, and so the vignetting, are those of a plain tracker.
        warp = turning_warp(model, prior_c, predict, np.radians(cfg.warp_turn_deg), zooming) if restart is None else None
        # Where the IMU says the camera stands still, the image moves by the gyro's turn (predicted) and
        # a fraction of a pixel: Lucas-Kanade's base level alone reaches that, without the coarse
        # level's 0.3-0.8 ms a frame (200 tracks, 21-px window).
        motionless = prev_t is not None and still is not None and _inside(still, prev_t + shift_ns, t_cam + shift_ns)
        step, img_m, cur_mean = _tracked(tracker, img, prev_mean if prev_img is not None else None, predict, warp,
                                         0 if motionless else None)
        if observing and step is not None and step.ids.size:
            if _observe_brightness(obs, i, step, img_m):
                moving_frames += 1
                observed += step.ids.size
            if moving_frames >= cfg.vignetting_frames and observed >= cfg.vignetting_observations:
                vignetting = _vignetting_of(obs, model)
                if first_pass:
                    # Measured while still motionless: this frame's pair is the second pass's first.
                    return rows, vignetting, i - 1 if restart is None else restart
                flat = flat_field(img.shape[:2], model.K, vignetting)
                observing, obs = False, []
                if flat is not None:
                    # From the next frame on the frames are flat; the tracker's last frame too, so
                    # that no pair mixes the two.
                    tracker.flatten(flat)
                    img = cv2.multiply(img, flat, dtype=cv2.CV_8U)
                    cur_mean = cv2.mean(img)[0]
        motionless = motionless and step is not None
        if first_pass and i == 0:
            # The still start: a motionless interval that begins with the frames (the first frame may
            # come a little before the IMU's first sample).
            lead_end = still[0, 1] if still is not None and still.size and still[0, 0] <= t_cam + shift_ns + 500_000_000 \
                else None
        if first_pass and restart is None and step is not None and (lead_end is None or t_cam + shift_ns > lead_end):
            restart = i - 1
            if not observing:
                break
        if step is not None and restart is None:
            measured = down_t is not None and (prev_t - down_t) * 1e-9 <= cfg.measured_normal_hold_s
            if not measured:
                down_w = None
            n_prior = tilt.ground_normal_cam(prev_t + shift_ns, down_w) if tilt is not None else None
            n_sigma = cfg.normal_sigma_measured_deg if measured else cfg.normal_sigma_deg
            fr = rotation_from_flow(step.prev, step.cur, model.K, model.dist, prior_c, u_prev=u_prev,
                                    normal_prior=n_prior, normal_sigma_rad=np.radians(n_sigma),
                                    try_essential=essential_wait == 0, motionless=motionless)
            # The fallback costs ~10 ms; where it did not beat the plane, wait before trying again.
            if essential_wait:
                essential_wait -= 1
            elif fr.method != "essential" and fr.inliers < cfg.min_inlier_ratio * fr.tracks:
                essential_wait = 20
            good = fr.method == "homography" and fr.inliers >= cfg.min_inliers
            u_prev = fr.u if (good and cfg.smooth_translation) else None  # restarts after a bad pair
            zoom_un = (fr.u, n_prior) if (good and n_prior is not None and cfg.warp_zoom and fr.u is not None
                                          and abs(fr.u[2]) > cfg.warp_zoom) else None
            kms = []
            if kcfg is not None:
                still_open = []
                for key in keys:
                    if key[0] == i - 1:
                        # A keyframe's tracks include the corners detected on it for this step.
                        still_open.append((i - 1, key[1], step.ids, step.prev))
                        continue
                    a, b = _common_tracks(key[2], step.ids)
                    common = key[2][a]
                    if (t_cam - key[1]) * 1e-9 >= kcfg.max_s or common.size < max(kcfg.min_share * key[2].size,
                                                                                  kcfg.min_common):
                        kms.append(_keyframe_pair(key[1], key[3][a], t_cam, step.cur[b], model, gyro, tilt,
                                                  shift_ns, kcfg))
                        km = kms[-1][2]
                        if km.ok and tilt is not None:
                            # Averaged with the last one (the staggered keyframes give one every
                            # 0.25 s, each good to ~0.1-0.2 deg).
                            d = tilt.to_world(t_cam + shift_ns, km.normal_c1)
                            d = d if down_w is None else d + down_w
                            down_w, down_t = d / np.linalg.norm(d), t_cam
                    else:
                        still_open.append(key)
                keys = still_open
                # Keyframes open every max_s / staggered: a normal that often, each over a full baseline.
                if len(keys) < kcfg.staggered and (not keys or (t_cam - max(k[1] for k in keys)) * 1e-9
                                                   >= kcfg.max_s / kcfg.staggered - 1e-6):
                    keys.append((i, t_cam, step.ids, step.cur))
            rows.append((prev_t, t_cam, fr, kms, vignetting if flat is not None else None))
        prev_t, prev_img, prev_mean = t_cam, img, cur_mean
        if progress:
            progress(i)
    return rows, None, (max(i, 0) if restart is None else restart)


def _common_tracks(ids_a: np.ndarray, ids_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``ids_a`` and ``ids_b`` (both ascending, as the tracker keeps its ids) of the ids
    they share: np.intersect1d's return_indices, by one binary search instead of a sort (~30 us a
    keyframe and frame)."""
    if ids_a.size == 0 or ids_b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pos = np.minimum(np.searchsorted(ids_b, ids_a), ids_b.size - 1)
    a = np.flatnonzero(ids_b[pos] == ids_a)
    return a, pos[a]


def _inside(intervals: np.ndarray, t0: int, t1: int) -> bool:
    """Whether [t0, t1] lies inside one of the sorted, disjoint ``intervals`` (m, 2)."""
    i = int(np.searchsorted(intervals[:, 0], t0, side="right")) - 1
    return i >= 0 and t1 <= intervals[i, 1]


def _keyframe_pair(t_key: int, key_pts: np.ndarray, t_cam: int, cur: np.ndarray, model: CameraModel,
                   gyro: GyroAttitude | None, tilt: TiltPrior | None, shift_ns: int, kcfg: KeyframeConfig):
    """(t_key, t_now, measurement) from the keyframe's tracks still alive now (:func:`keyframe_measurement`)."""
    R_bc = model.R_body_cam
    prior = np.eye(3)
    if gyro is not None and gyro.covers(np.array([t_key + shift_ns, t_cam + shift_ns])).all():
        prior = R_bc.T @ gyro.relative_matrix(t_key + shift_ns, t_cam + shift_ns) @ R_bc
    n_prior = tilt.ground_normal_cam(t_cam + shift_ns) if tilt is not None else None
    return t_key, t_cam, keyframe_measurement(key_pts, cur, model.K, model.dist, prior, n_prior, kcfg)


def finish_flow(rows: list[tuple[int, int, object]], model: CameraModel, gyro: GyroAttitude | None,
                cfg: FlowConfig) -> FlowResult:
    """Body-frame rotations, covariances, quality flags, the camera-IMU time offset and the gyro gate
    over every measured pair."""
    shift0 = _measuring_shift_s(model, cfg)
    R_bc = model.R_body_cam
    n = len(rows)
    t0c = np.array([r[0] for r in rows], dtype=np.int64)
    t1c = np.array([r[1] for r in rows], dtype=np.int64)
    rot_c = matrix_to_rotvec(np.array([r[2].R_c0c1 for r in rows]).reshape(n, 3, 3))  # one call for all
    rotvec = rot_c @ R_bc.T  # body frame: R_b0b1 = R_bc R_c0c1 R_bc^T, so r_b = R_bc r_c
    with np.errstate(invalid="ignore"):  # failed fits carry an infinite covariance on purpose
        cov = cfg.cov_scale * np.array([R_bc @ r[2].cov @ R_bc.T for r in rows]).reshape(n, 3, 3)
    # Each fit's t/d (camera frame; zero where the fit has none): its z part is the zoom, its size the
    # translation that trades with the rotation.
    u_fit = np.array([r[2].u if r[2].u is not None else np.full(3, np.nan) for r in rows], dtype=np.float64).reshape(n, 3)
    u = np.nan_to_num(u_fit)
    zoom = np.abs(u[:, 2])
    across = R_bc @ np.diag([1.0, 1.0, 0.0]) @ R_bc.T  # the camera's x and y axes, in the body frame
    cov = cov + (np.radians(cfg.zoom_error_deg) * zoom)[:, None, None] ** 2 * across[None]
    tracks = np.array([r[2].tracks for r in rows], dtype=np.int64)
    inliers = np.array([r[2].inliers for r in rows], dtype=np.int64)
    resid = np.array([r[2].residual_px for r in rows], dtype=np.float64)
    method = [r[2].method for r in rows]

    ok, reason = _quality(cfg, method, tracks, inliers, resid, cov)
    cov = cov + (np.radians(cfg.translation_error_deg) * np.linalg.norm(u, axis=1))[:, None, None] ** 2 * across[None]
    zooming = ok & (zoom > cfg.max_zoom)
    cov[zooming] += np.radians(cfg.axial_across_deg) ** 2 * across
    # Time: the offset from the data, or as given.
    est, est_sigma = float("nan"), float("nan")
    if gyro is not None and n:
        est, est_sigma, _ = estimate_time_offset(gyro, t0c + int(round(shift0 * 1e9)), t1c + int(round(shift0 * 1e9)),
                                                 rotvec, ok & ~zooming)
        if np.isfinite(est):
            est += shift0
    if cfg.time_offset == "auto" and np.isfinite(est):
        offset, source = est, "estimated from the data (flow vs gyro)"
    elif cfg.time_offset in ("auto", "camchain"):
        offset, source = model.timeshift_s, "camera.yaml timeshift_cam_imu"
    else:
        offset, source = float(cfg.time_offset), "given"
    shift = int(round(offset * 1e9))
    t0 = t0c + shift
    t1 = t1c + shift
    disagreement = gyro_disagreement_deg(gyro, t0, t1, rotvec)
    if gyro is not None and n:
        cover = np.isfinite(disagreement)
        typical = disagreement[ok & cover]
        gate = cfg.gate_max_deg
        if typical.size >= 20:
            gate = float(np.clip(cfg.gate_factor * np.median(typical), cfg.gate_min_deg, cfg.gate_max_deg))
        bad = cover & (disagreement > gate)
        for j in np.nonzero(bad & ok)[0]:
            reason[j] = f"disagrees with the gyro by {disagreement[j]:.2f} deg"
        ok &= ~bad
    # The gyro gate judged the zooming pairs with the others; those it kept count about the axis only.
    axial_ok = ok & zooming
    for j in np.nonzero(axial_ok)[0]:
        reason[j] = f"zooming {100 * zoom[j]:.1f} % a frame: used about the optical axis only"
    ok &= ~zooming
    keyframes = _keyframe_table([km for r in rows if len(r) > 3 for km in r[3]], R_bc, shift, gyro, cfg)
    # r_b = R_bc r_c and n_c = R_bc^T n_b: d r_b / d n_b = R_bc (d r_c / d n_c) R_bc^T.
    held = [r[2].normal_prior is not None for r in rows]
    normal_prior = np.array([r[2].normal_prior if h else np.full(3, np.nan) for r, h in zip(rows, held)],
                            dtype=np.float64).reshape(n, 3) @ R_bc.T
    sens_c = np.array([r[2].normal_sensitivity if h else np.zeros((3, 3)) for r, h in zip(rows, held)],
                      dtype=np.float64).reshape(n, 3, 3)
    normal_sensitivity = R_bc @ sens_c @ R_bc.T
    flattened = np.array([len(r) > 4 and r[4] is not None for r in rows], dtype=bool)
    spans = {tuple(np.round(r[4], 6)) for r in rows if len(r) > 4 and r[4] is not None}
    return FlowResult(t0, t1, rotvec, cov, tracks, inliers, resid, method, ok, reason, float(offset), float(est),
                      float(est_sigma), source, disagreement, axial_ok, keyframes, flattened=flattened,
                      vignetting=[[float(c) for c in v] for v in sorted(spans)], normal_prior=normal_prior,
                      normal_sensitivity=normal_sensitivity, translation=-(u_fit @ R_bc.T))


def gyro_disagreement_deg(gyro: GyroAttitude | None, t0: np.ndarray, t1: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Angle between each measured rotation (body frame, t0 -> t1 on the IMU clock) and the gyro's
    [deg]; NaN where the gyro does not cover the interval (or there is no gyro)."""
    out = np.full(t0.size, np.nan)
    if gyro is None or t0.size == 0:
        return out
    cover = gyro.covers(t0) & gyro.covers(t1)
    out[:] = np.degrees(np.linalg.norm(gyro.relative(t0, t1) - rotvec, axis=1))
    out[~cover] = np.nan
    return out


def _keyframe_table(kms: list, R_bc: np.ndarray, shift: int, gyro: GyroAttitude | None, cfg: FlowConfig) -> dict:
    """The keyframe measurements as body-frame columns on the IMU clock, gated against the gyro."""
    m = len(kms)
    t0 = np.array([k[0] for k in kms], dtype=np.int64) + shift
    t1 = np.array([k[1] for k in kms], dtype=np.int64) + shift
    ms: list[KeyframeMeasurement] = [k[2] for k in kms]
    rot_c = matrix_to_rotvec(np.array([x.R_c0c1 for x in ms]).reshape(m, 3, 3))
    rotvec = rot_c @ R_bc.T
    with np.errstate(invalid="ignore"):
        cov = np.array([R_bc @ x.cov_rot @ R_bc.T for x in ms]).reshape(m, 3, 3)
    ok = np.array([x.rot_ok for x in ms], dtype=bool)
    reason = [x.rot_reason for x in ms]
    disagreement = gyro_disagreement_deg(gyro, t0, t1, rotvec)
    if gyro is not None and m:
        for j in np.nonzero(np.isfinite(disagreement) & ok & (disagreement > cfg.keyframe_gate_deg))[0]:
            ok[j] = False
            reason[j] = f"disagrees with the gyro by {disagreement[j]:.2f} deg"
    up = np.array([-(R_bc @ x.normal_c1) for x in ms]).reshape(m, 3)  # the normal points down, at the ground
    up_cov = np.array([R_bc @ x.cov_c1 @ R_bc.T for x in ms]).reshape(m, 3, 3)
    return {"t0_ns": t0, "t1_ns": t1, "rotvec": rotvec, "cov": cov, "ok": ok, "reason": reason,
            "gyro_disagreement_deg": disagreement, "up": up, "up_cov": up_cov,
            "up_ok": np.array([x.ok for x in ms], dtype=bool), "up_reason": [x.reason for x in ms],
            "parallax": np.array([x.parallax for x in ms], dtype=np.float64),
            "common": np.array([x.common for x in ms], dtype=np.int64),
            "inliers": np.array([x.inliers for x in ms], dtype=np.int64),
            "residual_px": np.array([x.residual_px for x in ms], dtype=np.float64)}


def _quality(cfg: FlowConfig, method, tracks, inliers, resid, cov) -> tuple[np.ndarray, list[str]]:
    n = len(method)
    ok = np.ones(n, dtype=bool)
    reason = [""] * n
    sig = np.degrees(np.sqrt(np.max(np.diagonal(cov, axis1=1, axis2=2), axis=1))) if n else np.zeros(0)
    for j in range(n):
        why = ""
        if method[j] == "none":
            why = f"too few tracks ({tracks[j]}): low texture, blur or a jump" if tracks[j] < cfg.min_inliers else \
                "no consistent motion model (degenerate fit)"
        elif inliers[j] < cfg.min_inliers:
            why = f"too few inliers ({inliers[j]})"
        elif inliers[j] < cfg.min_inlier_ratio * tracks[j]:
            why = f"inlier ratio {inliers[j] / max(tracks[j], 1):.2f} is low"
        elif np.isfinite(resid[j]) and resid[j] > cfg.max_residual_px:
            why = f"residual {resid[j]:.2f} px is high (blur?)"
        elif not np.isfinite(sig[j]) or sig[j] > cfg.max_sigma_deg:
            why = f"poorly conditioned (sigma {sig[j]:.3f} deg)"
        if why:
            ok[j] = False
            reason[j] = why
    return ok, reason
