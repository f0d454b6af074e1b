"""Small hand-made logs for edge cases: exact stamps, odd clocks, damaged files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.formats import messages as m
from pipeline.formats.logwriter import open_log_writer

START = 1_781_000_000_000_000_000


def imu_values(n: int, seed: int = 0, accel_scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    vals = rng.normal(0, 0.01, (n, 6))
    vals[:, 5] += 9.80665
    vals[:, 3:] *= accel_scale
    return vals


def write_imu_log(path: Path, fmt: str, stamps: np.ndarray, log_times: np.ndarray | None = None,
                  values: np.ndarray | None = None, frame_id: str = "imu_link", extra_pose: bool = False,
                  compression: str = "none", pose_stamps: np.ndarray | None = None) -> np.ndarray:
    stamps = np.asarray(stamps, dtype=np.int64)
    n = stamps.size
    values = imu_values(n) if values is None else values
    log_times = stamps + 1000 if log_times is None else np.asarray(log_times, dtype=np.int64)
    with open_log_writer(path, fmt, compression) as w:
        enc = "cdr" if w.ros_version == 2 else "ros1"
        tid = w.add_topic("/imu", m.IMU)
        pid = w.add_topic("/pose", m.POSE_STAMPED) if extra_pose else None
        rows = m.encode_fixed(m.fixed_layout(m.IMU, frame_id, enc), stamps, {
            f: values[:, i] for i, f in enumerate(("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"))})
        for i in range(n):
            w.write(tid, int(log_times[i]), rows[i].tobytes())
        if pid is not None:
            ps = stamps[:10] if pose_stamps is None else np.asarray(pose_stamps, dtype=np.int64)
            prow = m.encode_fixed(m.fixed_layout(m.POSE_STAMPED, "world", enc), ps, {"qw": np.ones(10)})
            for i in range(10):
                w.write(pid, int(log_times[i]), prow[i].tobytes())
    return values


def write_pose_only_mcap(path: Path) -> None:
    with open_log_writer(path, "mcap") as w:
        pid = w.add_topic("/pose", m.POSE_STAMPED)
        st = START + np.arange(10) * 10_000_000
        rows = m.encode_fixed(m.fixed_layout(m.POSE_STAMPED, "world", "cdr"), st, {"qw": np.ones(10)})
        for i in range(10):
            w.write(pid, int(st[i]), rows[i].tobytes())


def write_custom_mcap(path: Path, schema_name: str, encoding: str, stamps: np.ndarray, values: np.ndarray) -> None:
    """An MCAP with IMU messages under a given schema name (old names) and encoding (cdr | ros1)."""
    from mcap.writer import CompressionType, Writer

    store = m.typestore(2 if encoding == "cdr" else 1)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2" if encoding == "cdr" else "ros1", library="test")
        text, _ = store.generate_msgdef(m.IMU, ros_version=2 if encoding == "cdr" else 1)
        sid = w.register_schema(name=schema_name, encoding="ros2msg" if encoding == "cdr" else "ros1msg",
                                data=text.encode())
        cid = w.register_channel(topic="/imu", message_encoding=encoding, schema_id=sid)
        rows = m.encode_fixed(m.fixed_layout(m.IMU, "imu", encoding), stamps, {
            f: values[:, i] for i, f in enumerate(("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"))})
        for i in range(stamps.size):
            w.add_message(cid, log_time=int(stamps[i]), data=rows[i].tobytes(), publish_time=int(stamps[i]))
        w.finish()


def strip_ros1_index(src: Path, dst: Path) -> None:
    """What a killed ``rosbag record`` leaves: chunks but no index, index_pos = 0 in the header."""
    import struct

    data = bytearray(src.read_bytes())
    magic = len(b"#ROSBAG V2.0\n")
    hl = struct.unpack_from("<I", data, magic)[0]
    header = bytes(data[magic + 4: magic + 4 + hl])
    key = b"index_pos="
    at = header.index(key)
    index_pos = struct.unpack_from("<Q", header, at + len(key))[0]
    struct.pack_into("<Q", data, magic + 4 + at + len(key), 0)
    dst.write_bytes(bytes(data[:index_pos]))
