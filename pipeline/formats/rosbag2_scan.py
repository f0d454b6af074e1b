"""ROS 2 bags: a directory with ``metadata.yaml`` and sqlite3 or mcap storage files, or a bare ``.db3``.

The storage is read directly (sqlite3 from the standard library; mcap through :mod:`mcap_scan`),
not through rosbags' Reader: that Reader can yield zero messages when the QoS strings in
``metadata.yaml`` differ from the storage file's, and refuses a damaged database. What was read is
always compared with the counts ``metadata.yaml`` declares. A damaged database is read range by
range and the unreadable rows are counted, not fatal.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import LogFormatError
from pipeline.formats.mcap_scan import McapScanner
from pipeline.formats.records import Connection, RawBatch, ReadReport, normalize_msgtype

BLOCK_ROWS = 5000


def read_metadata(bag_dir: Path) -> dict:
    try:
        doc = yaml.safe_load((bag_dir / "metadata.yaml").read_text())
        return doc["rosbag2_bagfile_information"]
    except Exception as exc:
        raise LogFormatError(f"{bag_dir}/metadata.yaml is not ROS 2 bag metadata ({exc})") from None


class Db3Scanner:
    """Messages of one ROS 2 sqlite3 storage file, in id (write) order, in blocks."""

    def __init__(self, path: str | Path, report: ReadReport | None = None) -> None:
        self.path = Path(path)
        self.report = report or ReadReport(str(self.path), "ros2-db3", size_bytes=self.path.stat().st_size)
        self.connections: dict[int, Connection] = {}
        try:
            self._db = sqlite3.connect(f"file:{self.path}?mode=ro&immutable=1", uri=True)
            rows = self._db.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
        except sqlite3.DatabaseError as exc:
            raise LogFormatError(f"{self.path}: not a readable ROS 2 sqlite3 bag ({exc})") from None
        for tid, name, typ, fmt in rows:
            self.connections[tid] = Connection(tid, name, normalize_msgtype(typ), "cdr" if fmt == "cdr" else fmt)

    def _max_id(self) -> int:
        try:
            return int(self._db.execute("SELECT max(id) FROM messages").fetchone()[0] or 0)
        except sqlite3.DatabaseError:
            return -1

    def _rows(self, lo: int, hi: int) -> list[tuple[int, list[tuple[int, bytes]]]]:
        # One query per topic: rows of (timestamp, data) pairs cost the sqlite3 module noticeably less
        # than (topic_id, timestamp, data) triples, and the topic id is then known for the whole list.
        out = []
        for tid in self._topic_ids:
            rows = self._db.execute("SELECT timestamp, data FROM messages WHERE topic_id = ? AND id >= ? AND id < ? "
                                    "ORDER BY id", (tid, lo, hi)).fetchall()
            if rows:
                out.append((tid, rows))
        return out

    def batches(self, topic_ids: set[int] | None = None) -> Iterator[RawBatch]:
        """Blocks of messages of ``topic_ids`` (default: every topic); within a block, grouped by topic
        in write order."""
        rep = self.report
        self._topic_ids = sorted(self.connections if topic_ids is None else topic_ids)
        max_id = self._max_id()
        damaged = max_id < 0
        if damaged:
            max_id = 1 << 40
        lo, lost, failures = 1, 0, 0
        while lo <= max_id:
            hi = lo + BLOCK_ROWS
            try:
                rows = self._rows(lo, hi)
                failures = 0
            except sqlite3.DatabaseError:
                rows = []
                damaged = True
                for sub in range(lo, hi, 100):  # narrow the damage down to blocks of 100 rows
                    try:
                        rows.extend(self._rows(sub, sub + 100))
                    except sqlite3.DatabaseError:
                        lost += 100
                failures += 1
                if failures > 20 and max_id == 1 << 40:
                    break
            if rows:
                yield self._to_batch(rows)
            elif max_id == 1 << 40 and failures == 0:
                break  # past the end of a damaged table whose size is unknown
            lo = hi
        if damaged:
            rep.truncated = True
            rep.warn(f"the sqlite3 database is damaged; about {lost} rows could not be read")

    @staticmethod
    def _to_batch(groups) -> RawBatch:
        n = sum(len(rows) for _, rows in groups)
        if n == 0:
            empty = np.zeros(0, np.int64)
            return RawBatch(empty, empty, empty, empty, np.zeros(0, np.uint8))
        conn = np.concatenate([np.full(len(rows), tid, np.int64) for tid, rows in groups])
        times = np.fromiter((r[0] for _, rows in groups for r in rows), np.int64, count=n)
        datas = [r[1] for _, rows in groups for r in rows]
        lens = np.fromiter(map(len, datas), dtype=np.int64, count=n)
        starts = np.zeros(n, dtype=np.int64)
        np.cumsum(lens[:-1], out=starts[1:])
        return RawBatch(conn, times, starts, lens, np.frombuffer(b"".join(datas), dtype=np.uint8))

    def close(self) -> None:
        self._db.close()


class Rosbag2Scanner:
    """A ROS 2 bag directory (sqlite3 or mcap storage, one or more files) or a bare ``.db3``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self.meta = read_metadata(self.path)
            files = [self.path / rel for rel in self.meta.get("relative_file_paths", [])]
            if not files:
                files = sorted(self.path.glob("*.db3")) + sorted(self.path.glob("*.mcap"))
            self.files = files
            size = sum(p.stat().st_size for p in files if p.exists())
            fmt = "ros2-" + str(self.meta.get("storage_identifier", "sqlite3"))
        else:
            self.meta = None
            self.files = [self.path]
            size = self.path.stat().st_size
            fmt = "ros2-db3"
        self.report = ReadReport(str(self.path), fmt, size_bytes=size)
        self.connections: dict[int, Connection] = {}

    def batches(self) -> Iterator[RawBatch]:
        rep = self.report
        missing = [p.name for p in self.files if not p.exists()]
        if missing:
            rep.warn(f"storage files listed in metadata.yaml are missing: {', '.join(missing)}")
        topic_key: dict[tuple[str, str], int] = {}
        for path in self.files:
            if not path.exists():
                continue
            scanner = McapScanner(path) if path.suffix == ".mcap" else Db3Scanner(path)
            local_map: dict[int, int] = {}
            for batch in scanner.batches():
                # Connection ids are per file: map them onto ids unique across the bag.
                for cid, conn in scanner.connections.items():
                    if cid not in local_map:
                        key = (conn.topic, conn.msgtype)
                        gid = topic_key.setdefault(key, len(topic_key))
                        local_map[cid] = gid
                        self.connections.setdefault(gid, Connection(gid, conn.topic, conn.msgtype, conn.encoding,
                                                                    conn.msgdef, conn.latched))
                lut = np.full(max(local_map) + 1, -1, dtype=np.int64)
                for a, b in local_map.items():
                    lut[a] = b
                batch.conn = lut[batch.conn]
                yield batch
            srep = scanner.report
            rep.truncated |= srep.truncated
            rep.corrupt_chunks += srep.corrupt_chunks
            rep.recovered_from_partial_chunk += srep.recovered_from_partial_chunk
            rep.warnings.extend(f"{path.name}: {w}" for w in srep.warnings)
            rep.complete_bytes += srep.complete_bytes if srep.truncated else path.stat().st_size
            if isinstance(scanner, Db3Scanner):
                scanner.close()
        if self.meta is not None:
            declared: dict[str, int] = {}
            for entry in self.meta.get("topics_with_message_count", []):
                name = entry["topic_metadata"]["name"]
                declared[name] = declared.get(name, 0) + int(entry.get("message_count", 0))
            rep.declared_counts = declared
        else:
            rep.indexed = False
