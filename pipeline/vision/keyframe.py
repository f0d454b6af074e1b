"""Measurements over a keyframe baseline: the ground plane's normal (the camera as a tilt
reference), and the rotation since the keyframe.

Over level ground the plane's normal is the vertical. A plane seen from two camera poses maps by

    x1 ~ H x0,   H = R10 + u n0^T,   u = t / d,

(normalised coordinates, ``n0`` the unit normal in the first camera's frame, ``d`` its distance to
the plane, ``t`` the translation in the second camera's frame). The normal enters only through
``u n0^T``, so it is determined in proportion to the parallax |u|: frame to frame (|u| ~ 1e-3 at 20
fps) it is lost in the tracking noise, over a baseline of one to two seconds (|u| ~ 0.05-0.3 at
survey speeds) it is good to a few hundredths of a degree. This is why the measurement uses a
keyframe, the tracked points' positions some frames back, and never consecutive frames.

The homography is fitted with RANSAC on undistorted points and refined by Gauss-Newton on the inliers
over (rotation, u, normal), the normal perturbed in its tangent plane (the usual polar angles are
singular at the optical axis, which is exactly where a downward camera's normal lies). The normal's
covariance is (J^T J)^-1 s^2 restricted to it. The result is expressed in the second (current)
frame: n1 = R10 n0. Unlike the specific force, it does not move when the body accelerates.

The keyframe's corners are the frame-to-frame tracks (re-tracking them straight from the keyframe
image with Lucas-Kanade was tried: the patches' rotation and perspective change over the baseline
made it worse, 0.47 against 0.20 deg median). The rotation since the keyframe comes with the fit and
is written for comparison; the filter uses the frame-to-frame rotations, which chained over the same
baseline are as accurate (0.03 deg median over 1 s on the same flight).

Flags: too little parallax (hovering, or too short a baseline), too few common tracks, a poor planar
fit (residual or inlier ratio: the scene is not one plane, e.g. trees or buildings), or a normal far
from the vertical predicted by the gyro and gravity (a slope: the plane is not level).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.so3 import rotvec_to_matrix as _exp
from pipeline.vision.rotation import plane_normal_equations, rotation_angles, translation_for_normal


@dataclass(frozen=True)
class KeyframeConfig:
    # A new keyframe after this long (1 s gave 55 normals with median error 0.20 deg on a simulated
    # figure-eight, 2 s gave 31 with the same error: rotation and perspective change the patches),
    max_s: float = 1.0
    min_share: float = 0.5  # ... or when fewer of the keyframe's tracks than this are left
    staggered: int = 4  # keyframes open at once, max_s / staggered apart: a normal every 0.25 s
    min_common: int = 40  # tracks common to the keyframe and the current frame
    min_parallax: float = 0.03  # |t / d| below this: the normal is not observable enough
    min_inlier_ratio: float = 0.8  # of the common tracks: below, the scene is not one plane
    max_residual_px: float = 0.6
    max_sigma_deg: float = 0.5  # normals less certain than this are not worth an update
    max_rot_sigma_deg: float = 0.2
    level_gate_deg: float = 6.0  # a normal this far from the predicted vertical: the ground is not level
    # The baseline's scale change |t_z / d| (a climb or descent near the ground) above which the normal
    # is flagged: tracks followed through that much zoom have drifted off their features (each step
    # leans a little, pipeline.vision.tracker), and the plane's perspective, which the normal is read
    # from, is what that drift bends. On 27 simulated flights tracked with the zoom in the prediction,
    # normals over baselines zooming by more than 50 % (climbs within a few metres of the ground) erred
    # by 2.2 deg median, 6 times their sigma; by 10-30 %, 0.3 deg median, one of 90 beyond 4 sigma.
    # Flagging from 10 % on cost the drag_wind flights (gusts: there the accelerometer does not keep
    # the vertical in a climb): fused 0.299 -> 0.350 deg on seed 11, 0.193 -> 0.283 on seed 10.
    max_zoom: float = 0.3
    # Below max_zoom a zooming baseline's normal has its covariance widened by 1 + (zoom / this)^2
    # (x1.4 at 10 %, x4.7 at 29 %). Its least-squares covariance took no account of what makes a
    # zooming pair's normal err beyond it: on 42 simulated flights (session 19) 11 of 462 climb and
    # descent normals erred by more than 3 sigma (Rayleigh: 1 %), all in drag_wind climbs at 10-25 m
    # (chi^2 median 1.45 in climbs, 0.43 in the survey), and a few of them carried a hover off by
    # 0.5 deg (drag_wind 15). Widened: none beyond chi^2 13.8, climb median 1.19; fused summed over
    # the 42 8.629 -> 8.423 deg, smoothed 7.107 -> 6.849, drag_wind 15 0.301 -> 0.160 (drag_wind 1,
    # 10, 11 +0.02-0.05). The hard gate at 20 % instead: drag_wind summed 3.734 -> 3.783.
    zoom_sigma_scale: float = 0.15
    # The least-squares covariance ignores the correlation of neighbouring tracks' errors; this
    # factor (measured as the median NEES of the simulated flights' measurements) makes it honest.
    cov_scale: float = 2.0


@dataclass(frozen=True)
class KeyframeMeasurement:
    R_c0c1: np.ndarray  # camera now relative to the camera at the keyframe
    cov_rot: np.ndarray  # 3x3 covariance of R_c0c1's rotation vector (right perturbation) [rad^2]
    normal_c1: np.ndarray  # unit normal towards the plane, current camera frame
    cov_c1: np.ndarray  # 3x3 covariance of normal_c1 [rad^2] (rank 2: tangent plane)
    parallax: float  # |u| = baseline / distance to the plane
    common: int
    inliers: int
    residual_px: float
    rot_ok: bool
    rot_reason: str
    ok: bool  # the normal
    reason: str


def _tangent_basis(n: np.ndarray) -> np.ndarray:
    """Two unit vectors (3, 2) orthogonal to ``n`` and to each other."""
    # The cross products written out: np.cross costs ~60 us a call, a third of the keyframe fit's glue.
    if abs(n[0]) < 0.9:  # n x (1, 0, 0)
        e1 = np.array([0.0, n[2], -n[1]])
    else:  # n x (0, 1, 0)
        e1 = np.array([-n[2], 0.0, n[0]])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([n[1] * e1[2] - n[2] * e1[1], n[2] * e1[0] - n[0] * e1[2], n[0] * e1[1] - n[1] * e1[0]])
    return np.column_stack([e1, e2])


def refine_normal(R10: np.ndarray, u: np.ndarray, n: np.ndarray, X0: np.ndarray, x1: np.ndarray,
                  iterations: int = 3, with_normal: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Gauss-Newton over (rotation, u, normal in its tangent plane) on homogeneous ``X0`` -> ``x1``
    (the normal held where ``with_normal`` is false: without parallax it is not observable). Returns
    R10, u, n0, the 3x3 covariances of the rotation (left perturbation of R10) and of n0, and the
    residual rms (normalised units)."""
    R10, u, n = R10.copy(), u.copy(), n / np.linalg.norm(n)
    k = 8 if with_normal else 6
    X0, x1 = np.ascontiguousarray(X0, dtype=np.float64), np.ascontiguousarray(x1, dtype=np.float64)
    for _ in range(iterations):
        B = _tangent_basis(n)
        # The normal equations of the analytic Jacobian, accumulated in numba (J never formed; at p = 0
        # the normal's derivative is B): forming J in numpy was two thirds of a keyframe fit's 2 ms.
        JTJ, JTr, _ = plane_normal_equations(R10, u, n, B, X0, x1, k)
        step = np.linalg.lstsq(JTJ + 1e-12 * np.trace(JTJ) / k * np.eye(k), -JTr, rcond=None)[0]
        R10 = _exp(step[:3]) @ R10
        u = u + step[3:6]
        if with_normal:
            n = n + B @ step[6:8]
            n /= np.linalg.norm(n)
        if np.linalg.norm(step) < 1e-10:
            break
    B = _tangent_basis(n)
    JTJ, _, rss = plane_normal_equations(R10, u, n, B, X0, x1, k)
    s2 = rss / max(2 * X0.shape[0] - k, 1)
    cov = np.linalg.pinv(JTJ) * s2
    cov_n = B @ cov[6:8, 6:8] @ B.T if with_normal else np.full((3, 3), np.nan)
    return R10, u, n, cov[0:3, 0:3], cov_n, float(np.sqrt(s2))


def keyframe_measurement(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, dist: np.ndarray,
                         R_c0c1_prior: np.ndarray, normal_prior_c1: np.ndarray | None,
                         config: KeyframeConfig = KeyframeConfig()) -> KeyframeMeasurement:
    """Rotation and ground normal from the keyframe's tracks ``pts0`` -> ``pts1`` (now), pixels;
    ``R_c0c1_prior`` from the gyro picks the homography's solution; ``normal_prior_c1`` (the vertical
    predicted by gyro and gravity, pointing down) checks that the ground is level."""
    n_pts = pts0.shape[0]
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)

    def flagged(why: str, parallax=float("nan"), inliers=0, rms=float("nan")) -> KeyframeMeasurement:
        return KeyframeMeasurement(np.eye(3), np.full((3, 3), np.inf), nan3, nan33, parallax, n_pts, inliers, rms,
                                   False, why, False, why)

    if n_pts < config.min_common:
        return flagged(f"too few common tracks ({n_pts})")
    f = 0.5 * (K[0, 0] + K[1, 1])
    x0 = cv2.undistortPoints(pts0.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    x1 = cv2.undistortPoints(pts1.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    H, mask = cv2.findHomography(x0, x1, cv2.RANSAC, 1.0 / f, maxIters=100, confidence=0.995)
    if H is None:
        return flagged("no homography")
    inl = mask.ravel().astype(bool)
    if inl.sum() < config.min_common or inl.mean() < config.min_inlier_ratio:
        return flagged(f"not one plane (inlier ratio {inl.mean():.2f})", inliers=int(inl.sum()))
    count, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    prior10 = R_c0c1_prior.T
    n_prior0 = None if normal_prior_c1 is None else prior10.T @ normal_prior_c1

    # Each solution's angle from the gyro's rotation, plus its normal's from the prior's where it has
    # one; the first of equal scores wins.
    Rs, ns = np.asarray(Rs), np.asarray(ns).reshape(count, 3)
    ref = n_prior0 if n_prior0 is not None else np.array([0.0, 0.0, 1.0])  # a downward camera
    score = rotation_angles(Rs, prior10)
    score = score + np.where(np.linalg.norm(ns, axis=1) > 0.5, np.arccos(np.clip(np.abs(ns @ ref), -1.0, 1.0)), 0.0)
    best = int(np.argmin(score))
    U, _, Vt = np.linalg.svd(Rs[best])  # nearly degenerate (no parallax) decompositions are not quite orthonormal
    R10, u, n0 = U @ Vt, ts[best].ravel(), ns[best].copy()
    # Without parallax (a pure rotation decomposes with t = 0 and no normal) only the rotation is
    # measured, with the normal held at the prior's (or the optical axis).
    with_normal = bool(np.linalg.norm(n0) > 0.5 and np.linalg.norm(u) >= 0.5 * config.min_parallax)
    if not with_normal:
        n0 = n_prior0 if n_prior0 is not None else np.array([0.0, 0.0, 1.0])
        u = translation_for_normal(H, R10, n0)
    elif n0[2] < 0:  # the plane is in front of the camera: its normal (towards it) has z > 0
        u, n0 = -u, -n0
    X0 = np.column_stack([x0[inl], np.ones(int(inl.sum()))])
    try:
        R10, u, n0, cov_r, cov0, rms = refine_normal(R10, u, n0, X0, x1[inl], with_normal=with_normal)
    except np.linalg.LinAlgError:
        return flagged("degenerate fit", inliers=int(inl.sum()))
    parallax = float(np.linalg.norm(u))
    rms_px = rms * f
    # The rotation: R_c0c1 = R10^T, whose right perturbation is -R10^T dtheta (as pipeline.vision.rotation).
    cov_rot = config.cov_scale * (R10.T @ cov_r @ R10)
    rot_sigma = float(np.degrees(np.sqrt(max(np.max(np.diag(cov_rot)), 0.0))))
    rot_why = ""
    if rms_px > config.max_residual_px:
        rot_why = f"not one plane (residual {rms_px:.2f} px)"
    elif not np.isfinite(rot_sigma) or rot_sigma > config.max_rot_sigma_deg:
        rot_why = f"poorly conditioned (sigma {rot_sigma:.3f} deg)"
    n1 = R10 @ n0
    # A baseline that zooms (a climb or a descent) measures the normal from the divergence's
    # asymmetry alone: its covariance is widened by 1 + (zoom / zoom_sigma_scale)^2 (zoom_sigma_scale).
    cov1 = config.cov_scale * (R10 @ cov0 @ R10.T) * (1.0 + (u[2] / config.zoom_sigma_scale) ** 2)
    sigma = float(np.degrees(np.sqrt(max(np.trace(cov1), 0.0) / 2.0))) if with_normal else float("nan")
    why = ""
    if not with_normal or parallax < config.min_parallax:
        why = f"too little parallax ({parallax:.3f})"
    elif abs(u[2]) > config.max_zoom:
        why = f"zooming {100 * abs(u[2]):.0f} % over the baseline (climb or descent near the ground)"
    elif rms_px > config.max_residual_px:
        why = f"not one plane (residual {rms_px:.2f} px)"
    elif not np.isfinite(sigma) or sigma > config.max_sigma_deg:
        why = f"poorly conditioned (sigma {sigma:.2f} deg)"
    elif normal_prior_c1 is not None:
        off = float(np.degrees(np.arccos(np.clip(n1 @ normal_prior_c1, -1.0, 1.0))))
        if off > config.level_gate_deg:
            why = f"ground not level ({off:.1f} deg from the vertical)"
    if why:
        n1, cov1 = nan3, nan33
    return KeyframeMeasurement(R10.T, cov_rot, n1, cov1, parallax, n_pts, int(inl.sum()), rms_px,
                               not rot_why, rot_why, not why, why)
