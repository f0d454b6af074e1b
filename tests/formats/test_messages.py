"""Bulk encoders produce exactly the bytes rosbags' serialisers produce, and decode back (property tests)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.formats import messages as m

frame_ids = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_/0123456789", max_size=24)
stamps = st.integers(min_value=0, max_value=2**31 * 10**9 - 1)
floats = st.floats(allow_nan=False, allow_infinity=False, width=64)


def _imu(T, ros_version, stamp, frame, seq, g, a):
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    kw = dict(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)
    if ros_version == 1:
        kw["seq"] = seq
    cov = np.zeros(9)
    cov_o = cov.copy()
    cov_o[0] = -1.0
    return T[m.IMU](header=Header(**kw), orientation=Q(x=0.0, y=0.0, z=0.0, w=0.0), orientation_covariance=cov_o,
                    angular_velocity=V(x=g[0], y=g[1], z=g[2]), angular_velocity_covariance=cov,
                    linear_acceleration=V(x=a[0], y=a[1], z=a[2]), linear_acceleration_covariance=cov)


@settings(max_examples=60, deadline=None)
@given(frame=frame_ids, stamp=stamps, g=st.tuples(floats, floats, floats), a=st.tuples(floats, floats, floats),
       ros_version=st.sampled_from([1, 2]), seq=st.integers(0, 2**31))
def test_imu_bulk_encoding_matches_rosbags(frame, stamp, g, a, ros_version, seq):
    store = m.typestore(ros_version)
    enc = "cdr" if ros_version == 2 else "ros1"
    layout = m.fixed_layout(m.IMU, frame, enc)
    rows = m.encode_fixed(layout, np.array([stamp]), {
        "orientation_cov_0": np.array([-1.0]),
        "gyro_x": np.array([g[0]]), "gyro_y": np.array([g[1]]), "gyro_z": np.array([g[2]]),
        "accel_x": np.array([a[0]]), "accel_y": np.array([a[1]]), "accel_z": np.array([a[2]])}, seq_start=seq)
    msg = _imu(store.types, ros_version, stamp, frame, seq, g, a)
    ref = store.serialize_cdr(msg, m.IMU) if ros_version == 2 else store.serialize_ros1(msg, m.IMU)
    assert bytes(rows[0]) == bytes(ref)
    rec = m.decode_fixed(layout, rows)
    assert m.stamps_from_record(rec)[0] == stamp
    assert (rec["gyro_x"][0], rec["accel_z"][0]) == (g[0], a[2])


@settings(max_examples=30, deadline=None)
@given(frame=frame_ids, stamp=stamps, vals=st.lists(floats, min_size=7, max_size=7),
       ros_version=st.sampled_from([1, 2]))
def test_pose_bulk_encoding_matches_rosbags(frame, stamp, vals, ros_version):
    store = m.typestore(ros_version)
    T = store.types
    layout = m.fixed_layout(m.POSE_STAMPED, frame, "cdr" if ros_version == 2 else "ros1")
    names = m.F64_FIELDS[m.POSE_STAMPED]
    rows = m.encode_fixed(layout, np.array([stamp]), {k: np.array([v]) for k, v in zip(names, vals)})
    kw = dict(stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)
    if ros_version == 1:
        kw["seq"] = 0
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=vals[0], y=vals[1], z=vals[2]),
                                      orientation=T["geometry_msgs/msg/Quaternion"](x=vals[3], y=vals[4], z=vals[5], w=vals[6]))
    msg = T[m.POSE_STAMPED](header=T["std_msgs/msg/Header"](**kw), pose=pose)
    ref = store.serialize_cdr(msg, m.POSE_STAMPED) if ros_version == 2 else store.serialize_ros1(msg, m.POSE_STAMPED)
    assert bytes(rows[0]) == bytes(ref)


def test_batch_of_many_messages_round_trips():
    layout = m.fixed_layout(m.IMU, "imu_link", "cdr")
    n = 10_000
    rng = np.random.default_rng(0)
    st_ns = np.sort(rng.integers(0, 2**31 * 10**9, n))
    g = rng.standard_normal((n, 3))
    rows = m.encode_fixed(layout, st_ns, {"gyro_x": g[:, 0], "gyro_y": g[:, 1], "gyro_z": g[:, 2]})
    rec = m.decode_fixed(layout, rows)
    np.testing.assert_array_equal(m.stamps_from_record(rec), st_ns)
    np.testing.assert_array_equal(np.stack([rec["gyro_x"], rec["gyro_y"], rec["gyro_z"]], 1), g)
