"""What a log holds (``flightfuse inspect``): topics, types, counts, rates, gaps and time span.

One streaming pass over the records (no message is decoded), so it works on damaged files too and
reports what the file declares beside what was actually found.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import LogFormatError
from pipeline.formats.ulog import is_ulog


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    msgtype: str
    count: int
    declared: int | None = None
    first_ns: int = 0
    last_ns: int = 0
    rate_hz: float = 0.0
    gaps: int = 0  # intervals longer than 1.5 x the median interval
    largest_gap_s: float = 0.0


@dataclass(frozen=True)
class LogSummary:
    path: str
    format: str
    start_ns: int
    end_ns: int
    topics: tuple[TopicSummary, ...] = ()
    size_bytes: int = 0
    truncated: bool = False
    indexed: bool = True
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) * 1e-9


def detect_format(path: Path) -> str:
    """Container format from the file's magic bytes (not its name)."""
    path = Path(path)
    if not path.exists():
        raise LogFormatError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise LogFormatError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
    with open(path, "rb") as f:
        head = f.read(16)
    if not head:
        raise LogFormatError(f"{path}: the file is empty")
    if head.startswith(b"\x89MCAP0\r\n"):
        return "mcap"
    if head.startswith(b"#ROSBAG V2.0\n"):
        return "ros1"
    if head.startswith(b"#ROSBAG V"):
        raise LogFormatError(f"{path}: ROS bag version {head[9:12].decode(errors='replace')} is not supported (only 2.0)")
    if head.startswith(b"SQLite format 3\x00"):
        return "ros2-db3"
    if head.startswith(b"ULog"):
        if not is_ulog(head):
            raise LogFormatError(f"{path}: a ULog file of an unknown version ({head[:8]!r})")
        return "ulog"
    raise LogFormatError(f"{path}: not a flight log (MCAP, ROS 1 bag, ROS 2 bag or PX4 ULog); it starts with {head[:12]!r}")


def _timing(t: np.ndarray) -> tuple[float, int, float]:
    """Rate [Hz] from the median interval, gaps (intervals over 1.5 of it) and the largest interval [s]."""
    if t.size < 2:
        return 0.0, 0, 0.0
    dt = np.diff(t)
    med = float(np.median(dt))
    if med <= 0:
        return 0.0, 0, float(dt.max() * 1e-9)
    return 1e9 / med, int(np.count_nonzero(dt > 1.5 * med)), float(dt.max() * 1e-9)


def summarize(path: str | Path) -> LogSummary:
    """Scan the log once and summarise every topic."""
    from pipeline.formats.open_log import open_log

    path = Path(path)
    if detect_format(path) == "ulog":
        return _summarize_ulog(path)
    scanner = open_log(path)
    times: dict[int, list[np.ndarray]] = {}
    for batch in scanner.batches():
        for cid in np.unique(batch.conn).tolist():
            times.setdefault(cid, []).append(batch.log_time[batch.conn == cid])
    rep = scanner.report
    declared = rep.declared_counts or {}
    per_topic: dict[tuple[str, str], list[np.ndarray]] = {}
    for cid, conn in scanner.connections.items():
        per_topic.setdefault((conn.topic, conn.msgtype), []).extend(times.get(cid, []))
    topics = []
    for (topic, msgtype), arrs in per_topic.items():
        t = np.sort(np.concatenate(arrs)) if arrs else np.zeros(0, np.int64)
        rate, gaps, largest = _timing(t)
        topics.append(TopicSummary(topic, msgtype, int(t.size), declared.get(topic), int(t[0]) if t.size else 0,
                                   int(t[-1]) if t.size else 0, float(rate), gaps, largest))
    if not topics:
        raise LogFormatError(f"{path}: truncated before any message could be read" if rep.truncated
                             else f"{path}: the log holds no topics")
    starts = [t.first_ns for t in topics if t.count]
    ends = [t.last_ns for t in topics if t.count]
    return LogSummary(str(path), rep.format, min(starts) if starts else 0, max(ends) if ends else 0, tuple(topics),
                      rep.size_bytes, rep.truncated, rep.indexed, tuple(rep.warnings))


def _summarize_ulog(path: Path) -> LogSummary:
    """A ULog's topics (``name[multi_id]``, type ``px4/name``) with counts and rates, as pyulog reads them."""
    from pipeline.formats.ulog import read_ulog_topics

    topics_raw, size, complete, warnings, truncated = read_ulog_topics(path)
    topics = []
    for name, multi_id, t_ns in topics_raw:
        rate, gaps, largest = _timing(t_ns)
        stamped = t_ns[t_ns > 0]  # some topics log a first message stamped 0 (before the clock)
        topics.append(TopicSummary(f"{name}[{multi_id}]", f"px4/{name}", int(t_ns.size), None,
                                   int(stamped[0]) if stamped.size else 0, int(stamped[-1]) if stamped.size else 0,
                                   rate, gaps, largest))
    if not topics:
        raise LogFormatError(f"{path}: the ULog holds no logged topics")
    starts = [t.first_ns for t in topics if t.first_ns]
    ends = [t.last_ns for t in topics if t.last_ns]
    return LogSummary(str(path), "ulog", min(starts) if starts else 0, max(ends) if ends else 0, tuple(topics),
                      size, truncated, True, tuple(warnings))
