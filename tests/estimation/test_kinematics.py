"""The vehicle's acceleration from the flow's translation over distance, on a trajectory with known answers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.constants import GRAVITY
from pipeline.estimation.kinematics import MIN_SPAN_S, kinematic_acceleration

LEVER = np.array([0.05, -0.02, -0.08])


def _trajectory(duration_s: float = 60.0, rate_hz: float = 200.0, fps: float = 20.0, h0: float = 5.0, seed: int = 0,
                translation_sigma: float = 0.0, accel_sigma: float = 0.0):
    """A camera over level ground (z = 0): a climb from h0 to h0 + 15 m, a figure-eight of 0.5 m/s^2, and
    roll and pitch oscillating by 8 deg independently of it while the heading turns. Returns the IMU
    samples, the true attitude and acceleration (body frame), and the flow dict of the pairs."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    w = 2 * np.pi / 20.0

    def position(tt):
        return np.column_stack([10 * np.sin(w * tt), 5 * np.sin(2 * w * tt), h0 + 7.5 * (1 - np.cos(np.pi * tt / duration_s))])

    def accel_world(tt):
        return np.column_stack([-10 * w**2 * np.sin(w * tt), -5 * 4 * w**2 * np.sin(2 * w * tt),
                                7.5 * (np.pi / duration_s) ** 2 * np.cos(np.pi * tt / duration_s)])

    def attitude(tt):
        eul = np.column_stack([np.radians(8) * np.sin(1.3 * tt), np.radians(8) * np.sin(0.9 * tt + 1.0), 0.05 * tt])
        return Rotation.from_euler("xyz", eul)

    R = attitude(t).as_matrix()
    # Body rates from the attitude's derivative (central difference of R^T dR/dt, exact to 1e-6 rad/s here).
    dt = 1e-4
    gyro = (attitude(t).inv() * attitude(t + dt)).as_rotvec() / dt
    a_world = accel_world(t)
    a_body = np.einsum("nji,nj->ni", R, a_world)
    accel = a_body + GRAVITY * R[:, 2, :] + accel_sigma * rng.standard_normal(t.shape + (3,))
    t_ns = np.round(t * 1e9).astype(np.int64)
    tc = np.arange(0.0, duration_s - 1.0 / fps, 1.0 / fps)
    t0, t1 = tc, tc + 1.0 / fps
    R0, R1 = attitude(t0).as_matrix(), attitude(t1).as_matrix()
    c0 = position(t0) + R0 @ LEVER
    c1 = position(t1) + R1 @ LEVER
    translation = np.einsum("nji,nj->ni", R1, c1 - c0) / c0[:, 2:3]
    translation += translation_sigma * rng.standard_normal(translation.shape)
    flow = {"t0_ns": np.round(t0 * 1e9).astype(np.int64), "t1_ns": np.round(t1 * 1e9).astype(np.int64),
            "rotvec": (attitude(t0).inv() * attitude(t1)).as_rotvec(), "ok": np.ones(tc.size, bool),
            "translation": translation}
    return t_ns, gyro, accel, R, a_body, flow, c0[0, 2]


def _tilted(R: np.ndarray, deg: float) -> np.ndarray:
    """The attitudes with a constant tilt error about world x."""
    return Rotation.from_rotvec([np.radians(deg), 0, 0]).as_matrix() @ R


def test_the_acceleration_and_the_distance_from_the_flows_translation_match_the_trajectory():
    t_ns, gyro, accel, R, a_body, flow, d0 = _trajectory()
    # The attitude of a first estimate, 0.3 deg off in tilt: its g-sized offset is the regression's constant.
    kin = kinematic_acceleration(t_ns, gyro, accel, _tilted(R, 0.3), np.zeros_like(gyro), flow, LEVER)
    assert len(kin.spans) == 1 and kin.spans[0].used
    assert abs(kin.spans[0].distance_m - d0) < 0.01 * d0
    c = kin.covered
    assert c.mean() > 0.9
    inner = c & (t_ns > t_ns[0] + 2e9) & (t_ns < t_ns[-1] - 2e9)  # the filter's edges aside
    err = np.sqrt(((kin.accel[inner] - a_body[inner]) ** 2).mean(axis=0))
    assert np.all(err < 0.01), err  # of 0.2-0.5 m/s^2
    assert np.sqrt((a_body[inner] ** 2).mean(axis=0)).min() > 0.1


def test_with_the_flows_and_the_accelerometers_noise_the_acceleration_is_still_a_tenth_of_the_signal():
    # 3e-5 per pair is the lawn's t/d noise at 25 m (a session-28 flight against its truth); 0.2 m/s^2
    # the motors' vibration in each 5-ms sample.
    t_ns, gyro, accel, R, a_body, flow, d0 = _trajectory(translation_sigma=3e-5, accel_sigma=0.2, seed=3)
    kin = kinematic_acceleration(t_ns, gyro, accel, R, np.zeros_like(gyro), flow, LEVER)
    assert kin.spans[0].used and abs(kin.spans[0].distance_m - d0) < 0.05 * d0
    assert kin.spans[0].sigma_m < 0.05 * d0
    inner = kin.covered & (t_ns > t_ns[0] + 2e9) & (t_ns < t_ns[-1] - 2e9)
    err = np.sqrt(((kin.accel[inner] - a_body[inner]) ** 2).mean(axis=0))
    assert np.all(err < 0.1 * np.sqrt((a_body[inner] ** 2).mean(axis=0))), err


def test_a_break_in_the_flow_starts_a_span_with_its_own_scale_and_short_spans_are_not_used():
    t_ns, gyro, accel, R, a_body, flow, d0 = _trajectory()
    tm = (flow["t0_ns"] - flow["t0_ns"][0]) * 1e-9
    # A 1-s break (a new span), a 0.3-s one (bridged), and a last stretch of 1.7 s after a break
    # (shorter than MIN_SPAN_S: not used).
    flow["ok"] = ~(((tm > 20) & (tm < 21)) | ((tm > 40) & (tm < 40.3)) | ((tm > 57.0) & (tm < 58.2)))
    kin = kinematic_acceleration(t_ns, gyro, accel, R, np.zeros_like(gyro), flow, LEVER)
    assert len(kin.spans) == 2 and all((s.stop_ns - s.start_ns) * 1e-9 >= MIN_SPAN_S for s in kin.spans)
    first, second = kin.spans
    assert first.used and second.used
    # Each span's scale is the camera's height where it starts (the climb has risen by the second's).
    k = np.searchsorted(flow["t0_ns"], second.start_ns)
    h_at = d0 + 7.5 * (1 - np.cos(np.pi * (tm[k] + 0.025) / 60.0))
    assert abs(first.distance_m - d0) < 0.02 * d0 and abs(second.distance_m - h_at) < 0.02 * h_at
    t_rel = (t_ns - flow["t0_ns"][0]) * 1e-9
    for lo, hi in ((20.2, 20.8), (57.1, 59.8)):
        assert not kin.covered[(t_rel > lo) & (t_rel < hi)].any()
    assert kin.covered[(t_rel > 40.05) & (t_rel < 40.25)].all()  # bridged
    assert np.all(kin.accel[~kin.covered] == 0.0)


def test_without_the_flows_translation_there_is_no_estimate():
    t_ns, gyro, accel, R, _, flow, _ = _trajectory(duration_s=10.0)
    del flow["translation"]
    assert kinematic_acceleration(t_ns, gyro, accel, R, np.zeros_like(gyro), flow, LEVER) is None


def test_the_savitzky_golay_filter_equals_scipys():
    from scipy.signal import savgol_filter

    from pipeline.estimation.kinematics import savitzky_golay

    x = np.random.default_rng(0).standard_normal((200, 3)).cumsum(axis=0)
    for window, order, deriv in ((21, 2, 0), (21, 2, 1), (11, 3, 1), (5, 2, 0), (7, 2, 2)):
        ours = savitzky_golay(x, window, order, deriv=deriv, delta=0.05)
        theirs = savgol_filter(x, window, order, deriv=deriv, delta=0.05, axis=0)
        assert np.allclose(ours, theirs, rtol=0, atol=1e-9 * np.abs(theirs).max())
