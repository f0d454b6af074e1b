"""The camera's vignetting, measured from the tracks' own brightness, and the flat field that removes it.

Lucas-Kanade weighs every pixel of its window by the image gradient there. With vignetting the
gradients fall off towards the image corners, so each window leans towards the image centre, and
under rotation each track follows a point a little inwards of the one it started on: every turn
is under-turned by the same fraction. On the simulated flights (a quarter of the brightness lost
at the corners), flattening the frames with the true vignetting took the fused total RMSE, summed
over nine flights, from 3.79 to 3.37 deg.

A camchain carries no vignetting, so it is measured from the flight: a tracked ground point keeps
its radiance while it crosses the image, so its brightness there is gain(frame) x V(position) x
radiance(track) (photometric calibration from tracks, as in Engel, Usenko, Cremers, "A photometrically
calibrated benchmark for monocular visual odometry", 2016). In logs that is linear, and it is solved
by alternation over the three. The median of many frames instead (the ground averaged out) found a
vignetting of 0.3 on a camera without any: the ground's large-scale brightness does not average
out over one flight. V is radial about the principal point, its r^2 term split across the image
axes for fall-offs that are not round: log V = a x^2 + b y^2 + c r^4, x, y in units of the principal
point's distance to the corner.
"""

from __future__ import annotations

import numpy as np

#: Observations (a track's brightness in one frame) needed before the fit is trusted.
MIN_OBSERVATIONS = 20_000


def _terms(x: np.ndarray, y: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The model's terms (n, 3) = (x^2, y^2, r^4) at pixels ``x``, ``y``."""
    d = np.hypot(K[0, 2], K[1, 2])
    xx = ((x - K[0, 2]) / d) ** 2
    yy = ((y - K[1, 2]) / d) ** 2
    return np.column_stack([xx, yy, (xx + yy) ** 2])


def vignetting_from_tracks(frame: np.ndarray, track: np.ndarray, x: np.ndarray, y: np.ndarray,
                           brightness: np.ndarray, K: np.ndarray, iterations: int = 30) -> np.ndarray:
    """Coefficients (a, b, c) of log V = a x^2 + b y^2 + c r^4 from observations of tracked points:
    the frame index, the track id, the pixel and the (smoothed) brightness there. Zeros when there
    are fewer than :data:`MIN_OBSERVATIONS` of tracks seen at least twice.

    Alternation over log I = g[frame] + l[track] + T(x, y) . coeffs: each step is the exact
    least-squares solution for one group given the others (the problem is linear; 30 steps settle
    it to ~1e-4 on simulated flights)."""
    ok = brightness > 5.0  # black pixels carry no ratio
    frame, track, L = frame[ok], track[ok], np.log(brightness[ok])
    T = _terms(x[ok], y[ok], K)
    _, tinv, tcount = np.unique(track, return_inverse=True, return_counts=True)
    seen = tcount[tinv] >= 2
    if seen.sum() < MIN_OBSERVATIONS:
        return np.zeros(3)
    frame, tinv, L, T = frame[seen], np.unique(tinv[seen], return_inverse=True)[1], L[seen], T[seen]
    _, finv = np.unique(frame, return_inverse=True)
    nt, nf = np.bincount(tinv), np.bincount(finv)
    # The terms within each track (their track means removed: the track's radiance absorbs them) do not
    # change over the steps: their least-squares solver (the pseudo-inverse, 3 x n) is computed once.
    Tc = T - np.column_stack([np.bincount(tinv, T[:, j]) / nt for j in range(3)])[tinv]
    solve = np.linalg.pinv(Tc)
    coeffs, g = np.zeros(3), np.zeros(nf.size)
    for _ in range(iterations):
        l = np.bincount(tinv, L - T @ coeffs - g[finv]) / nt
        g = np.bincount(finv, L - T @ coeffs - l[tinv]) / nf
        r = L - g[finv]
        coeffs = solve @ (r - (np.bincount(tinv, r) / nt)[tinv])
    return coeffs


def flat_field(shape: tuple[int, int], K: np.ndarray, coeffs: np.ndarray) -> np.ndarray | None:
    """The gain map 1 / V (float32, 1 at the principal point) for frames of ``shape``; None when
    there is nothing to correct."""
    if not np.any(coeffs):
        return None
    h, w = shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    logV = (_terms(u.ravel(), v.ravel(), K) @ np.asarray(coeffs, dtype=np.float64)).reshape(h, w)
    return np.exp(-np.clip(logV, -1.5, 1.5)).astype(np.float32)
