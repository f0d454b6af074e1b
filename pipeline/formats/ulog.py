"""PX4 ULog flight logs (``.ulg``), read with pyulog (the field's reader, PX4's own), converted to the
project's conventions: FRD body -> FLU, NED earth -> ENU, microseconds since boot -> int64 ns.

What is taken from a log:

- the IMU: the best source by rate among ``sensor_gyro_fifo``/``sensor_accel_fifo``,
  ``sensor_gyro``/``sensor_accel`` (raw, one ``multi_id`` instance per sensor) and
  ``sensor_combined`` (the voted, calibrated pair PX4's estimator uses, ~250 Hz), unless an instance
  is asked for; the choice and why are in meta.json;
- the truth where the log has it (SITL): ``vehicle_attitude_groundtruth`` (+
  ``vehicle_local_position_groundtruth``);
- PX4's own attitude estimate ``vehicle_attitude`` (EKF2): a peer estimator, not ground truth.

pyulog reads logs cut by power loss up to the last complete message and resynchronises on ULog's
sync messages (or the next valid header) after corrupt data; it does not say how much was lost, so
the message chain is walked here (a header is a uint16 size and a uint8 type) to find where a cut or
a corrupt region begins.

Frames: v_FLU = D v_FRD with D = diag(1, -1, -1); v_ENU = T v_NED with T swapping x and y and negating
z; a body->earth rotation R_NED_FRD becomes R_ENU_FLU = T R_NED_FRD D.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from pipeline.errors import LogFormatError

MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16
#: ULog message types (ULog file format, "Definitions" and "Data" sections).
MESSAGE_TYPES = b"BFIMPQRDLCSOAE"
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

IMU_TOPICS = ("sensor_combined", "sensor_gyro", "sensor_accel", "sensor_gyro_fifo", "sensor_accel_fifo",
              "vehicle_attitude", "vehicle_attitude_groundtruth", "vehicle_local_position_groundtruth")


@dataclass
class UlogTopic:
    name: str
    multi_id: int
    count: int
    first_ns: int
    last_ns: int


@dataclass
class UlogContents:
    t_ns: np.ndarray  # IMU sample times
    gyro: np.ndarray  # (n, 3) FLU [rad/s]
    accel: np.ndarray  # (n, 3) FLU [m/s^2]
    imu_source: dict  # topic(s), instance, rate, why
    truth: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # t_ns, q (w,x,y,z) FLU->ENU, p ENU [m] (NaN: none)
    px4_attitude: tuple[np.ndarray, np.ndarray] | None  # t_ns, q FLU->ENU: PX4's estimate
    topics: list[UlogTopic]
    size_bytes: int
    complete_bytes: int  # where the message chain ends (a cut or corrupt data)
    corrupt: bool
    warnings: list[str] = field(default_factory=list)


def is_ulog(head: bytes) -> bool:
    return head.startswith(MAGIC)


@numba.njit(cache=True)
def _walk(buf, start, types):
    """Offset where the chain of ULog messages stops: the end of the file, the start of an incomplete
    last message, or the first header whose type is not a ULog message type (corrupt data)."""
    known = np.zeros(256, np.bool_)
    for t in types:
        known[t] = True
    pos = start
    n = buf.shape[0]
    while pos + 3 <= n:
        size = buf[pos] | (buf[pos + 1] << 8)
        if not known[buf[pos + 2]]:
            return pos, True
        if pos + 3 + size > n:
            return pos, False
        pos += 3 + size
    return pos, False


def _quat_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(q_ned_frd, scalar_first=True).as_matrix()
    return Rotation.from_matrix(NED_TO_ENU @ R @ FRD_TO_FLU).as_quat(scalar_first=True)


def _vec(d: dict, names: tuple[str, str, str]) -> np.ndarray:
    return np.stack([np.asarray(d[n], dtype=np.float64) for n in names], axis=1)


def _rate(t_us: np.ndarray) -> float:
    return 1e6 / float(np.median(np.diff(t_us))) if t_us.size > 1 else 0.0


def _sample_time(d: dict) -> np.ndarray:
    """The sample's own time where the message has it (``timestamp_sample``; SITL's ground truth leaves
    it 0), else its publication time [us]."""
    t = np.asarray(d["timestamp"], dtype=np.int64)
    if "timestamp_sample" not in d:
        return t
    ts = np.asarray(d["timestamp_sample"], dtype=np.int64)
    return np.where(ts > 0, ts, t)


def _samples(d: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(t_us, xyz) of a raw sensor topic: one sample per message (``sensor_gyro``: x, y, z) or a FIFO
    message of up to len(x[]) samples (``sensor_gyro_fifo``/``sensor_accel_fifo``: x[i] int16 times
    ``scale``, ``dt`` microseconds apart, ``samples`` valid, the newest at ``timestamp_sample`` as
    PX4's drivers stamp a FIFO read), unpacked in order."""
    if "x" in d:
        return _sample_time(d), _vec(d, ("x", "y", "z"))
    k = 0
    while f"x[{k}]" in d:
        k += 1
    if k == 0 or "samples" not in d or "dt" not in d:
        return None
    ts = _sample_time(d).astype(np.float64)
    n = np.minimum(np.asarray(d["samples"], dtype=np.int64), k)
    dt = np.asarray(d["dt"], dtype=np.float64)
    scale = np.asarray(d.get("scale", np.ones(ts.size)), dtype=np.float64)
    i = np.arange(k)[None, :]
    valid = i < n[:, None]
    t = np.rint(ts[:, None] - (n[:, None] - 1 - i) * dt[:, None]).astype(np.int64)
    xyz = np.stack([np.stack([np.asarray(d[f"{a}[{j}]"], dtype=np.float64) for j in range(k)], axis=1)
                    for a in "xyz"], axis=2) * scale[:, None, None]
    return t[valid], xyz[valid]


def _raw_pair(datasets: dict, gyro_topic: str, accel_topic: str, instance: int | None):
    """(t_us, gyro FRD, accel FRD, instance) from a raw gyro/accel topic pair, or None."""
    gyros = {d.multi_id: d for d in datasets.get(gyro_topic, [])}
    accels = {d.multi_id: d for d in datasets.get(accel_topic, [])}
    common = sorted(set(gyros) & set(accels))
    if not common:
        return None
    if instance is not None:
        if instance not in common:
            return None
        inst = instance
    else:  # the instance logged at the highest rate (FIFO samples counted), the lowest id among equals
        def rate(i: int) -> float:
            s = _samples(gyros[i].data)
            return _rate(s[0]) if s is not None else 0.0

        inst = max(common, key=lambda i: (rate(i), -i))
    gs, as_ = _samples(gyros[inst].data), _samples(accels[inst].data)
    if gs is None or as_ is None or gs[0].size == 0 or as_[0].size == 0:
        return None
    (tg, g_xyz), (ta, a_xyz) = gs, as_
    # The accelerometer at the gyro's sample times: the latest sample at or before each (never
    # interpolated or invented), kept only where it is at most two accelerometer periods old.
    idx = np.clip(np.searchsorted(ta, tg, side="right") - 1, 0, ta.size - 1)
    ok = tg >= ta[0]
    if ta.size > 1:
        ok &= np.abs(ta[idx] - tg) <= 2 * np.median(np.diff(ta))
    return tg[ok], g_xyz[ok], a_xyz[idx[ok]], inst


def _parse(path: Path, topics: list[str] | None):
    """pyulog's parse of ``topics`` (None: all), the file size, where the message chain ends, whether
    data is corrupt, and the warnings that says."""
    from pyulog import ULog

    with open(path, "rb") as f:
        if not is_ulog(f.read(8)):
            raise LogFormatError(f"{path}: not a ULog file")
    raw = np.memmap(path, dtype=np.uint8, mode="r")  # walked in place, never copied
    end, corrupt_walk = _walk(raw, HEADER_BYTES, np.frombuffer(MESSAGE_TYPES, np.uint8))
    size = int(raw.shape[0])
    del raw
    try:
        ulog = ULog(str(path), topics, disable_str_exceptions=True)
    except Exception as exc:  # pyulog raises bare exceptions on headers it cannot parse
        raise LogFormatError(f"{path}: pyulog cannot read this ULog ({exc.__class__.__name__}: {exc})") from None
    warnings: list[str] = []
    corrupt = bool(ulog.file_corruption) or bool(corrupt_walk)
    if corrupt:
        warnings.append(f"corrupt data from byte {end} of {size}: the reader resynchronised on the next "
                        "ULog sync message or valid header and read on; messages in the damaged region are lost")
    elif end < size:
        warnings.append(f"the log is cut (power loss?): the last {size - end} bytes are an incomplete "
                        f"message; every complete message before byte {end} was read")
    if ulog._appended_offsets:  # pyulog keeps them private; read only to say so
        warnings.append(f"{len(ulog._appended_offsets)} appended data section(s) read")
    return ulog, size, int(end), corrupt, warnings


def read_ulog_topics(path: str | Path) -> tuple[list[tuple[str, int, np.ndarray]], int, int, list[str], bool]:
    """Every logged topic as (name, multi_id, publication times [ns]), the file size, where the message
    chain ends, the warnings and whether the log is cut (for ``flightfuse inspect``)."""
    ulog, size, end, corrupt, warnings = _parse(Path(path), None)
    topics = [(d.name, d.multi_id, np.asarray(d.data["timestamp"], dtype=np.int64) * 1000) for d in ulog.data_list]
    return topics, size, end, warnings, (end < size and not corrupt)


def read_ulog(path: str | Path, imu_instance: int | None = None) -> UlogContents:
    """Everything flightfuse takes from a ULog, converted to FLU / ENU / ns."""
    path = Path(path)
    ulog, size, end, corrupt, warnings = _parse(path, list(IMU_TOPICS))
    datasets: dict[str, list] = {}
    topics = []
    for d in ulog.data_list:
        datasets.setdefault(d.name, []).append(d)
        t = np.asarray(d.data["timestamp"], dtype=np.int64)
        topics.append(UlogTopic(d.name, d.multi_id, int(t.size), int(t[0]) * 1000 if t.size else 0,
                                int(t[-1]) * 1000 if t.size else 0))

    # IMU source: the fastest of the raw fifo pair, the raw pair, and sensor_combined.
    candidates = []
    for gyro_topic, accel_topic in (("sensor_gyro_fifo", "sensor_accel_fifo"), ("sensor_gyro", "sensor_accel")):
        pair = _raw_pair(datasets, gyro_topic, accel_topic, imu_instance)
        if pair is not None and pair[0].size > (1 if imu_instance is not None else 10):
            candidates.append((_rate(pair[0]), f"{gyro_topic} + {accel_topic}", pair))
    if "sensor_combined" in datasets and imu_instance is None:
        c = datasets["sensor_combined"][0].data
        tc = np.asarray(c["timestamp"], dtype=np.int64)
        if tc.size > 10:
            candidates.append((_rate(tc), "sensor_combined",
                               (tc, _vec(c, ("gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]")),
                                _vec(c, ("accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]")), 0)))
    if not candidates:
        found = ", ".join(sorted({f"{t.name}[{t.multi_id}]" for t in topics})) or "none of the IMU topics"
        what = f"no IMU instance {imu_instance}" if imu_instance is not None else "no IMU data"
        raise LogFormatError(f"{path}: {what} (sensor_combined, sensor_gyro/sensor_accel or their fifo topics); "
                             f"found: {found}")
    rate, name, (t_us, g_frd, a_frd, inst) = max(candidates, key=lambda c: c[0])
    others = ", ".join(f"{n} at {r:.0f} Hz" for r, n, _ in candidates if n != name)
    source = {"topics": name, "instance": int(inst), "rate_hz": round(rate, 2),
              "why": "the IMU source logged at the highest rate" + (f" (also in the log: {others})" if others else ""),
              "converted": "FRD -> FLU (y, z negated), microseconds since boot -> ns"}
    t_ns = t_us.astype(np.int64) * 1000
    gyro = g_frd @ FRD_TO_FLU.T
    accel = a_frd @ FRD_TO_FLU.T

    def attitude(topic: str):
        if topic not in datasets:
            return None
        d = datasets[topic][0].data
        q = np.stack([np.asarray(d[f"q[{i}]"], dtype=np.float64) for i in range(4)], axis=1)
        good = np.isfinite(q).all(axis=1) & (np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-3)
        return _sample_time(d)[good] * 1000, _quat_to_enu_flu(q[good])

    truth = None
    gt = attitude("vehicle_attitude_groundtruth")
    if gt is not None and gt[0].size:
        p = np.full((gt[0].size, 3), np.nan)
        if "vehicle_local_position_groundtruth" in datasets:
            d = datasets["vehicle_local_position_groundtruth"][0].data
            tp = _sample_time(d) * 1000
            p_ned = _vec(d, ("x", "y", "z"))
            p = np.stack([np.interp(gt[0], tp, p_ned[:, i], left=np.nan, right=np.nan) for i in range(3)], axis=1) @ NED_TO_ENU.T
        truth = (gt[0], gt[1], p)
    return UlogContents(t_ns, gyro, accel, source, truth, attitude("vehicle_attitude"), topics, size, end,
                        corrupt, warnings)
