"""Known-answer tests of the filter core: pre-integrated flow updates, time reversal, the two-filter
smoother, the warm-up check of the still start."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.estimation import smoother
from pipeline.estimation.eskf import FilterConfig, FilterOutput, GyroNoise, run_filter
from pipeline.estimation.fuse import WARMUP_TIME_S, Initial, bias_drift_rate, warmup_bias_psd
from pipeline.estimation.smoother import UNKNOWN_HEADING_VAR, combine_two_filters, reverse_flow, run_backward
from pipeline.so3 import integrate_gyro

NOISE = GyroNoise(2e-4, 3e-6, 4.8e-5, 100.0)
BIAS = np.array([0.01, -0.02, 0.015])


def _record(duration_s: float, seed: int = 1, flow_sigma_deg: float = 0.01):
    """A tumbling IMU at 200 Hz with a constant gyro bias, and flow pairs every 50 ms from the truth."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * 200)
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    ts = t * 1e-9
    w = np.stack([0.3 * np.sin(0.5 * ts), 0.2 * np.cos(0.3 * ts), 0.4 * np.sin(0.2 * ts)], axis=1)
    R = Rotation.from_quat(integrate_gyro(np.array([1.0, 0, 0, 0]), t, w), scalar_first=True)
    gyro = w + BIAS + rng.normal(0, NOISE.white * np.sqrt(200.0), (n, 3))
    accel = R.inv().apply([0, 0, 9.80665]) + rng.normal(0, 0.02, (n, 3))
    k0 = np.arange(0, n - 10, 10)
    k1 = k0 + 10
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(flow_sigma_deg), (k0.size, 3)))
    flow = {"t0_ns": t[k0], "t1_ns": t[k1], "rotvec": (R[k0].inv() * R[k1] * noise).as_rotvec(),
            "cov": np.tile(np.eye(3) * np.radians(flow_sigma_deg) ** 2, (k0.size, 1, 1)), "ok": np.ones(k0.size, bool)}
    return t, gyro, accel, R, flow


def _rms_deg(R_true: Rotation, R_est: np.ndarray) -> float:
    e = (R_true.inv() * Rotation.from_matrix(R_est)).as_rotvec()
    return float(np.degrees(np.sqrt(np.mean(np.sum(e**2, axis=1)))))


def test_reversed_flow_pairs_are_the_inverse_rotations_on_the_reversed_clock():
    _, _, _, _, flow = _record(2.0)
    rev = reverse_flow(flow)
    np.testing.assert_array_equal(rev["t0_ns"], -flow["t1_ns"])
    R = Rotation.from_rotvec(flow["rotvec"]) * Rotation.from_rotvec(rev["rotvec"])
    assert np.abs(R.magnitude()).max() < 1e-12


def test_precise_flow_for_ten_minutes_keeps_the_covariance_positive_definite():
    """Relative-rotation updates 1e4 times more precise than the absolute attitude, never gated: the
    pre-integrated update keeps P positive definite (the clone form went indefinite within a minute)."""
    t, gyro, accel, R, flow = _record(600.0, flow_sigma_deg=0.005)
    P0 = np.diag([np.radians(1.0) ** 2] * 3 + [0.02**2] * 3)
    out = run_filter(t, gyro, accel, R[0].as_matrix(), np.zeros(3), P0, NOISE,
                     FilterConfig(use_accel=False, flow_gate=1e12), flow)
    assert np.linalg.eigvalsh(out.P).min() > 0  # every epoch's covariance
    np.testing.assert_allclose(out.bias[-1], BIAS, atol=2e-4)
    assert out.flow_rejected == 0
    # Without gravity the absolute attitude only keeps its initial error: about 1 deg, never more.
    assert _rms_deg(R, out.R) < 3.0


def test_backward_pass_and_the_smoother_on_a_known_motion():
    t, gyro, accel, R, flow = _record(60.0)
    P0 = np.diag([np.radians(1.0) ** 2] * 3 + [0.02**2] * 3)
    # With flow each pass is within 0.15 deg (0.20 allowed: the filters estimate an accelerometer
    # bias too, which this record has none of, so gravity pins the tilt only once turns separate them).
    for cfg, limit in ((FilterConfig(use_flow=False), None), (FilterConfig(), 0.20)):
        fwd = run_filter(t, gyro, accel, R[0].as_matrix(), np.zeros(3), P0, NOISE, cfg, flow)
        bwd = run_backward(t, gyro, accel, R[-1].as_matrix(), np.zeros(3), P0, NOISE, cfg, flow)
        sm = combine_two_filters(fwd, bwd, cfg.accel_tilt_floor_rad)
        e_f, e_b, e_s = (_rms_deg(R, x.R) for x in (fwd, bwd, sm))
        assert e_s < min(e_f, e_b), (e_f, e_b, e_s)
        if limit is not None:
            # With flow, the backward pass ends (at t = 0) with the bias it learnt.
            np.testing.assert_allclose(bwd.bias[0], BIAS, atol=2e-4)
            assert max(e_f, e_b) < limit
        assert np.linalg.eigvalsh(sm.P[::100]).min() > 0


def _textbook_combination(Rf, bf, Pf, Rb, bb, Pb, keep_heading: bool):
    """One sample of the two-filter combination from the formulas: d, the inflated P_b, K = P_f S^-1,
    the heading row removed (K' = M K), Joseph form."""
    u = Rb[2]  # world up in the backward body axes
    d = np.concatenate([Rotation.from_matrix(Rf.T @ Rb).as_rotvec(), bb - bf])
    U = np.concatenate([u, np.zeros(3)])
    Pbi = Pb + UNKNOWN_HEADING_VAR * np.outer(U, U)
    K = Pf @ np.linalg.inv(Pf + Pbi)
    if keep_heading:
        K = (np.eye(6) - np.outer(U, U)) @ K
    dx = K @ d
    IK = np.eye(6) - K
    P = IK @ Pf @ IK.T + K @ Pbi @ K.T
    return Rf @ Rotation.from_rotvec(dx[:3]).as_matrix(), bf + dx[3:], P


def _random_passes(n: int, seed: int):
    """Forward and backward outputs a few tenths of a degree apart, covariances changing every few
    samples at different samples in each pass (as the filters' epochs do)."""
    rng = np.random.default_rng(seed)
    Rf = Rotation.random(n, random_state=seed)
    Rb = Rf * Rotation.from_rotvec(rng.normal(0, np.radians(0.3), (n, 3)))
    bf = rng.normal(0, 0.01, (n, 3))
    bb = bf + rng.normal(0, 1e-3, (n, 3))

    def covariances(m):
        A = rng.normal(size=(m, 6, 6)) * np.array([1e-3] * 3 + [1e-4] * 3)[:, None]
        return A @ A.transpose(0, 2, 1) + np.diag([1e-6] * 3 + [1e-8] * 3)

    def epochs():
        at = np.cumsum(rng.random(n) < 0.3).astype(np.int32)
        return at - at[0]

    f_at, b_at = epochs(), epochs()
    fwd = FilterOutput(Rf.as_matrix(), bf, covariances(f_at[-1] + 1), 0, 0, 0, P_at=f_at)
    bwd = FilterOutput(Rb.as_matrix(), bb, covariances(b_at[-1] + 1), 0, 0, 0, P_at=b_at)
    return fwd, bwd


def test_the_combination_is_the_textbook_two_filter_formula_at_every_sample():
    """Against K = P_f (P_f + P_b)^-1 with P_b inflated about world up, the Joseph form and the heading
    row taken out: what the kernel computes with Sherman-Morrison and its one-product covariance."""
    fwd, bwd = _random_passes(400, seed=3)
    for keep in (True, False):
        sm = combine_two_filters(fwd, bwd, keep_forward_heading=keep)
        for k in range(0, 400, 7):
            R, b, P = _textbook_combination(fwd.R[k], fwd.bias[k], fwd.covariance(k), bwd.R[k], bwd.bias[k],
                                            bwd.covariance(k), keep)
            np.testing.assert_allclose(sm.R[k], R, atol=1e-10)  # V = 1e4 costs the inverse digits
            np.testing.assert_allclose(sm.bias[k], b, rtol=0, atol=1e-10)
            if k == 0 or sm.P_at[k] != sm.P_at[k - 1]:  # the covariance is its segment's first sample's
                np.testing.assert_allclose(sm.covariance(k), 0.5 * (P + P.T), rtol=0, atol=1e-7 * np.abs(P).max())


def test_the_segments_inverse_by_cholesky_and_its_refusal_of_an_indefinite_matrix():
    """_inverse_spd6 against numpy's inverse on covariances spanning the filter's scales (attitude
    ~1e-6 rad^2, bias ~1e-10); an indefinite matrix is refused (the combination then pivots)."""
    rng = np.random.default_rng(7)
    Si, L, Li = np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    scale = np.diag([1e-3] * 3 + [1e-5] * 3)
    for _ in range(50):
        M = rng.normal(size=(6, 6))
        S = scale @ (M @ M.T + 0.1 * np.eye(6)) @ scale
        assert smoother._inverse_spd6(S, Si, L, Li)
        np.testing.assert_allclose(Si @ S, np.eye(6), atol=1e-9)
        np.testing.assert_allclose(Si, np.linalg.inv(S), rtol=1e-8, atol=0)
    S = np.diag([1.0, 2.0, -1e-12, 1.0, 1.0, 1.0])
    Si[:] = 7.0
    assert not smoother._inverse_spd6(S, Si, L, Li)
    assert np.all(Si == 7.0)


def test_the_heading_turn_of_a_reversed_stack_is_the_turn_about_up():
    """align_heading on a reversed view (as the backward pass hands it over) equals Rz R_k, and gives
    the reference's heading at the chosen sample."""
    R = Rotation.random(300, random_state=5).as_matrix()[::-1]
    R_ref = Rotation.random(random_state=6).as_matrix()
    out = smoother.align_heading(R, R_ref, k=-1)
    M = R_ref @ R[-1].T
    yaw = np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
    np.testing.assert_allclose(out, Rotation.from_euler("z", yaw).as_matrix() @ R, atol=1e-15)
    assert out.flags.c_contiguous
    D = R_ref @ out[-1].T  # what is left between the two at that sample has no turn about up
    assert abs(np.arctan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1])) < 1e-12


def test_the_combination_on_two_threads_equals_one_thread(monkeypatch):
    fwd, bwd = _random_passes(2 * smoother.PARALLEL_MIN_SAMPLES, seed=4)
    monkeypatch.setattr(smoother, "usable_cpus", lambda: 2)
    two = combine_two_filters(fwd, bwd, 1e-3)
    monkeypatch.setattr(smoother, "usable_cpus", lambda: 1)
    one = combine_two_filters(fwd, bwd, 1e-3)
    for a, b in ((two.R, one.R), (two.bias, one.bias), (two.P, one.P), (two.P_at, one.P_at)):
        np.testing.assert_array_equal(a, b)


def test_a_warm_up_drift_at_the_still_start_raises_the_bias_noise():
    rng = np.random.default_rng(3)
    n = 1600  # 8 s at 200 Hz
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    white = rng.normal(0, NOISE.white * np.sqrt(200.0), (n, 3))
    for slope, expect in ((0.0, False), (2.5e-4, True)):
        gyro = white + BIAS + np.outer(t * 1e-9, [slope, 0.0, 0.0])
        rate, sigma = bias_drift_rate(t, gyro)
        assert abs(rate[0] - slope) < 4 * sigma[0] + 1e-12
        init = Initial(np.eye(3), gyro.mean(axis=0), 8.0, "test", [], rate, sigma)
        psd, note = warmup_bias_psd(init, NOISE)
        assert (psd > 0) == expect and (note is not None) == expect
        if expect:
            assert "still start" in note and np.isclose(psd, rate[0] ** 2 * WARMUP_TIME_S, rtol=0.2)


def _hover_with_a_turn(accel_bias: np.ndarray, seed: int = 4):
    """A level IMU at 200 Hz: 10 s still, a full turn about the vertical at 0.5 rad/s, then still."""
    rng = np.random.default_rng(seed)
    n = 200 * 60
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    ts = t * 1e-9
    rate = np.where((ts >= 10.0) & (ts < 10.0 + 2 * np.pi / 0.5), 0.5, 0.0)
    w = np.column_stack([np.zeros(n), np.zeros(n), rate])
    R = Rotation.from_quat(integrate_gyro(np.array([1.0, 0, 0, 0]), t, w), scalar_first=True)
    gyro = w + BIAS + rng.normal(0, NOISE.white * np.sqrt(200.0), (n, 3))
    accel = R.inv().apply([0, 0, 9.80665]) + accel_bias + rng.normal(0, 0.02, (n, 3))
    return t, gyro, accel, R, ts < 10.0


def test_a_turn_in_a_hover_shows_the_accelerometer_bias_and_gravity_then_gives_the_true_vertical():
    """Gravity measures the vertical plus the accelerometer bias across it; a turn about the vertical
    turns the bias with the body but not gravity, so the filter's bias state separates them (gravity
    is used through the turn: the rate gate looks at the tilt's rate only)."""
    ba = np.array([0.08, -0.06, 0.02])  # 0.57 deg of tilt if read as gravity
    t, gyro, accel, R, still = _hover_with_a_turn(ba)
    P0 = np.diag([np.radians(1.0) ** 2] * 3 + [1e-6] * 3)
    b0 = gyro[still].mean(axis=0)
    tilt = {}
    for estimate in (True, False):
        out = run_filter(t, gyro, accel, R[0].as_matrix(), b0, P0, NOISE,
                         FilterConfig(use_flow=False, estimate_accel_bias=estimate), None, still)
        up_est = out.R[:, 2, :]  # world up in body axes (third row of R)
        up_true = R.inv().apply([0, 0, 1.0])
        late = t * 1e-9 > 30.0
        tilt[estimate] = float(np.degrees(np.sqrt(np.mean(np.sum(np.cross(up_est, up_true)[late] ** 2, axis=1)))))
        if estimate:
            np.testing.assert_allclose(out.accel_bias[-1, :2], ba[:2], atol=0.015)
    assert tilt[False] > 0.4  # gravity alone reads the bias as tilt
    assert tilt[True] < 0.15, tilt


def test_a_slow_pitch_over_with_thrust_along_body_z_is_kept_out_of_the_gravity_updates():
    """A multirotor pitching 9 deg forward and back over 6 s (up to 4.5 deg/s), its specific force on
    its own z axis throughout (an acceleration, not a tilt, to the accelerometer): each 0.1-s window
    passes the norm, rate and half-second change gates, and the gravity updates pull the tilt toward
    level. The 3-s baseline of the change test sees the specific force turn in the world frame and
    keeps most of them out."""
    rng = np.random.default_rng(1)
    n = 40 * 200
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    ts = t * 1e-9

    def smooth_step(x):
        x = np.clip(x, 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)

    pitch = np.radians(9.0) * (smooth_step((ts - 10.0) / 3.0) - smooth_step((ts - 13.0) / 3.0))
    w = np.zeros((n, 3))
    w[:, 1] = np.gradient(pitch, ts)
    R = Rotation.from_euler("y", pitch[:, None])
    gyro = w + rng.normal(0, NOISE.white * np.sqrt(200.0), (n, 3))
    accel = np.zeros((n, 3))
    accel[:, 2] = 9.80665 / np.cos(pitch)
    accel += rng.normal(0, 0.02, (n, 3))
    still = np.zeros(n, bool)
    still[: 9 * 200] = True
    P0 = np.diag([np.radians(0.5) ** 2] * 3 + [1e-6] * 3)
    worst, used = {}, {}
    for windows in (0, FilterConfig().accel_change_windows_long):
        out = run_filter(t, gyro, accel, np.eye(3), np.zeros(3), P0, NOISE,
                         FilterConfig(use_flow=False, accel_change_windows_long=windows), None, still)
        up_est = np.einsum("nji,j->ni", out.R, [0.0, 0.0, 1.0])
        up_true = R.inv().apply([0.0, 0.0, 1.0])
        worst[windows] = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1.0, 1.0))).max()
        used[windows] = out.accel_used
    assert FilterConfig().accel_change_windows_long == 30
    # Measured: 0.65 deg without the long baseline, 0.38 deg with it (394 and 353 gravity updates).
    assert worst[30] < 0.45 and worst[30] < 0.6 * worst[0], worst
    assert used[30] < used[0] - 25, used


def test_a_backward_pass_begun_from_another_heading_is_the_same_pass_turned():
    """run_forward_backward starts the backward pass from the motionless end's prior with any heading
    and turns it onto the forward's: the result is the pass begun from the forward's heading (to the
    per-axis tilt floor), on two threads as on one."""
    t, gyro, accel, R, flow = _record(300.0)  # 60 000 samples: above PARALLEL_MIN_SAMPLES
    P0 = np.diag([np.radians(1.0) ** 2] * 3 + [0.02**2] * 3)
    cfg = FilterConfig()
    common = {"t_ns": t, "gyro": gyro, "accel": accel, "noise": NOISE, "config": cfg, "flow": flow}
    forward = common | {"R0": R[0].as_matrix(), "b0": np.zeros(3), "P0": P0}
    turned = Rotation.from_euler("z", 100.0, degrees=True) * R[-1]  # 100 deg off the truth's heading
    backward = common | {"R_end": turned.as_matrix(), "b_end": np.zeros(3), "P_end": P0}
    fwd, bwd = smoother.run_forward_backward(forward, backward)
    ref = run_backward(**(common | {"R_end": R[-1].as_matrix(), "b_end": np.zeros(3), "P_end": P0}))
    np.testing.assert_allclose(fwd.R, run_filter(**forward).R, atol=1e-12)
    # The heading the forward ends with (not the truth's) is what the turn takes.
    assert np.degrees(np.max(np.abs((Rotation.from_matrix(fwd.R[-1]).inv() * Rotation.from_matrix(bwd.R[-1])
                                     ).as_rotvec()))) < 0.5
    off = (Rotation.from_matrix(ref.R) * Rotation.from_matrix(bwd.R).inv()).as_rotvec()
    # The same pass up to one turn about world up (the two priors' heading difference after the turn),
    # but for the tilt floor, which is per world axis (0.007 deg here; the passes err by ~0.1 deg).
    assert np.degrees(np.abs(off[:, :2]).max()) < 0.02
    assert np.degrees(np.ptp(off[:, 2])) < 0.02
    np.testing.assert_allclose(bwd.bias, ref.bias, atol=1e-6)  # rad/s; the bias is ~0.02
    one = smoother.usable_cpus
    try:
        smoother.usable_cpus = lambda: 1
        _, seq = smoother.run_forward_backward(forward, backward)
    finally:
        smoother.usable_cpus = one
    np.testing.assert_array_equal(seq.R, bwd.R)


def test_the_filter_names_the_ground_normals_its_gate_refused():
    """A camera tilt measurement 10 deg off among honest ones: the pass reports its time (the
    smoother leaves it out of the backward pass too), and only its."""
    t, gyro, accel, R, flow = _record(60.0)
    k = np.arange(400, t.size - 400, 400)  # one normal every 2 s
    up = R[k].inv().apply([0.0, 0.0, 1.0])
    bad = 7
    up[bad] = Rotation.from_rotvec([np.radians(10.0), 0.0, 0.0]).apply(up[bad])
    flow = flow | {"up_t_ns": t[k], "up": up, "up_cov": np.tile(np.eye(3) * np.radians(0.2) ** 2, (k.size, 1, 1))}
    P0 = np.diag([np.radians(1.0) ** 2] * 3 + [0.02**2] * 3)
    out = run_filter(t, gyro, accel, R[0].as_matrix(), np.zeros(3), P0, NOISE, FilterConfig(), flow)
    assert out.camera_tilt_rejected == 1
    np.testing.assert_array_equal(out.camera_rejected_t_ns, [t[k[bad]]])
    back = run_backward(t, gyro, accel, R[-1].as_matrix(), np.zeros(3), P0, NOISE, FilterConfig(), flow)
    np.testing.assert_array_equal(back.camera_rejected_t_ns, [t[k[bad]]])  # on the forward clock
