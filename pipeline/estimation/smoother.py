"""Forward-backward smoothing of the attitude filter: the past and the future of the flight both
correct each instant.

Two-filter form (Fraser & Potter, "The optimum linear smoother as a combination of two optimum
linear filters", IEEE TAC 14(4), 1969): the same error-state filter is run once forward and once
backward in time, and at every sample the two estimates are combined by their covariances,

    d   = [log(R_f^T R_b), b_b - b_f]            (the backward estimate in the forward's error state)
    P_b += inf * u u^T, u = world up in body axes  (the backward pass has no heading of its own)
    K   = P_f (P_f + P_b)^-1
    x_s = x_f (+) K d,       P_s = (I - K) P_f.

For a linear Gaussian model this equals the Rauch-Tung-Striebel smoother. It is used here instead of
an RTS pass because the flow measurements are relative rotations between two frame times (stochastic
cloning): the RTS recursion over the filter's marginals would ignore the clone's correlation, while a
backward filter simply clones the reversed pairs itself. It also needs nothing stored beyond the
filters' outputs.

Time reversal: with s = -t the attitude obeys dR/ds = -R [w]x, so the backward filter is fed
w' = -w_measured, and its bias state is b' = -b; the specific force is unchanged. A flow pair
(t0, t1, R01) becomes (-t1, -t0, R01^T), whose noise, right-multiplied at the new end frame,
is -R01 n: covariance R01 C R01^T.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, _exp, _log, run_filter


UNKNOWN_HEADING_VAR = 1e4  # [rad^2]: no heading information (1e8 times a 1-deg variance)


def reverse_flow(flow: dict | None) -> dict | None:
    """The flow pairs as the backward filter sees them (time reversed, rotations inverted)."""
    if flow is None:
        return None
    R01 = Rotation.from_rotvec(np.array(flow["rotvec"], dtype=float).reshape(-1, 3)).as_matrix()  # a copy: scipy refuses read-only views
    cov = np.einsum("nij,njk,nlk->nil", R01, np.asarray(flow["cov"], dtype=float), R01)
    out = {"t0_ns": -np.asarray(flow["t1_ns"], dtype=np.int64), "t1_ns": -np.asarray(flow["t0_ns"], dtype=np.int64),
           "rotvec": -np.asarray(flow["rotvec"], dtype=float), "cov": cov, "ok": np.asarray(flow["ok"], dtype=bool)}
    if "up_t_ns" in flow:  # tilt measurements are of an instant: only their times reverse
        out |= {"up_t_ns": -np.asarray(flow["up_t_ns"], dtype=np.int64)[::-1], "up": np.asarray(flow["up"])[::-1],
                "up_cov": np.asarray(flow["up_cov"])[::-1]}
    return out


def _negated_bias(P: np.ndarray) -> np.ndarray:
    """The (..., 6, 6) covariance of (dtheta, -db) given that of (dtheta, db): cross blocks negated."""
    Q = P.copy()
    Q[..., 0:3, 3:6] *= -1.0
    Q[..., 3:6, 0:3] *= -1.0
    return Q


def run_backward(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R_end: np.ndarray, b_end: np.ndarray,
                 P_end: np.ndarray, noise: GyroNoise, config: FilterConfig, flow: dict | None = None,
                 still: np.ndarray | None = None) -> FilterOutput:
    """The filter run from the last sample to the first; the output is in forward time order and in the
    forward's conventions (bias b, not -b). ``R_end, b_end, P_end`` are its prior at the last sample."""
    res = run_filter(-t_ns[::-1], -gyro[::-1], accel[::-1], R_end, -b_end, _negated_bias(P_end), noise, config,
                     reverse_flow(flow), None if still is None else still[::-1])
    return FilterOutput(res.R[::-1].copy(), -res.bias[::-1], _negated_bias(res.P[::-1]), res.flow_used,
                        res.flow_rejected, res.accel_used, res.zero_rate_used, res.accel_noise_scale,
                        res.flow_noise_scale, camera_tilt_used=res.camera_tilt_used,
                        camera_tilt_rejected=res.camera_tilt_rejected,
                        updates=None if res.updates is None else res.updates[::-1].copy())


@numba.njit(cache=True)
def _relative_rotvecs(Ra, Rb):
    """log(Ra^T Rb) for each sample (n, 3): scipy's Rotation costs ~1 us a sample for this."""
    out = np.empty((Ra.shape[0], 3))
    for k in range(Ra.shape[0]):
        out[k] = _log(Ra[k].T @ Rb[k])
    return out


@numba.njit(cache=True)
def _times_exp(R, v):
    """R exp([v]x) for each sample."""
    out = np.empty_like(R)
    for k in range(R.shape[0]):
        out[k] = R[k] @ _exp(v[k])
    return out


def combine_two_filters(fwd: FilterOutput, bwd: FilterOutput, tilt_floor_rad: float = 0.0,
                        keep_forward_heading: bool = True) -> FilterOutput:
    """The covariance-weighted combination of a forward and a backward estimate at every sample.
    ``tilt_floor_rad``: the filters' floor on the tilt sigma (FilterConfig.accel_tilt_floor_rad), an
    error common to both passes that their combination cannot average away: kept in the result."""
    d = np.concatenate([_relative_rotvecs(np.ascontiguousarray(fwd.R), np.ascontiguousarray(bwd.R)),
                        bwd.bias - fwd.bias], axis=1)
    # The backward pass's heading is the forward's end heading carried back by the gyro and the flow:
    # no heading information of its own. Its variance about world up (u = R_b^T e_z in its body axes)
    # is made effectively infinite, so that the combination takes roll, pitch and bias from both
    # passes and heading from the forward (corrected only through its correlation with the bias).
    u = bwd.R[:, 2, :]  # third row of R_b = R_b^T e_z
    Pb = bwd.P.copy()
    Pb[:, 0:3, 0:3] += UNKNOWN_HEADING_VAR * np.einsum("ni,nj->nij", u, u)
    S = fwd.P + Pb
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    # K = P_f S^-1, computed as (S^-1 P_f)^T since both are symmetric.
    K = np.swapaxes(np.linalg.solve(S, fwd.P), 1, 2)
    if keep_forward_heading:
        # The optimal gain still moves the heading through its forward correlation with the bias;
        # that correlation is a linearisation of many seconds of turns and it moved the heading the
        # wrong way (smoothed heading errors 1.5-2x the forward's on the simulated kinds). The heading
        # row is taken out of the gain (K' = M K, M removing the rotation about world up) and the
        # covariance follows the gain actually used (Joseph form, valid for any gain).
        M = np.tile(np.eye(6), (u.shape[0], 1, 1))
        M[:, 0:3, 0:3] -= np.einsum("ni,nj->nij", u, u)
        K = M @ K
        I_K = np.eye(6)[None] - K
        P = I_K @ fwd.P @ np.swapaxes(I_K, 1, 2) + K @ Pb @ np.swapaxes(K, 1, 2)
    else:
        P = fwd.P - K @ fwd.P
    dx = np.einsum("nij,nj->ni", K, d)
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    R = _times_exp(np.ascontiguousarray(fwd.R), np.ascontiguousarray(dx[:, 0:3]))
    if tilt_floor_rad > 0:
        Pw = R @ P[:, 0:3, 0:3] @ np.swapaxes(R, 1, 2)
        D = np.zeros_like(Pw)
        for i in range(2):
            D[:, i, i] = np.maximum(tilt_floor_rad**2 - Pw[:, i, i], 0.0)
        P[:, 0:3, 0:3] += np.swapaxes(R, 1, 2) @ D @ R
    return FilterOutput(R, fwd.bias + dx[:, 3:6], P, fwd.flow_used + bwd.flow_used,
                        fwd.flow_rejected + bwd.flow_rejected, fwd.accel_used + bwd.accel_used,
                        fwd.zero_rate_used + bwd.zero_rate_used)
