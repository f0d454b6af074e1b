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

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, _tilt_floor, exp_coefficients, run_filter
from pipeline.executor import usable_cpus
from pipeline.so3 import scipy_rotation


UNKNOWN_HEADING_VAR = 1e4  # [rad^2]: no heading information (1e8 times a 1-deg variance)
PARALLEL_MIN_SAMPLES = 50_000  # below this a second thread costs more than it saves


@numba.njit(cache=True)
def _conjugated(R, C):
    """R_i C_i R_i^T for (n, 3, 3) stacks: numpy's batched matmul or einsum spend ~12-17 ms on 36 000
    3x3 triples (its per-matrix dispatch), this loop ~1 ms."""
    out = np.empty_like(C)
    T = np.empty((3, 3))
    for n in range(R.shape[0]):
        for i in range(3):
            for j in range(3):
                T[i, j] = R[n, i, 0] * C[n, 0, j] + R[n, i, 1] * C[n, 1, j] + R[n, i, 2] * C[n, 2, j]
        for i in range(3):
            for j in range(3):
                out[n, i, j] = T[i, 0] * R[n, j, 0] + T[i, 1] * R[n, j, 1] + T[i, 2] * R[n, j, 2]
    return out


def reverse_flow(flow: dict | None) -> dict | None:
    """The flow pairs as the backward filter sees them (time reversed, rotations inverted)."""
    if flow is None:
        return None
    R01 = scipy_rotation().from_rotvec(np.array(flow["rotvec"], dtype=float).reshape(-1, 3)).as_matrix()  # a copy: scipy refuses read-only views
    cov = _conjugated(R01, np.ascontiguousarray(flow["cov"], dtype=float))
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


@numba.njit(cache=True)
def _reversed_negated_bias(P):
    """``_negated_bias(P[::-1])`` in one pass over the (n, 6, 6) stack (a copy, a reversal and two
    strided negations in numpy took ~10 ms on 72 000 epochs)."""
    n = P.shape[0]
    out = np.empty_like(P)
    for k in range(n):
        for i in range(6):
            for j in range(6):
                v = P[n - 1 - k, i, j]
                out[k, i, j] = -v if (i < 3) != (j < 3) else v
    return out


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
    # R in forward order as a reversed view (a 26-MB copy on 30 min saved; the combination reads it as is).
    return FilterOutput(res.R[::-1], -res.bias[::-1], _reversed_negated_bias(res.P), res.flow_used,
                        res.flow_rejected, res.accel_used, res.zero_rate_used, res.accel_noise_scale,
                        res.flow_noise_scale, camera_tilt_used=res.camera_tilt_used,
                        camera_tilt_rejected=res.camera_tilt_rejected,
                        updates=None if res.updates is None else res.updates[::-1].copy(), P_at=P_at,
                        accel_bias=None if res.accel_bias is None else res.accel_bias[::-1], P_last=res.P_last,
                        camera_rejected_t_ns=None if res.camera_rejected_t_ns is None else -res.camera_rejected_t_ns[::-1])


def align_heading(R_b: np.ndarray, R_ref: np.ndarray, k: int = -1) -> np.ndarray:
    """R_b (n, 3, 3) turned about world up so that its sample k has the heading of R_ref: Rz R_b, Rz
    the rotation about z closest to R_ref R_b[k]^T. The filter is (up to its per-axis tilt floor)
    the same under such a turn: nothing it measures (body rates, flow pairs, the vertical) knows
    the heading, so a pass begun from another heading is the same pass turned."""
    M = R_ref @ R_b[k].T
    yaw = np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
    return _turned_about_up(R_b, np.cos(yaw), np.sin(yaw))


@numba.njit(cache=True, nogil=True)
def _turned_about_up(R, c, s):
    """Rz R_k for every k, Rz the turn (c = cos, s = sin) about world up: only the first two rows mix.
    R may be a reversed view (the backward pass's output): read in place, written contiguous. numpy's
    (3, 3) x (3, 3n) product needed the stack transposed and copied around it (30-40 ms on 30 min at
    200 Hz, a tenth of the smoother); this pass ~4 ms."""
    n = R.shape[0]
    out = np.empty((n, 3, 3))
    for k in range(n):
        for j in range(3):
            r0, r1 = R[k, 0, j], R[k, 1, j]
            out[k, 0, j] = c * r0 - s * r1
            out[k, 1, j] = s * r0 + c * r1
            out[k, 2, j] = R[k, 2, j]
    return out


def run_forward_backward(forward: dict, backward: dict) -> tuple[FilterOutput, FilterOutput]:
    """A forward pass (run_filter's arguments in ``forward``) and a backward pass (run_backward's in
    ``backward``) whose prior does not depend on the forward's result (a motionless end's: tilt from
    gravity, bias from the gyro at rest), at once on two threads where two cores are usable (the
    filter's kernel releases the GIL); the backward's heading is then turned onto the forward's at
    the last sample (align_heading), since the backward prior's heading was arbitrary."""
    n = np.asarray(forward["t_ns"]).size
    if usable_cpus() > 1 and n >= PARALLEL_MIN_SAMPLES:
        with ThreadPoolExecutor(2) as pool:
            jobs = pool.submit(run_filter, **forward), pool.submit(run_backward, **backward)
            fwd, bwd = (job.result() for job in jobs)
    else:
        fwd, bwd = run_filter(**forward), run_backward(**backward)
    return fwd, dataclasses.replace(bwd, R=align_heading(bwd.R, fwd.R[-1]))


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
def _inverse_spd6(S, Si, L, Li):
    """Si = S^-1 for a symmetric positive definite 6x6 S by Cholesky: S = L L^T, Li = L^-1 (lower
    triangular), Si = Li^T Li (L, Li: scratch): about half the operations of the pivoted elimination
    with six right-hand sides (_solve6) that the combination runs once a covariance segment (72 000
    on 30 min at 200 Hz; the combination 123 -> 116 ms there). Returns False, Si untouched, where a
    pivot is not positive (S not numerically positive definite): the caller then pivots. Not
    ahrs._chol_solve (the RTS pass's A^-1 B for any B and size): with the identity as B its two
    triangular solves made the combination 118 ms against this 100 (30 min at 200 Hz, one core)."""
    for j in range(6):
        v = S[j, j]
        for m in range(j):
            v -= L[j, m] * L[j, m]
        if not v > 0.0:
            return False
        d = np.sqrt(v)
        L[j, j] = d
        for i in range(j + 1, 6):
            w = S[i, j]
            for m in range(j):
                w -= L[i, m] * L[j, m]
            L[i, j] = w / d
    for i in range(6):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            w = 0.0
            for m in range(j, i):
                w -= L[i, m] * Li[m, j]
            Li[i, j] = w * Li[i, i]
    for i in range(6):
        for j in range(i, 6):
            v = 0.0
            for m in range(j, 6):  # Li[m, i] and Li[m, j] vanish above the diagonal: m >= max(i, j) = j
                v += Li[m, i] * Li[m, j]
            Si[i, j] = v
            Si[j, i] = v
    return True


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


@numba.njit(cache=True, nogil=True)
def _combine_range(Rf, bf, Pf, f_at, Rb, bb, Pb_in, b_at, seg, k0, k1, tilt_floor2, keep_heading,
                   unknown_heading_var, R, bias, P):
    """Samples k0..k1-1 of the combination, written into R, bias and P (P[seg[k]]: the covariance
    of sample k's segment); k0 must begin a segment. ``Pf[f_at[k]]``, ``Pb_in[b_at[k]]``: the
    passes' covariances at sample k (one per epoch). nogil: two ranges run on two threads.

    Both covariances change only at their epochs, so over a run of samples where neither changes
    (a segment) S0 = P_f + P_b is one matrix: inverted once, at the segment's first sample. The
    heading inflation V u u^T (u: world up in the backward body axes) follows the body at every
    sample and is a rank-one term, so S^-1 = S0^-1 - c g g^T with g = S0^-1 U, U = (u, 0),
    c = V / (1 + V U^T g) (Sherman-Morrison), and the correction K d = X^T d - c (c_v) (g . d)
    (X = S0^-1 P_f, c_v = X^T U) costs O(36) a sample without forming K. The combined covariance
    is kept per segment (taken at its first sample), as the passes keep theirs per epoch.

    With the heading row taken out of the gain (K' = M K, M = I - U U^T), the Joseph form
    (I - K')P_f(I - K')^T + K' P_b K'^T (P_b with the inflation) equals P_f - W - U (W U)^T with
    W = K' P_f, since K' S = M P_f for S = P_f + P_b: one 6x6 product a segment instead of four."""
    dR = np.empty((3, 3))
    S = np.empty((6, 6))
    Si = np.empty((6, 6))
    X0 = np.empty((6, 6))
    K = np.empty((6, 6))
    W = np.empty((6, 6))
    Pfk = np.empty((6, 6))
    T2 = np.empty((6, 6))
    EYE = np.eye(6)
    A3 = np.empty((3, 3))
    d = np.empty(6)
    dx = np.empty(6)
    gv = np.empty(6)
    cv = np.empty(6)
    z = np.empty(6)
    SA = np.empty((6, 6))  # _solve6's scratch
    # Scalars and no array views or helper calls per sample: in numba each array argument or view
    # costs atomic reference counting, a large share of a loop this short.
    for k in range(k0, k1):
        new_segment = k == k0 or seg[k] != seg[k - 1]
        # B = Rf^T Rb and its rotation vector (the backward estimate in the forward's error state).
        b00 = Rf[k, 0, 0] * Rb[k, 0, 0] + Rf[k, 1, 0] * Rb[k, 1, 0] + Rf[k, 2, 0] * Rb[k, 2, 0]
        b11 = Rf[k, 0, 1] * Rb[k, 0, 1] + Rf[k, 1, 1] * Rb[k, 1, 1] + Rf[k, 2, 1] * Rb[k, 2, 1]
        b22 = Rf[k, 0, 2] * Rb[k, 0, 2] + Rf[k, 1, 2] * Rb[k, 1, 2] + Rf[k, 2, 2] * Rb[k, 2, 2]
        b01 = Rf[k, 0, 0] * Rb[k, 0, 1] + Rf[k, 1, 0] * Rb[k, 1, 1] + Rf[k, 2, 0] * Rb[k, 2, 1]
        b10 = Rf[k, 0, 1] * Rb[k, 0, 0] + Rf[k, 1, 1] * Rb[k, 1, 0] + Rf[k, 2, 1] * Rb[k, 2, 0]
        b02 = Rf[k, 0, 0] * Rb[k, 0, 2] + Rf[k, 1, 0] * Rb[k, 1, 2] + Rf[k, 2, 0] * Rb[k, 2, 2]
        b20 = Rf[k, 0, 2] * Rb[k, 0, 0] + Rf[k, 1, 2] * Rb[k, 1, 0] + Rf[k, 2, 2] * Rb[k, 2, 0]
        b12 = Rf[k, 0, 1] * Rb[k, 0, 2] + Rf[k, 1, 1] * Rb[k, 1, 2] + Rf[k, 2, 1] * Rb[k, 2, 2]
        b21 = Rf[k, 0, 2] * Rb[k, 0, 1] + Rf[k, 1, 2] * Rb[k, 1, 1] + Rf[k, 2, 2] * Rb[k, 2, 1]
        v0, v1, v2 = 0.5 * (b21 - b12), 0.5 * (b02 - b20), 0.5 * (b10 - b01)  # sin(th) times the axis
        x2 = v0 * v0 + v1 * v1 + v2 * v2
        if x2 < 1e-4 and b00 + b11 + b22 > 1.0:
            # th / sin(th) = asin(x) / x as a series in x = sin(th) < 0.01 (terms beyond < 1e-22): the
            # passes differ by far less than that, and arccos and sin were a fifth of a sample's time.
            s = 1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0 + x2 * 35.0 / 1152.0)))
        else:
            c = min(1.0, max(-1.0, (b00 + b11 + b22 - 1.0) * 0.5))
            th = np.arccos(c)
            s = 1.0 if th < 1e-7 else th / np.sin(th)
        d[0] = v0 * s
        d[1] = v1 * s
        d[2] = v2 * s
        for i in range(3):
            d[3 + i] = bb[k, i] - bf[k, i]
        u0, u1, u2 = Rb[k, 2, 0], Rb[k, 2, 1], Rb[k, 2, 2]  # world up in the backward body axes
        if new_segment:
            fk = f_at[k]
            bk = b_at[k]
            for i in range(6):
                for j in range(6):
                    Pfk[i, j] = Pf[fk, i, j]
            for i in range(6):
                for j in range(6):
                    S[i, j] = 0.5 * (Pfk[i, j] + Pb_in[bk, i, j] + Pfk[j, i] + Pb_in[bk, j, i])
            if not _inverse_spd6(S, Si, SA, T2):  # S0^-1 (T2: scratch here)
                _solve6(S, EYE, Si, SA)
            _mm6(Si, Pfk, X0, False)  # S0^-1 P_f
        # g = S0^-1 U, alpha = U^T g, c_v = X^T U: the rank-one correction.
        for i in range(6):
            gv[i] = Si[i, 0] * u0 + Si[i, 1] * u1 + Si[i, 2] * u2
            cv[i] = u0 * X0[0, i] + u1 * X0[1, i] + u2 * X0[2, i]
        alpha = u0 * gv[0] + u1 * gv[1] + u2 * gv[2]
        coef = unknown_heading_var / (1.0 + unknown_heading_var * alpha)
        gd = 0.0
        for j in range(6):
            gd += gv[j] * d[j]
        for i in range(6):
            v = -coef * cv[i] * gd
            for j in range(6):
                v += X0[j, i] * d[j]
            dx[i] = v
        if keep_heading:  # M dx: no correction about world up
            proj = u0 * dx[0] + u1 * dx[1] + u2 * dx[2]
            dx[0] -= u0 * proj
            dx[1] -= u1 * proj
            dx[2] -= u2 * proj
        # R = Rf Exp(dx[0:3]) (Rodrigues).
        x, y, zz = dx[0], dx[1], dx[2]
        th2 = x * x + y * y + zz * zz
        a, bq = exp_coefficients(th2)
        dR[0, 0] = 1.0 + bq * (x * x - th2)
        dR[1, 1] = 1.0 + bq * (y * y - th2)
        dR[2, 2] = 1.0 + bq * (zz * zz - th2)
        dR[0, 1] = -a * zz + bq * x * y
        dR[1, 0] = a * zz + bq * x * y
        dR[0, 2] = a * y + bq * x * zz
        dR[2, 0] = -a * y + bq * x * zz
        dR[1, 2] = -a * x + bq * y * zz
        dR[2, 1] = a * x + bq * y * zz
        for i in range(3):
            r0, r1, r2 = Rf[k, i, 0], Rf[k, i, 1], Rf[k, i, 2]
            for j in range(3):
                v = r0 * dR[0, j] + r1 * dR[1, j] + r2 * dR[2, j]
                A3[i, j] = v
                R[k, i, j] = v
            bias[k, i] = bf[k, i] + dx[3 + i]
        if new_segment:
            # K = X^T - c c_v g^T, its attitude rows without the heading (M K) when keep_heading.
            for i in range(6):
                for j in range(6):
                    K[i, j] = X0[j, i] - coef * gv[j] * cv[i]
            if keep_heading:
                for j in range(6):
                    proj = u0 * K[0, j] + u1 * K[1, j] + u2 * K[2, j]
                    K[0, j] -= u0 * proj
                    K[1, j] -= u1 * proj
                    K[2, j] -= u2 * proj
            _mm6(K, Pfk, W, False)
            for i in range(6):
                z[i] = (W[i, 0] * u0 + W[i, 1] * u1 + W[i, 2] * u2) if keep_heading else 0.0
            for i in range(6):
                for j in range(6):
                    v = Pfk[i, j] - W[i, j]
                    if i == 0:
                        v -= u0 * z[j]
                    elif i == 1:
                        v -= u1 * z[j]
                    elif i == 2:
                        v -= u2 * z[j]
                    T2[i, j] = v
            for i in range(6):
                for j in range(i, 6):
                    v = 0.5 * (T2[i, j] + T2[j, i])
                    T2[i, j] = v
                    T2[j, i] = v
            if tilt_floor2 > 0.0:
                _tilt_floor(A3, T2, tilt_floor2)  # the filters' floor, kept in the combination
            sk = seg[k]
            for i in range(6):
                for j in range(6):
                    P[sk, i, j] = T2[i, j]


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
    gain). One numba loop over the samples (6x6 algebra once a segment, O(36) a sample), split in two
    ranges on two threads where two cores are usable."""
    c = np.ascontiguousarray

    def at(out: FilterOutput) -> np.ndarray:
        return np.arange(out.R.shape[0], dtype=np.int32) if out.P_at is None else c(out.P_at, dtype=np.int32)

    f_at, b_at = at(fwd), at(bwd)
    n = f_at.size
    # A segment begins wherever either pass's covariance changes.
    new = np.ones(n, bool)
    new[1:] = (f_at[1:] != f_at[:-1]) | (b_at[1:] != b_at[:-1])
    seg = (np.cumsum(new, dtype=np.int64) - 1).astype(np.int32)
    R = np.empty((n, 3, 3))
    bias = np.empty((n, 3))
    P = np.empty((int(seg[-1]) + 1 if n else 0, 6, 6))
    args = (c(fwd.R), c(fwd.bias), c(fwd.P), f_at, np.asarray(bwd.R, dtype=float), c(bwd.bias), c(bwd.P), b_at, seg)
    opts = (float(tilt_floor_rad**2), bool(keep_forward_heading), float(UNKNOWN_HEADING_VAR), R, bias, P)
    # Two ranges split at a segment's start on two threads (results identical to one range).
    later = np.flatnonzero(new[n // 2:])
    if usable_cpus() > 1 and n >= PARALLEL_MIN_SAMPLES and later.size:
        mid = n // 2 + int(later[0])
        with ThreadPoolExecutor(2) as pool:
            jobs = [pool.submit(_combine_range, *args, k0, k1, *opts) for k0, k1 in ((0, mid), (mid, n))]
            for job in jobs:
                job.result()
    else:
        _combine_range(*args, 0, n, *opts)
    P_at = seg
    return FilterOutput(R, bias, P, fwd.flow_used + bwd.flow_used,
                        fwd.flow_rejected + bwd.flow_rejected, fwd.accel_used + bwd.accel_used,
                        fwd.zero_rate_used + bwd.zero_rate_used, P_at=P_at)
