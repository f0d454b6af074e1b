"""ROS 1 bag (format 2.0) reader that streams chunk by chunk and recovers damaged bags.

Written here rather than taken from rosbags because rosbags refuses truncated or unindexed bags
("Bag index looks damaged", "Bag is not indexed, reindex before reading") and has no recovery mode.
This reader never needs the index: it walks the records from the start, decompresses each chunk
(none, bz2, lz4), and finds every message record of a chunk in one numba pass. A chunk cut short by
the end of the file is decompressed as far as it goes (lz4 and uncompressed chunks give back every
complete message; bz2 only whole 900 kB blocks). Tests compare with rosbags on intact bags.

Format reference: http://wiki.ros.org/Bags/Format/2.0 (records: u32 header length, header fields
``name=value`` each with a u32 length, u32 data length, data).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np

from pipeline.errors import LogFormatError
from pipeline.formats.records import Connection, RawBatch, ReadReport, decompress_chunk, normalize_msgtype

MAGIC = b"#ROSBAG V2.0\n"
OP_MSG_DATA, OP_BAG_HEADER, OP_INDEX_DATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07


def parse_header(b: bytes | memoryview) -> dict[str, bytes]:
    fields = {}
    o = 0
    n = len(b)
    while o + 4 <= n:
        ln = struct.unpack_from("<I", b, o)[0]
        o += 4
        item = bytes(b[o: o + ln])
        o += ln
        k, _, v = item.partition(b"=")
        fields[k.decode("ascii", "replace")] = v
    return fields


@numba.njit(cache=True)
def _u32(buf, o):
    return np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8) | (np.int64(buf[o + 2]) << 16) | (np.int64(buf[o + 3]) << 24)


@numba.njit(cache=True)
def _walk_chunk(buf, limit):
    """Every complete record in a decompressed chunk: op, conn, time [ns], data offset, data length."""
    n_max = limit // 8 + 1
    ops = np.zeros(n_max, np.uint8)
    conns = np.full(n_max, -1, np.int64)
    times = np.zeros(n_max, np.int64)
    hstart = np.zeros(n_max, np.int64)
    hlen = np.zeros(n_max, np.int64)
    dstart = np.zeros(n_max, np.int64)
    dlen = np.zeros(n_max, np.int64)
    pos = 0
    n = 0
    while pos + 4 <= limit:
        hl = _u32(buf, pos)
        if pos + 4 + hl + 4 > limit:
            break
        dl = _u32(buf, pos + 4 + hl)
        if pos + 8 + hl + dl > limit:
            break
        o = pos + 4
        end = o + hl
        while o + 4 <= end:
            fl = _u32(buf, o)
            f = o + 4
            # field names we need: "op", "conn", "time"
            if fl >= 4 and buf[f] == 111 and buf[f + 1] == 112 and buf[f + 2] == 61:  # op=
                ops[n] = buf[f + 3]
            elif fl >= 9 and buf[f] == 99 and buf[f + 1] == 111 and buf[f + 2] == 110 and buf[f + 3] == 110 and buf[f + 4] == 61:
                conns[n] = _u32(buf, f + 5)
            elif fl >= 13 and buf[f] == 116 and buf[f + 1] == 105 and buf[f + 2] == 109 and buf[f + 3] == 101 and buf[f + 4] == 61:
                times[n] = _u32(buf, f + 5) * np.int64(1_000_000_000) + _u32(buf, f + 9)
            o = f + fl
        hstart[n] = pos + 4
        hlen[n] = hl
        dstart[n] = pos + 8 + hl
        dlen[n] = dl
        n += 1
        pos += 8 + hl + dl
    return ops[:n], conns[:n], times[:n], hstart[:n], hlen[:n], dstart[:n], dlen[:n], pos


class Rosbag1Scanner:
    """One front-to-back pass over a ROS 1 bag (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.report = ReadReport(str(self.path), "ros1", size_bytes=self.path.stat().st_size)
        self.connections: dict[int, Connection] = {}
        self._declared: dict[int, int] = {}

    def _on_connection(self, header: dict[str, bytes], data: bytes | memoryview) -> None:
        cid = struct.unpack("<I", header["conn"])[0]
        if cid in self.connections:
            return
        info = parse_header(data)
        topic = header.get("topic", info.get("topic", b"")).decode("utf-8", "replace")
        self.connections[cid] = Connection(
            cid, topic, normalize_msgtype(info.get("type", b"").decode("utf-8", "replace")), "ros1",
            info.get("message_definition", b"").decode("utf-8", "replace"), info.get("latching", b"0") == b"1")

    def _records_in(self, raw: bytes) -> RawBatch | None:
        buf = np.frombuffer(raw, dtype=np.uint8)
        ops, conns, times, hs, hl, ds, dl, _ = _walk_chunk(buf, buf.shape[0])
        mv = memoryview(raw)
        for i in np.nonzero(ops == OP_CONNECTION)[0]:
            self._on_connection(parse_header(mv[hs[i]: hs[i] + hl[i]]), mv[ds[i]: ds[i] + dl[i]])
        msg = ops == OP_MSG_DATA
        if not msg.any():
            return None
        return RawBatch(conns[msg], times[msg], ds[msg], dl[msg], buf)

    def batches(self) -> Iterator[RawBatch]:
        rep = self.report
        with open(self.path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise LogFormatError(f"{self.path}: not a ROS 1 bag (bad version line)")
            pos = len(MAGIC)
            index_pos = 0
            saw_index = False
            while True:
                raw_hl = f.read(4)
                if len(raw_hl) < 4:
                    rep.truncated = len(raw_hl) > 0 or not saw_index  # an intact bag ends with its index
                    break
                hl = struct.unpack("<I", raw_hl)[0]
                if pos + 8 + hl > rep.size_bytes:
                    rep.truncated = True
                    break
                header = parse_header(f.read(hl))
                dl = struct.unpack("<I", f.read(4))[0]
                op = header.get("op", b"\x00")[0]
                end = pos + 8 + hl + dl
                if end > rep.size_bytes:
                    rep.truncated = True
                    if op == OP_CHUNK:
                        comp = header.get("compression", b"none").decode()
                        try:
                            raw = decompress_chunk(comp, f.read(), True, "ROS 1")
                        except Exception:
                            raw = b""
                        batch = self._records_in(raw)
                        if batch is not None:
                            rep.recovered_from_partial_chunk += len(batch)
                            yield batch
                    break
                if op == OP_BAG_HEADER:
                    index_pos = struct.unpack("<Q", header.get("index_pos", b"\0" * 8))[0]
                    f.seek(dl, 1)
                elif op == OP_CHUNK:
                    comp = header.get("compression", b"none").decode()
                    size = struct.unpack("<I", header.get("size", b"\0\0\0\0"))[0]
                    data = f.read(dl)
                    try:
                        raw = decompress_chunk(comp, data, False, "ROS 1")
                        if len(raw) != size:
                            raise ValueError(f"size {len(raw)} != {size}")
                    except LogFormatError:
                        raise
                    except Exception as exc:
                        rep.corrupt_chunks += 1
                        rep.warn(f"skipped a corrupt {comp} chunk at byte {pos} ({exc})")
                    else:
                        batch = self._records_in(raw)
                        if batch is not None:
                            yield batch
                elif op == OP_CONNECTION:
                    self._on_connection(header, f.read(dl))
                elif op == OP_CHUNK_INFO:
                    saw_index = True
                    data = f.read(dl)
                    for k in range(0, len(data) - 7, 8):
                        cid, cnt = struct.unpack_from("<II", data, k)
                        self._declared[cid] = self._declared.get(cid, 0) + cnt
                elif op == OP_MSG_DATA:  # messages outside chunks (very old writers)
                    data = f.read(dl)
                    cid = struct.unpack("<I", header["conn"])[0]
                    sec, nsec = struct.unpack("<II", header["time"])
                    buf = np.frombuffer(data, np.uint8)
                    yield RawBatch(np.array([cid]), np.array([sec * 1_000_000_000 + nsec], np.int64),
                                   np.array([0]), np.array([len(data)]), buf)
                else:
                    f.seek(dl, 1)
                pos = end
                rep.complete_bytes = pos
        rep.indexed = bool(index_pos) and bool(self._declared)
        if rep.indexed:
            declared: dict[str, int] = {}
            for cid, cnt in self._declared.items():
                conn = self.connections.get(cid)
                if conn is not None:
                    declared[conn.topic] = declared.get(conn.topic, 0) + cnt
            rep.declared_counts = declared
        if rep.truncated:
            rep.complete_bytes = min(rep.complete_bytes, rep.size_bytes)
