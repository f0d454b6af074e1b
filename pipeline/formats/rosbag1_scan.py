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
KNOWN_OPS = frozenset((OP_MSG_DATA, OP_BAG_HEADER, OP_INDEX_DATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION))
MAX_HEADER = 1 << 16  # a record header is a few fields: anything longer is damage
COMPRESSIONS = (b"none", b"bz2", b"lz4")
RESYNC_BLOCK = 8 << 20
TAIL_SCAN = 4 << 20  # bytes at the end searched for the index's connection records when the header is lost


def _field_hits(block: bytes, op: int) -> list[int]:
    """Offsets in ``block`` of an ``op=<op>`` header field (its u32 length 4 included)."""
    needle = b"\x04\x00\x00\x00op=" + bytes([op])
    hits, i = [], block.find(needle)
    while i >= 0:
        hits.append(i)
        i = block.find(needle, i + 1)
    return hits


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

    def _record_at(self, f, s: int, want_op: int | None = None):
        """(header fields, data length, end) of a plausible record starting at byte ``s``, or None."""
        size = self.report.size_bytes
        f.seek(s)
        raw_hl = f.read(4)
        if len(raw_hl) < 4:
            return None
        hl = struct.unpack("<I", raw_hl)[0]
        if hl < 4 or hl > MAX_HEADER or s + 8 + hl > size:
            return None
        hb = f.read(hl)
        dl = struct.unpack("<I", f.read(4))[0]
        if s + 8 + hl + dl > size:
            return None
        # The header must be whole fields, and name its op.
        o = 0
        while o + 4 <= hl:
            o += 4 + struct.unpack_from("<I", hb, o)[0]
        if o != hl:
            return None
        header = parse_header(hb)
        op = header.get("op", b"\x00")[:1]
        if not op or op[0] not in KNOWN_OPS or (want_op is not None and op[0] != want_op):
            return None
        return header, dl, s + 8 + hl + dl

    def _chunk_ok(self, f, s: int) -> bool:
        """A chunk record at ``s`` whose data decompresses to its declared size and parses whole."""
        rec = self._record_at(f, s, OP_CHUNK)
        if rec is None:
            return False
        header, dl, end = rec
        comp = header.get("compression", b"none")
        if comp not in COMPRESSIONS or "size" not in header:
            return False
        f.seek(end - dl)
        try:
            raw = decompress_chunk(comp.decode(), f.read(dl), False, "ROS 1")
        except Exception:
            return False
        buf = np.frombuffer(raw, dtype=np.uint8)
        return len(raw) == struct.unpack("<I", header["size"])[0] and _walk_chunk(buf, buf.shape[0])[7] == len(raw)

    def _resync(self, f, pos: int) -> int | None:
        """The start of the next chunk record after ``pos`` that decompresses and parses, or None. ROS 1
        has no checksum: an ``op=\x05`` field with a header around it whose fields and lengths are
        sane, and a chunk that decodes, is the resynchronisation point."""
        size = self.report.size_bytes
        at = pos + 1
        while at < size - 8:
            f.seek(at)
            block = f.read(RESYNC_BLOCK + 512)
            for h in _field_hits(block, OP_CHUNK):
                # The op field sits among the header's first few fields: try the starts before it.
                for back in range(4, 200):
                    s = at + h - back
                    if s > pos and self._chunk_ok(f, s):
                        return s
            at += RESYNC_BLOCK
        return None

    def _index_definitions(self, f, index_pos: int) -> None:
        """Connection records from the index section at the end (copies of the chunks' own), so that a
        damaged chunk does not take the definitions with it. Where the bag header (and its index_pos)
        is lost too, the last TAIL_SCAN bytes are searched for them."""
        size = self.report.size_bytes
        starts: list[int] = []
        if len(MAGIC) < index_pos < size:
            s = index_pos
            while True:
                rec = self._record_at(f, s)
                if rec is None:
                    break
                starts.append(s)
                s = rec[2]
        else:
            base = max(len(MAGIC), size - TAIL_SCAN)
            f.seek(base)
            block = f.read(size - base)
            for h in _field_hits(block, OP_CONNECTION):
                for back in range(4, 200):
                    if self._record_at(f, base + h - back, OP_CONNECTION) is not None:
                        starts.append(base + h - back)
                        break
        for s in starts:
            rec = self._record_at(f, s)
            if rec is not None and rec[0].get("op", b"")[:1] == bytes([OP_CONNECTION]) and "conn" in rec[0]:
                f.seek(rec[2] - rec[1])
                data = f.read(rec[1])
                info = parse_header(data)
                # A connection record's data names a type and its md5sum: anything else is bytes that
                # happened to look like a header (inside compressed chunk data).
                if not info.get("type") or not info.get("md5sum") or len(rec[0]["conn"]) != 4:
                    continue
                try:
                    self._on_connection(rec[0], data)
                except (struct.error, KeyError, UnicodeDecodeError):
                    continue

    def _bag_index_pos(self, f) -> int:
        rec = self._record_at(f, len(MAGIC), OP_BAG_HEADER)
        if rec is None:
            return 0
        return struct.unpack("<Q", rec[0].get("index_pos", b"\0" * 8).ljust(8, b"\0")[:8])[0]

    def batches(self) -> Iterator[RawBatch]:
        rep = self.report
        with open(self.path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise LogFormatError(f"{self.path}: not a ROS 1 bag (bad version line)")
            self._index_definitions(f, self._bag_index_pos(f))
            f.seek(len(MAGIC))
            pos = len(MAGIC)
            index_pos = 0
            saw_index = False
            while True:
                raw_hl = f.read(4)
                if len(raw_hl) < 4:
                    rep.truncated = len(raw_hl) > 0 or not saw_index  # an intact bag ends with its index
                    break
                hl = struct.unpack("<I", raw_hl)[0]
                rec = self._record_at(f, pos)
                if rec is None:
                    # A damaged region, or the end of a cut file: read on from the next chunk that
                    # decodes, if there is one.
                    nxt = self._resync(f, pos)
                    if nxt is not None:
                        rep.skipped_region(pos, nxt, "that decodes")
                        f.seek(nxt)
                        pos = nxt
                        continue
                    f.seek(pos + 4)
                    if pos + 8 + hl > rep.size_bytes:
                        rep.truncated = True
                        break
                    header = parse_header(f.read(hl))
                    dl = struct.unpack("<I", f.read(4))[0]
                else:
                    header, dl = rec[0], rec[1]
                    f.seek(pos + 8 + hl)
                op = header.get("op", b"\x00")[0] if header.get("op") else 0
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
                        rbuf = np.frombuffer(raw, dtype=np.uint8)
                        if _walk_chunk(rbuf, rbuf.shape[0])[7] != len(raw):
                            raise ValueError("its records do not parse")  # dropped whole: nothing invented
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
