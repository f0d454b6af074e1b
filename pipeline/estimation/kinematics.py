"""The vehicle's own acceleration from the camera, so that the accelerometer can be read as gravity in motion.

A frame pair over a plane gives the camera's displacement over its distance to the plane, t/d
(flow.parquet translation_*). Over level ground that distance is the height, and its change is seen
too: d ln d / dt = -n . (v / d), n the ground's normal (down, body frame). So the flow gives the
camera's velocity up to one scale per unbroken stretch of pairs (a span):

    v(t) = s V(t),  V = (v / d) exp(-int n . (v / d) dt),  s = the distance at the span's start,

and the acceleration in the body frame (the body turning at w under the velocity) is

    a_cam(t) = s R^T d(R V)/dt,   a_imu = a_cam - dw/dt x l - w x (w x l)   (l: the camera's lever arm),

R the attitude (body to world), as dV/dt + w x V in the body frame.

The accelerometer measures f = a_imu + R^T g e_z + b (R body to world): with an attitude R that is good
to a few tenths of a degree (the fuse stage's AHRS smoothed, then its first fused passes combined),
R f - g e_z = s R A + c, whose least squares over the span give s (c: the attitude's tilt error times g
and the bias, near constant over a span and removed with the means). The climbs and the turns carry
the accelerations that fix s; the integral of n . v / d carried a climb from 4.6 to 25 m with the
scale constant to 0.5 % against the truth's. Differentiating the noisy pairs is smoothed by
a Savitzky-Golay filter over SMOOTH_S, the scale's regression over FIT_SMOOTH_S more (noise in
the regressor attenuates the slope: a 5-s high-pass, which would also remove c, left 60-80 % of it).

The estimate's error on the simulated kinds is 0.01-0.04 m/s^2 per axis against 0.34-0.74 m/s^2 of
acceleration, the accelerometer's 0.3-4 deg of tilt in motion brought to 0.1-0.2 deg. It is not made
where the flow breaks for longer than SPAN_GAP_S (take-off and landing near the ground, the frames'
dropouts), nor for spans shorter than MIN_SPAN_S or whose scale is not known to MAX_SCALE_REL_SIGMA.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from pipeline.constants import GRAVITY

#: Gaps in the flow up to this long [s] are bridged (the velocity interpolated across them); a longer
#: one starts a new span, with a scale of its own.
SPAN_GAP_S = 0.5
#: Spans shorter than this [s] are not used.
MIN_SPAN_S = 2.0
#: The Savitzky-Golay window over the pairs [s] (quadratic): the velocity's derivative and the rates.
SMOOTH_S = 1.0
#: The moving mean over which the scale's regression sees both sides [s].
FIT_SMOOTH_S = 1.0
#: A span's scale is used when its sigma is below this fraction of it.
MAX_SCALE_REL_SIGMA = 0.1


@dataclass(frozen=True)
class FlowSpan:
    """An unbroken stretch of flow pairs and the scale the accelerometer gave it."""
    start_ns: int
    stop_ns: int
    pairs: int
    distance_m: float  # s: the camera's distance to the ground at the span's start
    sigma_m: float
    used: bool


@dataclass(frozen=True)
class KinematicAcceleration:
    """The IMU's acceleration relative to the world (not the specific force), body frame, at the IMU's
    samples [m/s^2]: zero where ``covered`` is false."""
    accel: np.ndarray  # (n, 3)
    covered: np.ndarray  # (n,) bool
    spans: list[FlowSpan]


def savitzky_golay(x: np.ndarray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """The Savitzky-Golay filter along axis 0 of ``x`` (m, k): each sample's value (``deriv`` 0) or
    derivative (1, per ``delta``) from the least-squares polynomial of ``order`` over the odd
    ``window`` centred on it, and over the first / last window for the samples within half a window
    of the ends (scipy.signal.savgol_filter's mode "interp", which it equals to 1e-12; Savitzky &
    Golay, Anal. Chem. 36, 1964). Written here because importing scipy.signal costs a second (it
    imports scipy.stats), a fifth of a whole `flightfuse fuse` process."""
    half = window // 2
    V = np.vander(np.arange(-half, half + 1, dtype=float), order + 1, increasing=True)  # (window, order+1)
    fit = np.linalg.pinv(V)  # polynomial coefficients from a window's samples
    weights = fit[deriv] * (1.0 if deriv == 0 else float(np.prod(np.arange(1, deriv + 1))) / delta**deriv)
    m = x.shape[0]
    out = np.empty_like(x, dtype=float)
    # Interior: a correlation with the centre's weights (the windows as a strided view, no copy).
    windows = np.lib.stride_tricks.sliding_window_view(x, window, axis=0)  # (m - window + 1, k, window)
    out[half:m - half] = windows @ weights
    # Ends: the first and last windows' polynomials, evaluated (or differentiated) at their samples.
    pos = np.arange(-half, half + 1, dtype=float)
    powers = np.arange(order + 1)
    if deriv == 0:
        E = pos[:, None] ** powers[None, :]
    else:
        c = np.array([float(np.prod(np.arange(p - deriv + 1, p + 1))) if p >= deriv else 0.0 for p in powers])
        E = c[None, :] * np.where(powers[None, :] >= deriv, pos[:, None] ** np.maximum(powers - deriv, 0)[None, :], 0.0)
        E = E / delta**deriv
    for rows, block in ((slice(0, half), x[:window]), (slice(m - half, m), x[m - window:])):
        vals = E @ (fit @ block)  # (window, k)
        out[rows] = vals[:half] if rows.start == 0 else vals[window - half:]
    return out


def _odd(x: float, least: int = 5) -> int:
    k = max(int(round(x)), least)
    return k if k % 2 else k + 1


def velocity_over_distance(t0_ns: np.ndarray, t1_ns: np.ndarray, rotvec: np.ndarray, translation: np.ndarray,
                           down: np.ndarray) -> np.ndarray:
    """Each pair's camera velocity over its distance to the ground [1/s], body frame at the pair's middle
    (m, 3). ``translation``: the displacement over the distance at t0, body frame at t1 (flow.parquet);
    ``rotvec``: R_b0b1; ``down``: the ground's normal in the body frame. The body at the middle is
    exp(r / 2) from the body at t1, and the distance there is d0 (1 + n . dc / (2 d0))."""
    dt = (t1_ns - t0_ns) * 1e-9
    half = Rotation.from_rotvec(0.5 * rotvec).as_matrix()
    dc = np.einsum("nij,nj->ni", half, translation)
    return dc / (dt * (1.0 + 0.5 * np.einsum("ni,ni->n", down, dc)))[:, None]


def pair_means(t_ns: np.ndarray, x: np.ndarray, t0_ns: np.ndarray, t1_ns: np.ndarray) -> np.ndarray:
    """The mean of the samples ``x`` (n, 3) within each pair [t0, t1) (m, 3), by cumulative sums."""
    cs = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i0, i1 = np.searchsorted(t_ns, t0_ns), np.searchsorted(t_ns, t1_ns)
    return (cs[i1] - cs[i0]) / np.maximum(i1 - i0, 1)[:, None]


def flow_spans(t_mid_ns: np.ndarray, valid: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] pair indices of the spans: valid pairs with gaps of at most SPAN_GAP_S between them,
    at least MIN_SPAN_S long."""
    vi = np.flatnonzero(valid)
    if vi.size < 2:
        return []
    cut = np.flatnonzero(np.diff(t_mid_ns[vi]) * 1e-9 > SPAN_GAP_S)
    starts, stops = np.concatenate([[0], cut + 1]), np.concatenate([cut, [vi.size - 1]])
    return [(int(vi[a]), int(vi[b])) for a, b in zip(starts, stops)
            if (t_mid_ns[vi[b]] - t_mid_ns[vi[a]]) * 1e-9 >= MIN_SPAN_S]


def span_scale(A_w: np.ndarray, y_w: np.ndarray, fit_window: int) -> tuple[float, float]:
    """The scale s of y = s A + c (world frame, (m, 3) each, c constant) and its sigma: least squares on
    both sides' moving means over ``fit_window`` pairs, their means removed; the residual's variance
    counts one look per window."""
    A = uniform_filter1d(A_w, fit_window, axis=0, mode="nearest")
    y = uniform_filter1d(y_w, fit_window, axis=0, mode="nearest")
    A, y = A - A.mean(axis=0), y - y.mean(axis=0)
    sxx = float((A * A).sum())
    if sxx <= 0.0:
        return float("nan"), float("inf")
    s = float((A * y).sum()) / sxx
    res = y - s * A
    dof = max(res.size - 4, 1)
    return s, float(np.sqrt(float((res * res).sum()) / dof * fit_window / sxx))


def kinematic_acceleration(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R: np.ndarray,
                           gyro_bias: np.ndarray, flow: dict, lever_m: np.ndarray) -> KinematicAcceleration | None:
    """The IMU's acceleration from the flow's translation (module docstring), at the IMU's samples
    ``t_ns`` with the attitude ``R`` (n, 3, 3, body to world) and gyro bias (n, 3) of a first estimate.
    ``flow``: stages.fuse.flow_measurements' dict with ``translation``; ``lever_m``: the camera's
    optical centre in the body frame. None where the flow has no translation."""
    tr = flow.get("translation")
    if tr is None:
        return None
    t0, t1 = flow["t0_ns"], flow["t1_ns"]
    t_mid = t0 + (t1 - t0) // 2
    k = np.clip(np.searchsorted(t_ns, t_mid), 0, t_ns.size - 1)
    Rk = R[k]
    down = -Rk[:, 2, :]  # R^T (0, 0, -1): over level ground, the plane's normal
    valid = flow["ok"] & np.isfinite(tr).all(axis=1) & (t1 > t0)
    w = np.zeros_like(tr)
    w[valid] = velocity_over_distance(t0[valid], t1[valid], flow["rotvec"][valid], tr[valid], down[valid])
    rate = pair_means(t_ns, gyro - gyro_bias, t0, t1)
    force = pair_means(t_ns, accel, t0, t1)
    g_body = GRAVITY * Rk[:, 2, :]  # R^T g e_z
    accel_pairs = np.full((t_mid.size, 3), np.nan)
    spans = []
    for first, last in flow_spans(t_mid, valid):
        idx = np.arange(first, last + 1)
        sel = idx[valid[idx]]
        wi = np.column_stack([np.interp(t_mid[idx], t_mid[sel], w[sel, j]) for j in range(3)])
        tm = (t_mid[idx] - t_mid[first]) * 1e-9
        nd = np.einsum("ni,ni->n", down[idx], wi)
        log_d = np.concatenate([[0.0], np.cumsum(-0.5 * (nd[1:] + nd[:-1]) * np.diff(tm))])
        V = wi * np.exp(log_d)[:, None]
        h = float(np.median(np.diff(tm)))
        win = _odd(SMOOTH_S / h)
        if idx.size <= win:
            continue
        # Differentiated in the world frame, where the velocity is smooth: in the body frame it turns
        # with every oscillation of the attitude, and a window's fit of dV/dt + w x V then errs by
        # 0.03 m/s^2 (8-deg oscillations at 1.3 rad/s).
        A_w = savitzky_golay(np.einsum("nij,nj->ni", Rk[idx], V), win, 2, deriv=1, delta=h)
        w_s = savitzky_golay(rate[idx], win, 2)
        w_dot = savitzky_golay(rate[idx], win, 2, deriv=1, delta=h)
        lever = np.cross(w_dot, lever_m) + np.cross(w_s, np.cross(w_s, lever_m))
        y = force[idx] - g_body[idx] + lever
        s, sigma = span_scale(A_w, np.einsum("nij,nj->ni", Rk[idx], y), _odd(FIT_SMOOTH_S / h, 1))
        A = np.einsum("nji,nj->ni", Rk[idx], A_w)
        used = bool(np.isfinite(s) and s > 0.0 and sigma < MAX_SCALE_REL_SIGMA * s)
        spans.append(FlowSpan(int(t_mid[first]), int(t_mid[last]), int(idx.size), s, sigma, used))
        if used:
            accel_pairs[idx] = s * A - lever
    have = np.isfinite(accel_pairs).all(axis=1)
    a = np.zeros((t_ns.size, 3))
    covered = np.zeros(t_ns.size, bool)
    for sp in spans:
        if not sp.used:
            continue
        m = (t_ns >= sp.start_ns) & (t_ns <= sp.stop_ns)
        inside = have & (t_mid >= sp.start_ns) & (t_mid <= sp.stop_ns)
        a[m] = np.column_stack([np.interp(t_ns[m], t_mid[inside], accel_pairs[inside, j]) for j in range(3)])
        covered |= m
    return KinematicAcceleration(a, covered, spans)
