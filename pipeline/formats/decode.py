"""Message payloads to numbers: bulk decoding of IMU and pose batches, rosbags for everything else.

Standard types are decoded with rosbags' standard typestores (Humble / Noetic), not with the
definitions embedded in the file: embedded definitions are sometimes wrong or truncated, and the
standard definition decodes the same bytes.
"""

from __future__ import annotations

import struct

import numpy as np

from pipeline.formats import messages as m
from pipeline.formats.records import Connection, RawBatch

IMU_FIELDS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")


def _store(encoding: str):
    return m.typestore(2 if encoding == "cdr" else 1)


def deserialize(conn: Connection, payload) -> object:
    store = _store(conn.encoding)
    data = bytes(payload)
    if conn.encoding == "cdr":
        return store.deserialize_cdr(data, conn.msgtype)
    return store.deserialize_ros1(data, conn.msgtype)


def _layout_for(batch_rows_first: np.ndarray, msgtype: str, encoding: str, size: int) -> m.FixedLayout | None:
    """The fixed layout matching a payload of ``size`` bytes, or None if the bytes do not fit it."""
    if size < 16:
        return None
    if encoding == "cdr" and not (batch_rows_first[0] == 0 and batch_rows_first[1] == 1):
        return None  # big-endian or XCDR2: leave it to rosbags
    strlen = int(struct.unpack_from("<I", batch_rows_first.tobytes(), 12)[0])
    name_len = strlen - 1 if encoding == "cdr" else strlen
    if name_len < 0 or name_len > size:
        return None
    layout = m.fixed_layout(msgtype, "x" * name_len, encoding)
    return layout if layout.size == size else None


def decode_header_f64(batch: RawBatch, conn: Connection, fields: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Bulk-decode fixed-layout messages (Imu, PoseStamped) of one connection.

    Returns (header stamps [ns], log times [ns], values (n, len(fields)), undecodable count).
    Messages whose size does not fit the fixed layout fall back to rosbags, one by one.
    """
    stamps, logs, vals = [], [], []
    bad = 0
    for size in np.unique(batch.length):
        sel = batch.select(batch.length == size)
        rows = sel.rows(int(size))
        layout = _layout_for(rows[0], conn.msgtype, conn.encoding, int(size))
        if layout is not None:
            rec = m.decode_fixed(layout, rows)
            stamps.append(m.stamps_from_record(rec))
            logs.append(sel.log_time)
            vals.append(np.stack([rec[f] for f in fields], axis=1))
            continue
        for i in range(len(sel)):
            try:
                msg = deserialize(conn, sel.payload(i))
            except Exception:
                bad += 1
                continue
            stamps.append(np.array([msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec], np.int64))
            logs.append(sel.log_time[i: i + 1])
            vals.append(np.array([[_field_from_msg(msg, f) for f in fields]]))
    if not stamps:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, len(fields))), bad
    return np.concatenate(stamps), np.concatenate(logs), np.concatenate(vals), bad


def _field_from_msg(msg, name: str) -> float:
    if name.startswith("gyro_"):
        return float(getattr(msg.angular_velocity, name[-1]))
    if name.startswith("accel_"):
        return float(getattr(msg.linear_acceleration, name[-1]))
    pose = msg.pose
    if name in ("px", "py", "pz"):
        return float(getattr(pose.position, name[-1]))
    return float(getattr(pose.orientation, name[-1]))


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pose_from_message(msg, msgtype: str, child_frame: str | None = None) -> list[tuple[int, tuple[float, ...]]]:
    """(stamp, (qw, qx, qy, qz, px, py, pz)) from any ground-truth message type."""
    def pose_tuple(p) -> tuple[float, ...]:
        return (p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z,
                p.position.x, p.position.y, p.position.z)

    def tf_tuple(t) -> tuple[float, ...]:
        return (t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z,
                t.translation.x, t.translation.y, t.translation.z)

    if msgtype == m.POSE_STAMPED:
        return [(stamp_ns(msg.header), pose_tuple(msg.pose))]
    if msgtype in ("geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"):
        return [(stamp_ns(msg.header), pose_tuple(msg.pose.pose))]
    if msgtype == "geometry_msgs/msg/TransformStamped":
        return [(stamp_ns(msg.header), tf_tuple(msg.transform))]
    if msgtype == m.TF_MESSAGE:
        return [(stamp_ns(t.header), tf_tuple(t.transform)) for t in msg.transforms
                if child_frame is None or t.child_frame_id.lstrip("/") == child_frame]
    raise ValueError(f"not a ground-truth type: {msgtype}")


def image_size_from_bytes(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG SOF or PNG IHDR header, without decoding; (0, 0) if not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        n = len(data)
        while i + 9 < n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", data[i + 5: i + 9])
                return int(w), int(h)
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg = struct.unpack(">H", data[i + 2: i + 4])[0]
            i += 2 + seg
    return 0, 0


def compressed_kind(fmt: str, data: bytes) -> str:
    """"jpeg" or "png" from a CompressedImage's format string and magic bytes."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    f = fmt.lower()
    return "png" if "png" in f else "jpeg" if ("jpeg" in f or "jpg" in f) else f or "unknown"
