"""What a log holds, read from its index or metadata without decoding messages (``flightfuse inspect``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import LogFormatError


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class LogSummary:
    path: str
    format: str
    start_ns: int
    end_ns: int
    topics: tuple[TopicSummary, ...] = field(default_factory=tuple)

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    def rate_hz(self, topic: TopicSummary) -> float:
        return (topic.count - 1) / self.duration_s if self.duration_s > 0 and topic.count > 1 else 0.0


def detect_format(path: Path) -> str:
    """Container format from the file's magic bytes (not its name)."""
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
    if head.startswith(b"SQLite format 3\x00"):
        return "ros2-db3"
    raise LogFormatError(f"{path}: not a ROS log (MCAP, ROS 1 bag or ROS 2 bag); starts with {head[:12]!r}")


def summarize(path: str | Path) -> LogSummary:
    """Topics, types, counts and time span of a log, from its summary section or index."""
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "mcap":
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except Exception as exc:  # the mcap library raises assorted types on damaged files
                raise LogFormatError(f"{path}: MCAP summary unreadable ({exc})") from None
        if summary is None or summary.statistics is None:
            raise LogFormatError(f"{path}: MCAP file has no summary section (truncated?)")
        stats = summary.statistics
        topics = tuple(
            TopicSummary(ch.topic, summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "",
                         stats.channel_message_counts.get(cid, 0))
            for cid, ch in sorted(summary.channels.items()))
        return LogSummary(str(path), fmt, stats.message_start_time, stats.message_end_time, topics)
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([path]) as reader:
            counts: dict[tuple[str, str], int] = {}
            for c in reader.connections:
                counts[(c.topic, c.msgtype)] = counts.get((c.topic, c.msgtype), 0) + c.msgcount
            topics = tuple(TopicSummary(t, m, n) for (t, m), n in counts.items())
            return LogSummary(str(path), fmt, reader.start_time, reader.end_time, topics)
    except LogFormatError:
        raise
    except Exception as exc:
        raise LogFormatError(f"{path}: cannot read the {fmt} index ({exc})") from None
