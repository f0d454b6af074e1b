"""Ingest: any supported log in, one normalised per-flight folder out.

Outputs (all written under temporary names and moved into place only when everything succeeded):
``imu.parquet``, ``frames.parquet`` (row groups, streamed), ``camera.yaml`` (Kalibr camchain form),
``truth.parquet`` (when the log has ground truth) and ``meta.json``.
"""

from __future__ import annotations

import hashlib
import json
import heapq
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.errors import LogFormatError
from pipeline.formats import messages as m
from pipeline.formats.decode import (IMU_FIELDS, compressed_kind, decode_header_f64, deserialize, image_size_from_bytes,
                                     pose_from_message, stamp_ns)
from pipeline.formats.open_log import open_log
from pipeline.formats.summary import detect_format
from pipeline.formats.records import Connection
from pipeline.formats.timeline import StreamingCleaner, choose_clocks, clean_series
from pipeline.formats.tftree import StaticTfTree
from pipeline.tables import IMU_UNITS, TRUTH_UNITS, atomic_path, with_units, write_json, write_table, write_yaml

TRUTH_TYPES = (m.POSE_STAMPED, "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TransformStamped",
               "nav_msgs/msg/Odometry")
IMAGE_TYPES = (m.IMAGE, m.COMPRESSED_IMAGE)
FRAME_SCHEMA = with_units(pa.schema([
    ("t_ns", pa.int64()), ("width", pa.int32()), ("height", pa.int32()), ("encoding", pa.string()),
    ("step", pa.int32()), ("big_endian", pa.bool_()), ("data", pa.binary()),
]), {"t_ns": "ns", "width": "px", "height": "px", "step": "bytes"})
FRAME_ROW_GROUP = 64
REORDER_FRAMES = 32  # frames held back to put slightly out-of-order ones in order


@dataclass(frozen=True)
class TopicChoice:
    imu: Connection
    camera: Connection | None = None
    camera_info: Connection | None = None
    truth: Connection | None = None
    tf_static: tuple[Connection, ...] = ()


def _pick(conns: list[Connection], counts: dict[str, int], types: tuple[str, ...], wanted: str | None,
          what: str) -> Connection | None:
    if wanted:
        hits = [c for c in conns if c.topic == wanted]
        if not hits:
            raise LogFormatError(f"no topic {wanted!r} in the log (topics: {', '.join(sorted({c.topic for c in conns}))})")
        if hits[0].msgtype not in types:
            raise LogFormatError(f"{wanted} is {hits[0].msgtype}, not a {what} type ({', '.join(types)})")
        return hits[0]
    hits = [c for c in conns if c.msgtype in types]
    if not hits:
        return None
    # Several candidates: the busiest one (a raw and a compressed stream of one camera are equal:
    # prefer the compressed one, which is smaller to keep).
    return max(hits, key=lambda c: (counts.get(c.topic, 0), c.msgtype == m.COMPRESSED_IMAGE))


def choose_topics(conns: list[Connection], counts: dict[str, int], imu_topic: str | None = None,
                  camera_topic: str | None = None, truth_topic: str | None = None) -> TopicChoice:
    """Topics by message type; explicit topics override. A log without IMU is an error."""
    imu = _pick(conns, counts, (m.IMU,), imu_topic, "IMU")
    if imu is None:
        found = ", ".join(f"{c.topic} ({c.msgtype})" for c in conns) or "no topics at all"
        raise LogFormatError(f"the log has no sensor_msgs/Imu topic; found: {found}")
    camera = _pick(conns, counts, IMAGE_TYPES, camera_topic, "image")
    info = None
    if camera is not None:
        infos = [c for c in conns if c.msgtype == m.CAMERA_INFO]
        ns = camera.topic.rsplit("/", 2)[0]
        same_ns = [c for c in infos if c.topic.startswith(ns)]
        info = (same_ns or infos or [None])[0]
    truth = _pick(conns, counts, TRUTH_TYPES + (m.TF_MESSAGE,), truth_topic, "ground-truth") if truth_topic else \
        _pick(conns, counts, TRUTH_TYPES, None, "ground-truth")
    tf_static = tuple(c for c in conns if c.msgtype == m.TF_MESSAGE and (c.topic.endswith("tf_static") or c.latched))
    return TopicChoice(imu, camera, info, truth, tf_static)


@dataclass
class _Series:
    stamps: list = field(default_factory=list)
    logs: list = field(default_factory=list)
    values: list = field(default_factory=list)

    def arrays(self, width: int):
        if not self.stamps:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, width))
        return np.concatenate(self.stamps), np.concatenate(self.logs), np.concatenate(self.values)


class _SpillSeries:
    """The IMU series as it is read, spilled to a raw file (one 64-byte record a sample), never all
    in memory: a 24-h log at 400 Hz is 35 M samples. The first chunks stay in memory as well, for the
    clock decision (``stamps`` / ``logs`` as :class:`_Series` has them)."""

    RECORD = np.dtype([("stamp", "<i8"), ("log", "<i8"), ("v", "<f8", (6,))])
    HEAD = 5000

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fh = open(path, "wb")
        self.n = 0
        self.stamps: list = []
        self.logs: list = []

    def append(self, st: np.ndarray, lg: np.ndarray, vals: np.ndarray) -> None:
        rec = np.empty(st.size, self.RECORD)
        rec["stamp"], rec["log"], rec["v"] = st, lg, vals
        self.fh.write(rec.tobytes())
        if self.n < self.HEAD:
            self.stamps.append(np.asarray(st)), self.logs.append(np.asarray(lg))
        self.n += st.size

    def blocks(self, rows: int = 1 << 18):
        """(stamps, logs, values) in recorded order, ``rows`` at a time."""
        self.fh.flush()
        with open(self.path, "rb") as fh:
            while True:
                rec = np.fromfile(fh, self.RECORD, count=rows)
                if rec.size == 0:
                    return
                yield rec["stamp"], rec["log"], rec["v"]

    def close(self) -> None:
        self.fh.close()
        self.path.unlink(missing_ok=True)


def _write_imu(series: _SpillSeries, clock: tuple, path: Path, metadata: dict) -> tuple[dict, np.ndarray]:
    """imu.parquet from the spilled series, block by block (StreamingCleaner), one row group per
    block, through a temporary name. Returns the series' statistics and an every-k-th-sample subset
    of the values (at most ~1 M rows) for the unit check."""
    cleaner = StreamingCleaner(clock)
    for st, lg, _ in series.blocks():
        cleaner.scan(st, lg)
    schema = with_units(pa.schema([("t_ns", pa.int64())] + [(n, pa.float64()) for n in IMU_FIELDS]), IMU_UNITS)
    schema = schema.with_metadata({**(schema.metadata or {}), b"flightfuse": json.dumps(metadata, sort_keys=True).encode()})
    every = max(series.n // 1_000_000, 1)
    sample: list[np.ndarray] = []
    seen = 0
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(tmp, schema, compression="zstd", compression_level=1) as writer:
            for t, v in cleaner.clean(series.blocks()):
                cols = [pa.array(t, pa.int64())] + [pa.array(np.ascontiguousarray(v[:, i])) for i in range(6)]
                writer.write_table(pa.Table.from_arrays(cols, schema=schema))
                first = (-seen) % every
                sample.append(v[first::every].copy())  # a copy: a view would keep every block alive
                seen += t.size
    return cleaner.stats(), (np.concatenate(sample) if sample else np.zeros((0, 6)))


class _FrameSink:
    """Frames to Parquet in row groups, through a small reorder buffer; never all frames in memory."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.writer: pq.ParquetWriter | None = None
        self.heap: list = []
        self.rows: list = []
        self.pending: list = []  # (stamp, log, row) until the clock is chosen
        self.clock: str | None = None
        self.clock_sample: tuple[np.ndarray, np.ndarray] | None = None
        self.offset = 0
        self.last_t: int | None = None
        self.count = 0
        self.out_of_order = 0
        self.duplicates = 0
        self.late_dropped = 0
        self.first_size: tuple[int, int] | None = None
        self.arrival_last: int | None = None
        self.times: list[int] = []

    def add(self, stamp: int, log: int, row: tuple) -> None:
        if self.clock is None:
            self.pending.append((stamp, log, row))
            return
        self._push(stamp, log, row)

    def set_clock(self, clock: str, offset: int) -> None:
        self.clock, self.offset = clock, offset
        for stamp, log, row in self.pending:
            self._push(stamp, log, row)
        self.pending = []

    def _push(self, stamp: int, log: int, row: tuple) -> None:
        t = stamp if (self.clock == "header" and stamp != 0) else (log + self.offset if self.clock == "header" else log)
        if self.arrival_last is not None and t < self.arrival_last:
            self.out_of_order += 1
        self.arrival_last = t
        heapq.heappush(self.heap, (t, self.count, row))
        self.count += 1
        if len(self.heap) > REORDER_FRAMES:
            self._pop()

    def _pop(self) -> None:
        t, _, row = heapq.heappop(self.heap)
        if self.last_t is not None and t < self.last_t:
            self.late_dropped += 1
            return
        if self.last_t is not None and t == self.last_t:
            self.duplicates += 1
            return
        self.last_t = t
        if self.first_size is None:
            self.first_size = (int(row[0]), int(row[1]))
        self.times.append(t)
        self.rows.append((t, *row))
        if len(self.rows) >= FRAME_ROW_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self.rows:
            return
        cols = list(zip(*self.rows))
        table = pa.Table.from_arrays([pa.array(c, type=f.type) for c, f in zip(cols, FRAME_SCHEMA)], schema=FRAME_SCHEMA)
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.path, FRAME_SCHEMA, compression="none")
        self.writer.write_table(table)
        self.rows = []

    def close(self) -> None:
        if self.clock is None:
            self.set_clock("log", 0)
        while self.heap:
            self._pop()
        self._flush()
        if self.writer is not None:
            self.writer.close()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        with open(p, "rb") as f:
            while block := f.read(1 << 22):
                h.update(block)
    return h.hexdigest()


def _camchain_override(path: Path) -> dict:
    import yaml

    doc = yaml.safe_load(Path(path).read_text()) or {}
    cam = doc.get("cam0", doc)
    if not isinstance(cam, dict) or "intrinsics" not in cam:
        raise LogFormatError(f"{path}: not a Kalibr camchain (no cam0.intrinsics)")
    return cam


def ingest(log: str | Path, out_dir: str | Path, imu_topic: str | None = None, camera_topic: str | None = None,
           truth_topic: str | None = None, camchain: str | Path | None = None,
           progress: Callable[[float], None] | None = None, warn: Callable[[str], None] | None = None,
           imu_instance: int | None = None) -> dict:
    """Normalise ``log`` into ``out_dir``; returns the ``meta.json`` content. ``imu_instance``: for a
    PX4 ULog, the raw sensor instance (multi_id) to take instead of the fastest source."""
    log = Path(log)
    out_dir = Path(out_dir)
    warn = warn or (lambda s: None)
    if detect_format(log) == "ulog":
        if imu_topic or camera_topic or truth_topic:
            raise LogFormatError(f"{log}: a ULog has no ROS topics; pick its IMU with --imu-instance")
        fill = lambda tmp: _ingest_ulog(log, tmp, imu_instance, warn)  # noqa: E731
    else:
        if imu_instance is not None:
            raise LogFormatError(f"{log}: --imu-instance is for PX4 ULog files; pick a ROS IMU with --imu-topic")
        scanner = open_log(log)
        fill = lambda tmp: _ingest_into(scanner, log, tmp, imu_topic, camera_topic, truth_topic,  # noqa: E731
                                        camchain, progress, warn)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.ingest.", dir=out_dir.parent))
    try:
        meta = fill(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in ("imu.parquet", "frames.parquet", "camera.yaml", "truth.parquet", PX4_ATTITUDE):
            if (out_dir / name).exists() and not (tmp / name).exists():
                (out_dir / name).unlink()  # a stale output from an earlier ingest of another log
        for p in tmp.iterdir():
            os.replace(p, out_dir / p.name)
        return meta
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _ingest_into(scanner, log: Path, tmp: Path, imu_topic, camera_topic, truth_topic, camchain, progress, warn) -> dict:
    imu = _SpillSeries(tmp / ".imu.spill")
    try:
        return _ingest_series(scanner, log, tmp, imu, imu_topic, camera_topic, truth_topic, camchain, progress, warn)
    finally:
        imu.close()


def _ingest_series(scanner, log: Path, tmp: Path, imu: _SpillSeries, imu_topic, camera_topic, truth_topic, camchain,
                   progress, warn) -> dict:
    truth = _Series()
    frames = _FrameSink(tmp / "frames.parquet")
    counts: dict[int, int] = {}
    undecodable: dict[str, int] = {}
    camera_infos: list = []
    tf_msgs: list = []
    choice: TopicChoice | None = None
    size_total = max(scanner.report.size_bytes, 1)
    seen_bytes = 0
    camera_clock: tuple | None = None
    n_known = -1
    declared0 = dict(scanner.report.declared_counts or {})

    for batch in scanner.batches():
        ids, n_per = np.unique(batch.conn, return_counts=True)
        for cid, n in zip(ids.tolist(), n_per.tolist()):
            counts[cid] = counts.get(cid, 0) + n
        if len(scanner.connections) != n_known:
            # Connections can first appear deep in a file (a ROS 1 chunk, an MCAP chunk): fill the
            # roles still empty, never change one already chosen.
            n_known = len(scanner.connections)
            conn_list = list(scanner.connections.values())
            if choice is None:
                if imu_topic or any(c.msgtype == m.IMU for c in conn_list):
                    choice = choose_topics(conn_list, declared0, imu_topic, camera_topic, truth_topic)
            else:
                choice = _fill_choice(choice, choose_topics(conn_list, declared0, choice.imu.topic, camera_topic,
                                                            truth_topic))
        if choice is None:
            continue
        for cid in ids.tolist():
            conn = scanner.connections.get(cid)
            if conn is None:
                continue
            sel = batch.select(batch.conn == cid)
            if conn.id == choice.imu.id:
                st, lg, vals, bad = decode_header_f64(sel, conn, IMU_FIELDS)
                imu.append(st, lg, vals)
                if bad:
                    undecodable[conn.topic] = undecodable.get(conn.topic, 0) + bad
            elif choice.camera is not None and conn.id == choice.camera.id:
                for i in range(len(sel)):
                    try:
                        msg = deserialize(conn, sel.payload(i))
                    except Exception:
                        undecodable[conn.topic] = undecodable.get(conn.topic, 0) + 1
                        continue
                    frames.add(stamp_ns(msg.header), int(sel.log_time[i]), _frame_row(conn, msg))
            elif choice.camera_info is not None and conn.id == choice.camera_info.id and len(camera_infos) < 3:
                try:
                    camera_infos.append(deserialize(conn, sel.payload(0)))
                except Exception:
                    undecodable[conn.topic] = undecodable.get(conn.topic, 0) + 1
            elif choice.truth is not None and conn.id == choice.truth.id:
                _decode_truth(sel, conn, truth, undecodable)
            elif any(conn.id == c.id for c in choice.tf_static):
                for i in range(len(sel)):
                    try:
                        tf_msgs.append(deserialize(conn, sel.payload(i)))
                    except Exception:
                        undecodable[conn.topic] = undecodable.get(conn.topic, 0) + 1
        if camera_clock is None and choice.camera is not None and frames.pending:
            # Frames stream to disk, so their clock is chosen early, from the first frames and what
            # the other topics show by then (held frames are capped to bound memory).
            n_imu = imu.n
            n_truth = sum(len(x) for x in truth.stamps)
            if len(frames.pending) >= 200 or (len(frames.pending) >= 20 and n_imu >= 2000
                                              and (choice.truth is None or n_truth >= 20)):
                camera_clock = _decide_clocks(imu, frames, truth)["camera"]
                frames.set_clock(camera_clock[0], camera_clock[1])
        seen_bytes += int(batch.buffer.shape[0])
        if progress:
            progress(min(seen_bytes / size_total, 0.99))

    rep = scanner.report
    if choice is None:
        found = ", ".join(f"{c.topic} ({c.msgtype})" for c in scanner.connections.values()) or "no topics at all"
        if not scanner.connections and rep.truncated:
            raise LogFormatError(f"{log}: truncated before any message could be read")
        imus = [c.topic for c in scanner.connections.values() if c.msgtype == m.IMU]
        if imus:
            where = "; ".join(rep.warnings[:2]) or "the messages are missing"
            raise LogFormatError(f"{log}: the IMU topic {imus[0]} is in the log but none of its messages could be "
                                 f"read ({where})")
        raise LogFormatError(f"{log}: the log has no sensor_msgs/Imu topic; found: {found}")
    clocks = _decide_clocks(imu, frames, truth)
    if camera_clock is not None:
        if clocks["camera"][0] != camera_clock[0]:
            rep.warn(f"the camera clock was chosen from the first frames ({camera_clock[0]}); the whole log "
                     f"suggests {clocks['camera'][0]}: {clocks['camera'][2]}")
        clocks["camera"] = camera_clock
    elif frames.pending:
        frames.set_clock(clocks["camera"][0], clocks["camera"][1])

    conns = scanner.connections
    topic_counts = {}
    for cid, n in counts.items():
        if cid in conns:
            topic_counts[conns[cid].topic] = topic_counts.get(conns[cid].topic, 0) + n
    # Never a silent zero: compare with what the file declares.
    declared = rep.declared_counts or {}
    for topic, n_decl in declared.items():
        n_read = topic_counts.get(topic, 0)
        if n_read < n_decl:
            text = f"{topic}: read {n_read} of the {n_decl} messages the file declares"
            if n_read == 0 and topic == choice.imu.topic:
                raise LogFormatError(f"{log}: {text}; nothing could be read")
            rep.warn(text)
    if rep.truncated:
        lost = rep.lost_bytes
        rep.warn(f"the log is truncated (no {'footer' if rep.format.endswith('mcap') else 'index'}; power loss?): "
                 f"read up to byte {rep.complete_bytes} of {rep.size_bytes}"
                 + (f", {lost} bytes of an incomplete record lost" if lost else "")
                 + (f", {rep.recovered_from_partial_chunk} messages recovered from a partly written chunk"
                    if rep.recovered_from_partial_chunk else ""))

    # IMU table, streamed from the spill.
    if imu.n == 0:
        raise LogFormatError(f"{log}: the IMU topic {choice.imu.topic} has no decodable message")
    imu_stats, vals = _write_imu(imu, clocks["imu"], tmp / "imu.parquet",
                                 {"topic": choice.imu.topic, "frame": "body FLU (as recorded)", "clock": clocks["imu"][0]})
    unit_warnings = _unit_sanity(vals)

    # Frames.
    frames.close()
    cam_meta = None
    if choice.camera is not None and frames.times:
        cam_meta = _write_camera_yaml(tmp / "camera.yaml", choice, camera_infos, tf_msgs, camchain, frames)
    elif (tmp / "frames.parquet").exists():
        (tmp / "frames.parquet").unlink()

    # Truth.
    truth_meta = None
    if choice.truth is not None:
        tst, tlg, tvals = truth.arrays(7)
        if tst.size:
            t_truth, tvals, truth_stats = clean_series(tst, tlg, tvals, clocks["truth"])
            names = ("qw", "qx", "qy", "qz", "px", "py", "pz")
            write_table(pa.table({"t_ns": t_truth, **{k: tvals[:, i] for i, k in enumerate(names)}}),
                        tmp / "truth.parquet", TRUTH_UNITS, metadata={"topic": choice.truth.topic})
            truth_meta = {"topic": choice.truth.topic, "type": choice.truth.msgtype, **truth_stats}

    for w in rep.warnings + unit_warnings:
        warn(w)
    meta = {
        "flightfuse_version": __version__,
        "source": {"path": str(log), "sha256": file_sha256(log), "size_bytes": rep.size_bytes},
        "format": rep.format,
        "topics": [{"topic": c.topic, "type": c.msgtype, "encoding": c.encoding, "count": topic_counts.get(c.topic, 0),
                    "declared": declared.get(c.topic)} for c in _unique_topics(conns)],
        "imu": {"topic": choice.imu.topic, "clock": clocks["imu"][0], **imu_stats},
        "camera": None if cam_meta is None else {
            "topic": choice.camera.topic, "type": choice.camera.msgtype, "clock": clocks["camera"][0],
            "frames": len(frames.times), "out_of_order": frames.out_of_order, "duplicates": frames.duplicates,
            "late_dropped": frames.late_dropped, **cam_meta,
            "rate_hz": _rate(np.asarray(frames.times)), "span_ns": [frames.times[0], frames.times[-1]]},
        "truth": truth_meta,
        "undecodable": undecodable,
        "read": {"truncated": rep.truncated, "indexed": rep.indexed, "complete_bytes": rep.complete_bytes,
                 "lost_bytes": rep.lost_bytes, "corrupt_chunks": rep.corrupt_chunks,
                 "recovered_from_partial_chunk": rep.recovered_from_partial_chunk},
        "clocks": {k: {"clock": v[0], "offset_ns": int(v[1]), "why": v[2]} for k, v in clocks.items()},
        "warnings": rep.warnings + unit_warnings,
    }
    write_json(meta, tmp / "meta.json")
    if progress:
        progress(1.0)
    return meta


#: PX4's own attitude estimate (EKF2) from a ULog: a peer estimator, not ground truth.
PX4_ATTITUDE = "px4_attitude.parquet"


def _ingest_ulog(log: Path, tmp: Path, imu_instance: int | None, warn) -> dict:
    """A PX4 ULog into the per-flight folder: imu.parquet, truth.parquet (SITL ground truth),
    px4_attitude.parquet (PX4's estimate) and meta.json, all in FLU / ENU / ns."""
    from pipeline.formats.ulog import read_ulog

    c = read_ulog(log, imu_instance)
    zeros = np.zeros(c.t_ns.size, np.int64)
    t_imu, vals, imu_stats = clean_series(c.t_ns, zeros, np.hstack([c.gyro, c.accel]), ("header", 0, "sample time"))
    write_table(pa.table({"t_ns": t_imu, **{name: vals[:, i] for i, name in enumerate(IMU_FIELDS)}}),
                tmp / "imu.parquet", IMU_UNITS,
                metadata={"topic": c.imu_source["topics"], "frame": "body FLU (converted from PX4's FRD)",
                          "clock": "sample time (microseconds since boot)"})
    truth_meta = None
    if c.truth is not None:
        tt, q, p = c.truth
        t_truth, tv, truth_stats = clean_series(tt, np.zeros(tt.size, np.int64), np.hstack([q, p]),
                                                ("header", 0, "sample time"))
        names = ("qw", "qx", "qy", "qz", "px", "py", "pz")
        write_table(pa.table({"t_ns": t_truth, **{k: tv[:, i] for i, k in enumerate(names)}}), tmp / "truth.parquet",
                    TRUTH_UNITS, metadata={"topic": "vehicle_attitude_groundtruth", "frame": "FLU -> ENU (from FRD -> NED)"})
        truth_meta = {"topic": "vehicle_attitude_groundtruth (+ vehicle_local_position_groundtruth)",
                      "type": "px4/vehicle_attitude_groundtruth", **truth_stats}
    px4_meta = None
    if c.px4_attitude is not None and c.px4_attitude[0].size:
        ta, qa = c.px4_attitude
        t_att, qv, att_stats = clean_series(ta, np.zeros(ta.size, np.int64), qa, ("header", 0, "sample time"))
        write_table(pa.table({"t_ns": t_att, **{k: qv[:, i] for i, k in enumerate(("qw", "qx", "qy", "qz"))}}),
                    tmp / PX4_ATTITUDE, {"t_ns": "ns", "qw": "1", "qx": "1", "qy": "1", "qz": "1"},
                    metadata={"topic": "vehicle_attitude", "frame": "FLU -> ENU (from FRD -> NED)",
                              "note": "PX4's own estimate (EKF2), not ground truth"})
        px4_meta = {"topic": "vehicle_attitude", **att_stats}
    warnings = c.warnings + _unit_sanity(vals)
    for w in warnings:
        warn(w)
    meta = {
        "flightfuse_version": __version__,
        "source": {"path": str(log), "sha256": file_sha256(log), "size_bytes": c.size_bytes},
        "format": "ulog",
        "topics": [{"topic": f"{t.name}[{t.multi_id}]", "type": f"px4/{t.name}", "encoding": "ulog", "count": t.count,
                    "declared": None} for t in c.topics],
        "imu": {"topic": c.imu_source["topics"], "clock": "sample time", "source": c.imu_source, **imu_stats},
        "camera": None,
        "truth": truth_meta,
        "px4_attitude": px4_meta,
        "undecodable": {},
        "read": {"truncated": c.complete_bytes < c.size_bytes and not c.corrupt, "indexed": True,
                 "complete_bytes": c.complete_bytes, "lost_bytes": c.size_bytes - c.complete_bytes if not c.corrupt else 0,
                 "corrupt_chunks": int(c.corrupt), "recovered_from_partial_chunk": 0},
        "clocks": {"imu": {"clock": "sample time", "offset_ns": 0, "why": "PX4 stamps every sample (timestamp_sample "
                                                                          "where logged) on one boot clock"}},
        "conversion": {"body": "FRD -> FLU: y and z negated", "earth": "NED -> ENU: x and y swapped, z negated",
                       "time": "microseconds since boot -> nanoseconds"},
        "warnings": warnings,
    }
    write_json(meta, tmp / "meta.json")
    return meta


def _fill_choice(old: TopicChoice, new: TopicChoice) -> TopicChoice:
    return TopicChoice(
        imu=old.imu,
        camera=old.camera or new.camera,
        camera_info=old.camera_info or new.camera_info,
        truth=old.truth or new.truth,
        tf_static=tuple({c.id: c for c in old.tf_static + new.tf_static}.values()),
    )


def _unique_topics(conns: dict[int, Connection]) -> list[Connection]:
    seen, out = set(), []
    for c in conns.values():
        if c.topic not in seen:
            seen.add(c.topic)
            out.append(c)
    return out


def _rate(t: np.ndarray) -> float:
    if t.size < 2:
        return 0.0
    return float(1e9 / np.median(np.diff(t)))


def _frame_row(conn: Connection, msg) -> tuple:
    if conn.msgtype == m.COMPRESSED_IMAGE:
        data = bytes(msg.data)
        w, h = image_size_from_bytes(data)
        return (w, h, compressed_kind(msg.format, data), 0, False, data)
    return (int(msg.width), int(msg.height), str(msg.encoding), int(msg.step), bool(msg.is_bigendian), bytes(msg.data))


def _decode_truth(sel, conn: Connection, truth: _Series, undecodable: dict) -> None:
    if conn.msgtype == m.POSE_STAMPED:
        st, lg, vals, bad = decode_header_f64(sel, conn, ("qw", "qx", "qy", "qz", "px", "py", "pz"))
        truth.stamps.append(st), truth.logs.append(lg), truth.values.append(vals)
        if bad:
            undecodable[conn.topic] = undecodable.get(conn.topic, 0) + bad
        return
    for i in range(len(sel)):
        try:
            poses = pose_from_message(deserialize(conn, sel.payload(i)), conn.msgtype)
        except Exception:
            undecodable[conn.topic] = undecodable.get(conn.topic, 0) + 1
            continue
        for stamp, pose in poses[:1]:
            truth.stamps.append(np.array([stamp], np.int64))
            truth.logs.append(sel.log_time[i: i + 1])
            truth.values.append(np.array([pose]))


def _decide_clocks(imu: _Series, frames: _FrameSink, truth: _Series) -> dict:
    def first(series: _Series, n: int):
        if not series.stamps:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        st = np.concatenate(series.stamps[:200])[:n]
        lg = np.concatenate(series.logs[:200])[:n]
        return st, lg

    inputs = {"imu": first(imu, 5000)}
    if frames.pending:
        frames.clock_sample = (np.array([p[0] for p in frames.pending], np.int64),
                               np.array([p[1] for p in frames.pending], np.int64))
    if frames.clock_sample is not None:
        inputs["camera"] = frames.clock_sample
    if truth.stamps:
        inputs["truth"] = first(truth, 5000)
    clocks = choose_clocks(inputs)
    clocks.setdefault("camera", ("log", 0, "no camera"))
    clocks.setdefault("truth", clocks["imu"])
    return clocks


def _unit_sanity(vals: np.ndarray) -> list[str]:
    out = []
    gyro = vals[:, :3]
    accel = vals[:, 3:]
    acc_norm = float(np.median(np.linalg.norm(accel, axis=1)))
    if 0.5 < acc_norm < 1.5:
        out.append(f"accelerometer looks like it is in g, not m/s^2 (median |a| = {acc_norm:.3f}); values kept as recorded")
    elif not 5.0 < acc_norm < 15.0:
        out.append(f"accelerometer magnitude is unusual (median |a| = {acc_norm:.3f} m/s^2); check its units")
    p99 = float(np.quantile(np.abs(gyro), 0.99))
    if p99 > 12.0:
        out.append(f"gyro looks like it is in deg/s, not rad/s (99th percentile |w| = {p99:.1f}); values kept as recorded")
    return out


def _write_camera_yaml(path: Path, choice: TopicChoice, infos: list, tf_msgs: list, camchain, frames: _FrameSink) -> dict:
    cam: dict = {"camera_model": "pinhole", "intrinsics": None, "distortion_model": "radtan", "distortion_coeffs": [0.0] * 4,
                 "resolution": None, "rostopic": choice.camera.topic, "T_cam_imu": None, "timeshift_cam_imu": 0.0}
    sources = {}
    if infos:
        info = infos[0]
        K = np.asarray(getattr(info, "k", getattr(info, "K", None)), dtype=float).reshape(3, 3)
        D = [float(x) for x in np.asarray(getattr(info, "d", getattr(info, "D", [])), dtype=float)]
        model = str(info.distortion_model)
        cam["intrinsics"] = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
        if model in ("plumb_bob", "rational_polynomial", "radtan", ""):
            cam["distortion_model"] = "radtan"
            d = (D + [0.0] * 5)[:5]
            cam["distortion_coeffs"] = d[:4] if d[4] == 0.0 else d  # Kalibr radtan has 4; keep k3 if present
        elif model in ("equidistant", "fisheye"):
            cam["distortion_model"] = "equidistant"
            cam["distortion_coeffs"] = (D + [0.0] * 4)[:4]
        else:
            cam["distortion_model"] = model
            cam["distortion_coeffs"] = D
        cam["resolution"] = [int(info.width), int(info.height)]
        sources["intrinsics"] = choice.camera_info.topic
    if tf_msgs:
        tree = StaticTfTree.from_messages(tf_msgs)
        imu_frame = None
        cam_frame = None
        if infos:
            cam_frame = infos[0].header.frame_id.lstrip("/")
        cam_frame = cam_frame or tree.leaf_guess("camera")
        imu_frame = tree.leaf_guess("imu") or "base_link"
        T = tree.transform(cam_frame, imu_frame) if cam_frame else None
        if T is None and cam_frame:
            T = tree.transform(cam_frame, "base_link")
        if T is not None:
            cam["T_cam_imu"] = T.tolist()
            sources["T_cam_imu"] = f"/tf_static {imu_frame} -> {cam_frame}"
    if camchain:
        over = _camchain_override(Path(camchain))
        for key in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution", "T_cam_imu",
                    "timeshift_cam_imu"):
            if key in over:
                cam[key] = over[key]
                sources[key] = str(camchain)
    if cam["resolution"] is None and frames.first_size is not None:
        cam["resolution"] = list(frames.first_size)
    header = ("Kalibr camchain form. T_cam_imu maps IMU coordinates to camera coordinates; "
              "timeshift_cam_imu [s]: t_imu = t_cam + shift.\nSources: "
              + (", ".join(f"{k} from {v}" for k, v in sources.items()) or "none (intrinsics unknown)"))
    write_yaml({"cam0": cam}, path, header=header)
    return {"intrinsics_source": sources.get("intrinsics"), "extrinsics_source": sources.get("T_cam_imu"),
            "has_intrinsics": cam["intrinsics"] is not None, "has_extrinsics": cam["T_cam_imu"] is not None}
