"""Rotation between two views of the ground from tracked points, with its covariance.

A downward camera sees a plane from a short baseline: the essential matrix is degenerate there
(planar scene, little translation). The homography of the ground plane, H ~ R + t n^T / d, is not:
it is estimated with RANSAC on undistorted, normalised points (refined by OpenCV on the inliers),
decomposed with the known intrinsics (``cv2.decomposeHomographyMat``), and of its up to four
solutions the one closest to the gyro's rotation is kept. A Gauss-Newton step on the inliers over
(rotation, t/d, n) refines it and gives the covariance of the rotation from the residuals and the
geometry (J^T J)^-1 s^2. A general, non-planar scene falls back to the essential matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from pipeline.so3 import rotvec_to_matrix as _exp



#: The F distribution's 99 % point for 3-5 extra parameters over a few hundred residuals.
F_TRANSLATION_1PCT = 3.0


@dataclass(frozen=True)
class FlowRotation:
    R_c0c1: np.ndarray  # camera at t1 relative to camera at t0 (p_c0 = R_c0c1 p_c1 + ...)
    cov: np.ndarray  # 3x3 covariance of the rotation vector of R_c0c1 [rad^2], camera frame
    tracks: int
    inliers: int
    residual_px: float
    method: str  # "homography" | "essential" | "none"
    u: np.ndarray | None = None  # t/d of the planar fit (camera frame at t1), for the next pair's prior
    # The ground's normal the fit was given as its prior (camera frame at t0, unit, away from the
    # camera), and how R_c0c1's rotation vector moves per unit change of it (3x3, d r / d n): a
    # later, better vertical re-linearises the pair without refitting it (pipeline.estimation.fuse.normal_corrected_flow).
    # None where the fit had no normal prior or held no normal (no translation, essential matrix).
    normal_prior: np.ndarray | None = None
    normal_sensitivity: np.ndarray | None = None


def _normal_from_angles(a: np.ndarray) -> np.ndarray:
    n = np.array([np.sin(a[0]) * np.cos(a[1]), np.sin(a[0]) * np.sin(a[1]), np.cos(a[0])])
    return n


def rotation_angles(Rs: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Angles [rad] between each rotation of the stack ``Rs`` (k, 3, 3) and ``P``, from the trace
    (trace(R P^T) = sum R * P, all at once): how a homography's solutions are compared with the
    gyro's rotation (here and in pipeline.vision.keyframe)."""
    return np.arccos(np.clip((np.einsum("kij,ij->k", Rs, P) - 1.0) / 2.0, -1.0, 1.0))


def translation_for_normal(H: np.ndarray, R10: np.ndarray, n: np.ndarray) -> np.ndarray:
    """u = t/d of the plane homography ``H`` ~ R10 + u n^T for a given unit normal ``n``: H scaled to
    unit second singular value (d = 1, as cv2.decomposeHomographyMat scales it), its sign that of R10,
    then u = (H - R10) n."""
    Hn = H / np.linalg.svd(H, compute_uv=False)[1]
    if np.trace(Hn @ R10.T) < 0:
        Hn = -Hn
    return (Hn - R10) @ n


def planar_parameters(u: np.ndarray, rotation_only: bool = False) -> int:
    """How many parameters :func:`refine_planar` fits from the start ``u``: rotation only (3, u held at
    zero: a motionless camera has no translation), rotation and u (6: with (almost) no translation the
    plane's normal is unobservable), or rotation, u and the normal's two angles (8)."""
    if rotation_only:
        return 3
    return 8 if np.linalg.norm(u) > 1e-4 else 6


@numba.njit(cache=True)
def _plane_normal_equations(R, uu, nn, dn, X0, x1, k, JTJ, JTr, jacobian):
    """J^T J (lower triangle) and J^T r of the projections of q = R x0 + (nn . x0) uu against x1, for
    k parameters: a left rotation perturbation, uu, and two directions ``dn`` (3, 2) of the normal,
    accumulated point by point without forming J; returns the residuals' sum
    of squares (alone, JTJ and JTr untouched, when not ``jacobian``)."""
    if jacobian:
        JTJ[:, :] = 0.0
        JTr[:] = 0.0
    row = np.empty(8)
    rss = 0.0
    for i in range(X0.shape[0]):
        X = X0[i]
        Rx0 = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2]
        Rx1 = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2]
        Rx2 = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2]
        nx = nn[0] * X[0] + nn[1] * X[1] + nn[2] * X[2]
        q0, q1, q2 = Rx0 + nx * uu[0], Rx1 + nx * uu[1], Rx2 + nx * uu[2]
        w = 1.0 / q2
        d0 = dn[0, 0] * X[0] + dn[1, 0] * X[1] + dn[2, 0] * X[2]
        d1 = dn[0, 1] * X[0] + dn[1, 1] * X[1] + dn[2, 1] * X[2]
        for axis in range(2):
            D0 = w if axis == 0 else 0.0
            D1 = w if axis == 1 else 0.0
            D2 = -(q0 if axis == 0 else q1) * w * w
            res = (q0 if axis == 0 else q1) * w - x1[i, axis]
            rss += res * res
            if not jacobian:
                continue
            # d q = dtheta x (R x0): d proj / d dtheta = (R x0) x D
            row[0] = Rx1 * D2 - Rx2 * D1
            row[1] = Rx2 * D0 - Rx0 * D2
            row[2] = Rx0 * D1 - Rx1 * D0
            if k > 3:
                row[3], row[4], row[5] = D0 * nx, D1 * nx, D2 * nx
            if k == 8:
                Du = D0 * uu[0] + D1 * uu[1] + D2 * uu[2]
                row[6], row[7] = Du * d0, Du * d1
            for a in range(k):
                JTr[a] += row[a] * res
                for b in range(a + 1):
                    JTJ[a, b] += row[a] * row[b]
    return rss


@numba.njit(cache=True)
def _normal_and_tangents(a0: float, a1: float) -> tuple[np.ndarray, np.ndarray]:
    """The unit normal at polar angles (a0, a1) and its derivatives along them (3, 2)."""
    nn = np.array([np.sin(a0) * np.cos(a1), np.sin(a0) * np.sin(a1), np.cos(a0)])
    dn = np.array([[np.cos(a0) * np.cos(a1), -np.sin(a0) * np.sin(a1)],
                   [np.cos(a0) * np.sin(a1), np.sin(a0) * np.cos(a1)],
                   [-np.sin(a0), 0.0]])
    return nn, dn


@numba.njit(cache=True)
def _planar_normal_equations(p, R10, u, ang, X0, x1, k, u_prior, u_w, n_prior, n_w, JTJ, JTr, jacobian=True):
    """J^T J and J^T r of refine_planar's residual at p (k parameters: rotation perturbed on the
    left, u, the normal's angles), accumulated point by point without forming J; returns the pixel
    residuals' sum of squares (alone, JTJ and JTr untouched, when not ``jacobian``). u_w / n_w: the
    priors' weights (0: no prior)."""
    R = np.empty((3, 3))
    E = _exp(p[0:3])
    for r in range(3):
        for c in range(3):
            R[r, c] = E[r, 0] * R10[0, c] + E[r, 1] * R10[1, c] + E[r, 2] * R10[2, c]
    nn, dn = _normal_and_tangents(ang[0] + (p[6] if k == 8 else 0.0), ang[1] + (p[7] if k == 8 else 0.0))
    uu = np.array([u[0] + p[3], u[1] + p[4], u[2] + p[5]])
    rss = _plane_normal_equations(R, uu, nn, dn, X0, x1, k, JTJ, JTr, jacobian)
    if not jacobian:
        return rss
    if u_w > 0.0 and k > 3:
        for j in range(3):
            res = (uu[j] - u_prior[j]) * u_w
            JTr[3 + j] += u_w * res
            JTJ[3 + j, 3 + j] += u_w * u_w
    if n_w > 0.0 and k == 8:
        for j in range(3):
            res = (nn[j] - n_prior[j]) * n_w
            for a in range(2):
                JTr[6 + a] += dn[j, a] * n_w * res
                for b in range(a + 1):
                    JTJ[6 + a, 6 + b] += dn[j, a] * dn[j, b] * n_w * n_w
    for a in range(k):
        for b in range(a):
            JTJ[b, a] = JTJ[a, b]
    return rss


@numba.njit(cache=True)
def plane_normal_equations(R, uu, nn, dn, X0, x1, k):
    """(J^T J (k, k), J^T r (k,), r . r) of the plane's projections at R, uu, nn, the normal
    perturbed along the columns of ``dn`` (the keyframe fit's tangent plane)."""
    JTJ = np.zeros((k, k))
    JTr = np.zeros(k)
    rss = _plane_normal_equations(R, uu, nn, dn, X0, x1, k, JTJ, JTr, True)
    for a in range(k):
        for b in range(a):
            JTJ[b, a] = JTJ[a, b]
    return JTJ, JTr, rss


@numba.njit(cache=True)
def _planar_gauss_newton(R10, u, ang, X0, x1, k, iterations, u_prior, u_w, n_prior, n_w):
    """refine_planar's iterations: (p (8,), J^T J at the last linearisation (k, k), the pixel
    residuals' sum of squares at the final p)."""
    p = np.zeros(8)
    JTJ = np.zeros((k, k))
    JTr = np.zeros(k)
    A = np.empty((k, k))
    for _ in range(iterations):
        _planar_normal_equations(p, R10, u, ang, X0, x1, k, u_prior, u_w, n_prior, n_w, JTJ, JTr)
        tr = 0.0
        for a in range(k):
            tr += JTJ[a, a]
        A[:, :] = JTJ
        for a in range(k):
            A[a, a] += 1e-12 * tr / k
        step = np.linalg.lstsq(A, -JTr, -1.0)[0]
        for a in range(k):
            p[a] += step[a]
        if np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) < 1e-10:
            break
    rss = _planar_normal_equations(p, R10, u, ang, X0, x1, k, u_prior, u_w, n_prior, n_w, A, JTr, False)
    return p, JTJ, rss


def refine_planar(R10: np.ndarray, u: np.ndarray, n: np.ndarray, x0: np.ndarray, x1: np.ndarray,
                  iterations: int = 4, u_prior: tuple[np.ndarray, float] | None = None,
                  pixel_sigma: float = 1e-4, n_prior: tuple[np.ndarray, float] | None = None,
                  rotation_only: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """Gauss-Newton on (dtheta, u = t/d, normal angles); returns R10, u, n, rotation covariance, rms,
    and R_c0c1's sensitivity to the normal prior (3x3, d r / d n_prior; zeros without one).

    The residuals are the projections of q = exp(dtheta) R10 x0 + (n . x0) (u + du) against x1, with
    an analytic Jacobian (the rotation perturbed on the left, as the update applies it; see
    _plane_normal_equations). With (almost) no translation the plane's normal is unobservable: then only
    (dtheta, u) are refined. ``u_prior`` (u, sigma): smooth motion, t/d changes little between
    consecutive frame pairs; as extra residuals scaled to the pixel noise it separates rotation from
    translation, which a single planar view confuses (a small tilt and a small shift move the image
    alike). ``n_prior`` (n, sigma): the ground's normal in the camera frame; with a short baseline
    the homography barely determines it, and every degree of error in it leaks into the rotation.
    The iterations run in numba (_planar_gauss_newton): in numpy their small-array calls were a
    seventh of the flow's time. Four of them, not one: a single step from a start that itself depends
    on the normal prior (u for that normal) left the rotation depending on where it started, at
    0.2 px of noise five times what the prior's linear sensitivity says, so the sensitivity could not
    re-linearise the pair; after four it does to 1 %, and the flow process is as fast (11-13 s
    against 11-13 s on a 150-s flight)."""
    k = planar_parameters(u, rotation_only)
    up, uw = (_ZERO3, 0.0) if u_prior is None else (np.asarray(u_prior[0], float), pixel_sigma / u_prior[1])
    npr, nw = (_ZERO3, 0.0) if n_prior is None else (np.asarray(n_prior[0], float), pixel_sigma / n_prior[1])
    R_new, u_new, n_new, cov_rot, s2, sens = _planar_fit(np.ascontiguousarray(R10, float), np.asarray(u, float),
                                                         np.asarray(n, float), np.ascontiguousarray(x0, float),
                                                         np.ascontiguousarray(x1, float), k, iterations, up, uw, npr, nw)
    return R_new, u_new, n_new, cov_rot, float(np.sqrt(s2)), sens


_ZERO3 = np.zeros(3)


@numba.njit(cache=True)
def _planar_fit(R10, u, n, X0, x1, k, iterations, u_prior, u_w, n_prior, n_w):
    """refine_planar's work in numba (its glue in numpy, the normal's angles, the pseudo-inverse and
    the covariance's rotation, was 0.13 of its 0.2 ms): (R10, u, n, the rotation's covariance, s^2,
    the rotation's sensitivity to the normal prior)."""
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    nz, ny, nx_ = (n[2] / norm, n[1] / norm, n[0] / norm) if norm > 0 else (1.0, 0.0, 0.0)
    ang = np.array([np.arccos(min(max(nz, -1.0), 1.0)), np.arctan2(ny, nx_)])
    p, JTJ, rss = _planar_gauss_newton(R10, u, ang, X0, x1, k, iterations, u_prior, u_w, n_prior, n_w)
    s2 = rss / max(2 * X0.shape[0] - k, 1)
    Ainv = np.linalg.pinv(JTJ)
    cov_full = Ainv * s2
    R_new = _exp(p[:3]) @ R10
    # The solution's sensitivity to the normal prior: the prior's residual (n - n_prior) n_w enters
    # J^T r as -dn^T n_w^2 n_prior, so d p / d n_prior = A^-1 [0; dn^T n_w^2] (linear least squares,
    # at the last linearisation). Its rotation rows move R10 on the left; R_c0c1 = R10^T then moves
    # by minus that on its right, which for a pair's small rotation is minus its rotation vector.
    a0, a1 = (ang[0] + p[6], ang[1] + p[7]) if k == 8 else (ang[0], ang[1])
    n_new, dn = _normal_and_tangents(a0, a1)
    sens = np.zeros((3, 3))
    if k == 8 and n_w > 0.0:
        sens = -(R_new.T @ np.ascontiguousarray(Ainv[0:3, 6:8]) @ np.ascontiguousarray(dn.T)) * (n_w * n_w)
    # The perturbation is on the left of R10 (R10 = R_c1c0); the caller wants the covariance of
    # R_c0c1 = R10^T, whose right perturbation is -R10^T dtheta: same covariance rotated by R10^T.
    cov_rot = R_new.T @ np.ascontiguousarray(cov_full[:3, :3]) @ R_new
    return R_new, u + p[3:6], n_new, cov_rot, s2, sens


def _parallax_px(x0: np.ndarray, x1: np.ndarray, prior10: np.ndarray, f: float) -> float:
    """The flow left after removing the prior's rotation [px, median]. Without it the essential matrix
    is degenerate (and costly), so it is only tried for many tracks with parallax that no plane explains."""
    X0all = np.column_stack([x0, np.ones(x0.shape[0])]) @ prior10.T
    return float(np.median(np.linalg.norm(X0all[:, :2] / X0all[:, 2:3] - x1, axis=1))) * f


def rotation_from_flow(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, dist: np.ndarray,
                       R_c0c1_prior: np.ndarray | None, ransac_px: float = 1.0, min_points: int = 12,
                       u_prev: np.ndarray | None = None, normal_prior: np.ndarray | None = None,
                       normal_sigma_rad: float = np.radians(3.0), try_essential: bool = True,
                       motionless: bool = False, test_translation: bool = True) -> FlowRotation:
    """R_c0c1 from pixel tracks ``pts0`` -> ``pts1`` (n, 2), camera model K / dist, gyro prior.

    ``motionless`` (the IMU says the vehicle is still over the pair): the translation is zero, so only
    the rotation is fitted. A free translation would otherwise trade with the rotation (a small tilt
    and a small shift move the image alike), which multiplies the tracking noise by ~10 in the
    rotation (0.024 against 0.002 deg median at rest over a lawn)."""
    n = pts0.shape[0]
    none = FlowRotation(np.eye(3), np.full((3, 3), np.inf), n, 0, float("nan"), "none")
    if n < min_points:
        return none
    f = 0.5 * (K[0, 0] + K[1, 1])
    x0 = cv2.undistortPoints(pts0.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    x1 = cv2.undistortPoints(pts1.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    # Forward-backward-checked tracks are nearly all inliers: with 90 % of them, 50 RANSAC draws of
    # four fail to find a clean sample with probability 1e-17.
    H, mask = cv2.findHomography(x0, x1, cv2.RANSAC, ransac_px / f, maxIters=50, confidence=0.99)
    if H is None or not np.all(np.isfinite(H)):
        return none
    inl = mask.ravel().astype(bool)
    unusable = FlowRotation(np.eye(3), np.full((3, 3), np.inf), n, int(inl.sum()), float("nan"), "none")
    if inl.sum() < min_points:
        return unusable
    count, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    # A degenerate homography (tracks nearly on one line) can decompose into non-finite solutions:
    # the pair is then unusable, not an error (seen once in 12 000 pairs of a 10-min flight).
    Rs, ts, ns = np.asarray(Rs), np.asarray(ts).reshape(count, 3), np.asarray(ns).reshape(count, 3)
    finite = np.isfinite(Rs).all(axis=(1, 2)) & np.isfinite(ts).all(axis=1) & np.isfinite(ns).all(axis=1)
    if not finite.any():
        return unusable
    prior10 = np.eye(3) if R_c0c1_prior is None else R_c0c1_prior.T
    # Each solution's angle from the prior, plus a little of its normal's angle from the prior's; the
    # first of equal scores wins, as min did.
    score = rotation_angles(Rs, prior10)
    if normal_prior is not None:
        score = score + 0.05 * np.arccos(np.clip(ns @ normal_prior, -1.0, 1.0))
    best = int(np.argmin(np.where(finite, score, np.inf)))
    U, _, Vt = np.linalg.svd(Rs[best])  # nearly pure rotations decompose into not quite orthonormal R
    R10 = U @ Vt
    # decomposeHomographyMat scales H to unit second singular value: H = R + t n^T with d = 1.
    u = ts[best].copy()
    nrm = ns[best].copy()
    if normal_prior is not None and nrm @ normal_prior < 0:
        u, nrm = -u, -nrm
    # decomposeHomographyMat fixes d = 1 with n of unit length, as our (u, n) do; the sign of the
    # solution pair is fixed by the chosen R (n points the same way as the previous pair's).
    X0 = np.column_stack([x0[inl], np.ones(inl.sum())])
    prior = None
    if u_prev is not None and np.all(np.isfinite(u_prev)):
        u_pred = R10 @ u_prev
        prior = (u_pred, max(0.05 * float(np.linalg.norm(u_pred)), 2e-4))
        u = u_pred if np.linalg.norm(u - u_pred) > 0.5 * np.linalg.norm(u_pred) + 1e-3 else u
    npr = None
    if normal_prior is not None:
        npr = (normal_prior, normal_sigma_rad)
        # Re-express t/d for the prior's normal (H = R + u n^T is fixed: u n^T ~ u' n_prior^T).
        nrm = normal_prior.copy()
        u = translation_for_normal(H, R10, nrm)
    if motionless:
        u = np.zeros(3)
    R10_h = R10
    R10, u, nrm, cov, rms, sens = refine_planar(R10, u, nrm, X0, x1[inl], u_prior=prior, pixel_sigma=0.3 / f,
                                                n_prior=npr, rotation_only=motionless)
    if test_translation and not motionless and inl.sum() > 20 and np.linalg.norm(u) * f < 2.0:
        # Is the translation there at all? A pure rotation explains the tracks of a camera that does
        # not move (a vehicle on the ground with its motors running, which the IMU's still detector
        # misses for the vibration) as well as the full plane fit does, and without the free
        # translation that trades with the rotation. F-test of the rotation-only fit against the full
        # one (5 or 3 more parameters) at 1 %. A translation that moves the image by 2 px or more is
        # significant for any track count and noise this fit sees, and is not tested (the cost); below
        # that it is (a free fit's t/d is that noisy 0.3 m over grass: at 0.5 px the lawn's p99 rose
        # from 0.044-0.047 to 0.046-0.049 deg).
        k_full = planar_parameters(u)
        dof_f = 2 * int(inl.sum()) - k_full
        R10_r, _, _, cov_r, rms_r, _ = refine_planar(R10_h, np.zeros(3), nrm, X0, x1[inl], pixel_sigma=0.3 / f,
                                                     rotation_only=True, iterations=2)
        rss_f, rss_r = rms**2 * dof_f, rms_r**2 * (dof_f + k_full - 3)
        if rss_f > 0 and (rss_r - rss_f) / (k_full - 3) / (rss_f / dof_f) < F_TRANSLATION_1PCT:
            R10, u, cov, rms, sens = R10_r, np.zeros(3), cov_r, rms_r, np.zeros((3, 3))
    method = "homography"
    inlier_ratio = inl.sum() / n
    if try_essential and not motionless and inlier_ratio < 0.3 and n >= 60 and _parallax_px(x0, x1, prior10, f) > 2.0:
        E, emask = cv2.findEssentialMat(x0, x1, np.eye(3), cv2.RANSAC, 0.999, ransac_px / f, maxIters=200)
        if E is not None and E.shape == (3, 3):
            ok, R_e, t_e, pmask = cv2.recoverPose(E, x0, x1, np.eye(3), mask=emask)
            if ok > inl.sum():
                R10, inl, method = R_e, pmask.ravel().astype(bool), "essential"
                cov = np.eye(3) * (1.0 / f) ** 2 / max(ok, 1)
                rms = float("nan")
    planar = method == "homography"
    held = planar and npr is not None and bool(np.any(sens))
    return FlowRotation(R10.T, cov, n, int(inl.sum()), float(rms * f), method, u if planar else None,
                        normal_prior if held else None, sens if held else None)

