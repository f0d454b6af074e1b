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

from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, _exp_jr_into, _log_into, _tilt_floor, run_filter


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
                 still: np.ndarray | None = None, accel_bias0: np.ndarray | None = None,
                 accel_bias_cov0: np.ndarray | None = None) -> FilterOutput:
    """The filter run from the last sample to the first; the output is in forward time order and in the
    forward's conventions (bias b, not -b). ``R_end, b_end, P_end`` are its prior at the last sample,
    ``accel_bias0``, ``accel_bias_cov0`` its accelerometer bias's (the same in either direction)."""
    res = run_filter(-t_ns[::-1], -gyro[::-1], accel[::-1], R_end, -b_end, _negated_bias(P_end), noise, config,
                     reverse_flow(flow), None if still is None else still[::-1], accel_bias0, accel_bias_cov0)
    # Per-epoch covariances reverse with their index (sample k keeps its own): no per-sample copy.
    P_at = None if res.P_at is None else (res.P.shape[0] - 1 - res.P_at[::-1]).astype(np.int32)
    return FilterOutput(res.R[::-1].copy(), -res.bias[::-1], _negated_bias(res.P[::-1]), res.flow_used,
                        res.flow_rejected, res.accel_used, res.zero_rate_used, res.accel_noise_scale,
                        res.flow_noise_scale, camera_tilt_used=res.camera_tilt_used,
                        camera_tilt_rejected=res.camera_tilt_rejected,
                        updates=None if res.updates is None else res.updates[::-1].copy(), P_at=P_at,
                        accel_bias=None if res.accel_bias is None else res.accel_bias[::-1], P_last=res.P_last)


@numba.njit(cache=True)
def _solve6(S, B, X, A):
    """X = S^-1 B for a 6x6 S (Gaussian elimination with partial pivoting, on copies): the batched
    numpy solve and the einsums around it cost ~5 us a sample, this loop a fraction of one."""
    for i in range(6):
        for j in range(6):
            A[i, j] = S[i, j]
            X[i, j] = B[i, j]
    for c in range(6):
        p = c
        for r in range(c + 1, 6):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(6):
                A[c, j], A[p, j] = A[p, j], A[c, j]
                X[c, j], X[p, j] = X[p, j], X[c, j]
        inv = 1.0 / A[c, c]
        for r in range(6):
            if r != c and A[r, c] != 0.0:
                f = A[r, c] * inv
                for j in range(6):
                    A[r, j] -= f * A[c, j]
                    X[r, j] -= f * X[c, j]
    for r in range(6):
        inv = 1.0 / A[r, r]
        for j in range(6):
            X[r, j] *= inv


@numba.njit(cache=True)
def _mm6(A, B, out, transpose_b):
    """out = A @ B (or A @ B^T) for 6x6 arrays, without a BLAS call or an allocation."""
    for i in range(6):
        for j in range(6):
            v = 0.0
            if transpose_b:
                for m in range(6):
                    v += A[i, m] * B[j, m]
            else:
                for m in range(6):
                    v += A[i, m] * B[m, j]
            out[i, j] = v


@numba.njit(cache=True)
def _combine(Rf, bf, Pf, f_at, Rb, bb, Pb_in, b_at, tilt_floor2, keep_heading, unknown_heading_var):
    """``Pf[f_at[k]]``, ``Pb_in[b_at[k]]``: the passes' covariances at sample k (one per epoch).

    Both covariances change only at their epochs, so over a run of samples where neither changes
    (a segment) S0 = P_f + P_b is one matrix: inverted once, at the segment's first sample. The
    heading inflation V u u^T (u: world up in the backward body axes) follows the body at every
    sample and is a rank-one term, so S^-1 = S0^-1 - c g g^T with g = S0^-1 U, U = (u, 0),
    c = V / (1 + V U^T g) (Sherman-Morrison), and the gain K = P_f S^-1 costs O(36) a sample
    instead of a 6x6 solve. The combined covariance is kept per segment (taken at its first
    sample, P_at indexing it), as the passes keep theirs per epoch."""
    n = Rf.shape[0]
    R = np.empty_like(Rf)
    bias = np.empty_like(bf)
    P = np.empty((n, 6, 6))
    P_at = np.empty(n, np.int32)
    dx = np.empty(6)
    dR = np.empty((3, 3))
    Jr = np.empty((3, 3))
    d = np.empty(6)
    Pb = np.empty((6, 6))
    S = np.empty((6, 6))
    Si = np.empty((6, 6))
    X0 = np.empty((6, 6))
    K = np.empty((6, 6))
    IK = np.empty((6, 6))
    T = np.empty((6, 6))
    Pk = np.empty((6, 6))
    T2 = np.empty((6, 6))
    Pfk = np.empty((6, 6))
    EYE = np.eye(6)
    A3 = np.empty((3, 3))
    B3 = np.empty((3, 3))
    r = np.empty(3)
    u = np.empty(3)
    gv = np.empty(6)
    cv = np.empty(6)
    SA = np.empty((6, 6))  # _solve6's scratch
    n_seg = -1
    last_f = -1
    last_b = -1
    # No array is reassigned or sliced inside the loop: numba reference-counts each at every iteration.
    for k in range(n):
        fk = f_at[k]
        bk = b_at[k]
        new_segment = fk != last_f or bk != last_b
        for i in range(3):  # B3 = Rf^T Rb
            for j in range(3):
                B3[i, j] = Rf[k, 0, i] * Rb[k, 0, j] + Rf[k, 1, i] * Rb[k, 1, j] + Rf[k, 2, i] * Rb[k, 2, j]
        _log_into(B3, r)
        for i in range(3):
            d[i] = r[i]
            d[3 + i] = bb[k, i] - bf[k, i]
            u[i] = Rb[k, 2, i]  # world up in the backward body axes (third row of R_b)
        if new_segment:
            last_f = fk
            last_b = bk
            for i in range(6):
                for j in range(6):
                    Pfk[i, j] = Pf[fk, i, j]
                    Pb[i, j] = Pb_in[bk, i, j]
            for i in range(6):
                for j in range(6):
                    S[i, j] = 0.5 * (Pfk[i, j] + Pb[i, j] + Pfk[j, i] + Pb[j, i])
            _solve6(S, EYE, Si, SA)  # S0^-1
            _mm6(Si, Pfk, X0, False)  # S0^-1 P_f
        # g = S0^-1 U, alpha = U^T g, c = U^T S0^-1 P_f: the rank-one correction of X = S^-1 P_f.
        alpha = 0.0
        for i in range(6):
            gv[i] = Si[i, 0] * u[0] + Si[i, 1] * u[1] + Si[i, 2] * u[2]
            cv[i] = u[0] * X0[0, i] + u[1] * X0[1, i] + u[2] * X0[2, i]
        for i in range(3):
            alpha += u[i] * gv[i]
        coef = unknown_heading_var / (1.0 + unknown_heading_var * alpha)
        for i in range(6):
            for j in range(6):
                K[i, j] = X0[j, i] - coef * gv[j] * cv[i]  # K = P_f S^-1 = X^T (both symmetric)
        if keep_heading:
            # K' = M K with M removing the rotation about world up from the attitude rows.
            for j in range(6):
                proj = u[0] * K[0, j] + u[1] * K[1, j] + u[2] * K[2, j]
                for i in range(3):
                    K[i, j] -= u[i] * proj
        for i in range(6):
            s = 0.0
            for j in range(6):
                s += K[i, j] * d[j]
            dx[i] = s
        for i in range(3):
            r[i] = dx[i]
        _exp_jr_into(r, dR, Jr)
        for i in range(3):
            for j in range(3):
                A3[i, j] = Rf[k, i, 0] * dR[0, j] + Rf[k, i, 1] * dR[1, j] + Rf[k, i, 2] * dR[2, j]
                R[k, i, j] = A3[i, j]
        for i in range(3):
            bias[k, i] = bf[k, i] + dx[3 + i]
        if new_segment:
            n_seg += 1
            if keep_heading:
                # Joseph form: P = (I - K) P_f (I - K)^T + K P_b K^T (P_b with the heading inflation).
                for i in range(3):
                    for j in range(3):
                        Pb[i, j] += unknown_heading_var * u[i] * u[j]
                for i in range(6):
                    for j in range(6):
                        IK[i, j] = (1.0 if i == j else 0.0) - K[i, j]
                _mm6(IK, Pfk, T, False)
                _mm6(T, IK, Pk, True)
                _mm6(K, Pb, T, False)
                _mm6(T, K, T2, True)
                for i in range(6):
                    for j in range(6):
                        Pk[i, j] += T2[i, j]
            else:
                _mm6(K, Pfk, T, False)
                for i in range(6):
                    for j in range(6):
                        Pk[i, j] = Pfk[i, j] - T[i, j]
            for i in range(6):
                for j in range(6):
                    T2[i, j] = 0.5 * (Pk[i, j] + Pk[j, i])
            if tilt_floor2 > 0.0:
                _tilt_floor(A3, T2, tilt_floor2)  # the filters' floor, kept in the combination
            for i in range(6):
                for j in range(6):
                    P[n_seg, i, j] = T2[i, j]
        P_at[k] = n_seg
    return R, bias, P[:n_seg + 1], P_at


def combine_two_filters(fwd: FilterOutput, bwd: FilterOutput, tilt_floor_rad: float = 0.0,
                        keep_forward_heading: bool = True) -> FilterOutput:
    """The covariance-weighted combination of a forward and a backward estimate at every sample.
    ``tilt_floor_rad``: the filters' floor on the tilt sigma (FilterConfig.accel_tilt_floor_rad), an
    error common to both passes that their combination cannot average away: kept in the result.

    The backward pass's heading is the forward's end heading carried back by the gyro and the flow:
    no heading information of its own. Its variance about world up (u = R_b^T e_z in its body axes)
    is made effectively infinite, so that the combination takes roll, pitch and bias from both
    passes and heading from the forward (corrected only through its correlation with the bias).
    With ``keep_forward_heading`` the gain's heading row is taken out too: the optimal gain still
    moves the heading through its forward correlation with the bias, a linearisation of many seconds
    of turns that moved it the wrong way (smoothed heading errors 1.5-2x the forward's on the
    simulated kinds); the covariance then follows the gain actually used (Joseph form, valid for any
    gain). One numba loop over the samples (6x6 algebra once a segment, O(36) a sample)."""
    c = np.ascontiguousarray
    def at(out: FilterOutput) -> np.ndarray:
        return np.arange(out.R.shape[0], dtype=np.int32) if out.P_at is None else c(out.P_at, dtype=np.int32)

    R, bias, P, P_at = _combine(c(fwd.R), c(fwd.bias), c(fwd.P), at(fwd), c(bwd.R), c(bwd.bias), c(bwd.P), at(bwd),
                                float(tilt_floor_rad**2), bool(keep_forward_heading), float(UNKNOWN_HEADING_VAR))
    return FilterOutput(R, bias, P, fwd.flow_used + bwd.flow_used,
                        fwd.flow_rejected + bwd.flow_rejected, fwd.accel_used + bwd.accel_used,
                        fwd.zero_rate_used + bwd.zero_rate_used, P_at=P_at)
