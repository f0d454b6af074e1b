"""Bulk (vectorised) CDR and ROS 1 serialisation of fixed-layout, high-rate messages.

Per-message (de)serialisation through rosbags costs 20-30 us in Python, which dominates a
multi-million-sample IMU log. ``sensor_msgs/Imu`` and ``geometry_msgs/PoseStamped`` have a fixed
layout once the header's ``frame_id`` is fixed: a header followed by float64 fields. So a whole batch is
one numpy structured array, encoded or decoded at once. ``tests/formats`` checks byte equality
against rosbags' own serialisers.

Layouts (little endian):
- ROS 2 CDR (XCDR1): 4-byte encapsulation header ``00 01 00 00``; then int32 sec, uint32 nanosec,
  uint32 string length (including the NUL), the chars and a NUL, padding to an 8-byte boundary
  (relative to the end of the encapsulation header), then the float64 fields.
- ROS 1: uint32 seq, uint32 secs, uint32 nsecs, uint32 string length (no NUL), the chars, then the
  float64 fields packed without padding.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

IMU = "sensor_msgs/msg/Imu"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

#: float64 fields after the header, in wire order.
F64_FIELDS: dict[str, tuple[str, ...]] = {
    IMU: (
        "orientation_x", "orientation_y", "orientation_z", "orientation_w",
        *[f"orientation_cov_{i}" for i in range(9)],
        "gyro_x", "gyro_y", "gyro_z",
        *[f"gyro_cov_{i}" for i in range(9)],
        "accel_x", "accel_y", "accel_z",
        *[f"accel_cov_{i}" for i in range(9)],
    ),
    POSE_STAMPED: ("px", "py", "pz", "qx", "qy", "qz", "qw"),
}


@lru_cache(maxsize=4)
def typestore(ros_version: int = 2):
    """The rosbags typestore of standard message types (Humble for ROS 2, Noetic for ROS 1)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    if TF_MESSAGE not in store.types:
        # rosbags' Noetic store lacks tf2_msgs; its definition is one line.
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_MESSAGE))
    return store


@dataclass(frozen=True)
class FixedLayout:
    """Wire layout of one header + float64 message with a given ``frame_id``."""

    msgtype: str
    frame_id: str
    encoding: str  # "cdr" or "ros1"
    dtype: np.dtype

    @property
    def size(self) -> int:
        return self.dtype.itemsize


@lru_cache(maxsize=64)
def fixed_layout(msgtype: str, frame_id: str, encoding: str) -> FixedLayout:
    """The structured dtype of ``msgtype`` serialised with this ``frame_id`` in ``encoding``."""
    fields = F64_FIELDS[msgtype]
    name = frame_id.encode()
    if encoding == "cdr":
        strlen = len(name) + 1
        end = 4 + 12 + strlen  # encapsulation + sec + nanosec + length + chars + NUL
        pad = (-(end - 4)) % 8
        head = [
            ("encap", "<u4"),
            ("sec", "<i4"),
            ("nanosec", "<u4"),
            ("strlen", "<u4"),
            ("frame", f"S{strlen + pad}"),
        ]
    elif encoding == "ros1":
        head = [
            ("seq", "<u4"),
            ("sec", "<u4"),
            ("nanosec", "<u4"),
            ("strlen", "<u4"),
            ("frame", f"S{len(name)}" if name else "V0"),
        ]
    else:
        raise ValueError(f"unknown encoding {encoding!r}")
    dtype = np.dtype(head + [(f, "<f8") for f in fields])
    return FixedLayout(msgtype, frame_id, encoding, dtype)


def encode_fixed(layout: FixedLayout, stamps_ns: np.ndarray, values: dict[str, np.ndarray],
                 seq_start: int = 0) -> np.ndarray:
    """Serialise a batch: returns an (n, size) uint8 array, one row per message.

    ``values`` maps field names of ``F64_FIELDS[layout.msgtype]`` to arrays of length n;
    fields not given are zero.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n = stamps_ns.shape[0]
    rec = np.zeros(n, dtype=layout.dtype)
    name = layout.frame_id.encode()
    if layout.encoding == "cdr":
        rec["encap"] = 0x00000100  # bytes 00 01 00 00: CDR little endian
        rec["strlen"] = len(name) + 1
    else:
        rec["seq"] = np.arange(seq_start, seq_start + n, dtype=np.uint32)
        rec["strlen"] = len(name)
    if name:
        rec["frame"] = name
    sec = stamps_ns // 1_000_000_000
    lo, hi = (-(2**31), 2**31 - 1) if layout.encoding == "cdr" else (0, 2**32 - 1)
    if n and (sec.min() < lo or sec.max() > hi):
        raise ValueError(f"timestamp seconds outside the {layout.encoding} range [{lo}, {hi}]")
    rec["sec"] = sec
    rec["nanosec"] = stamps_ns % 1_000_000_000
    for key, arr in values.items():
        rec[key] = arr
    return rec.view(np.uint8).reshape(n, layout.size)


def decode_fixed(layout: FixedLayout, rows: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_fixed`: (n, size) uint8 rows to a structured array."""
    rows = np.ascontiguousarray(rows, dtype=np.uint8)
    return rows.reshape(-1).view(layout.dtype)


def stamps_from_record(rec: np.ndarray) -> np.ndarray:
    """int64 nanosecond stamps of decoded header records."""
    return rec["sec"].astype(np.int64) * 1_000_000_000 + rec["nanosec"].astype(np.int64)
