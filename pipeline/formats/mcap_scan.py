"""MCAP reader that streams, recovers damaged files, and hands out messages in bulk.

Written here rather than taken from the ``mcap`` library because (1) ``make_reader`` needs the footer
and fails on a file cut by power loss, and its ``NonSeekingReader`` drops a partly written chunk;
here a truncated chunk is decompressed as far as its bytes go and every complete message in it is
kept; a chunk with a bad CRC or that fails to decompress is skipped with a warning; (2) a numba walk
over each decompressed chunk finds all message records at once, so no Python object is made per
message. Tests compare counts and payloads with the ``mcap`` library's reader on intact files.

Format reference: https://mcap.dev/spec (records: opcode u8, length u64, content; little endian).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np

from pipeline.errors import LogFormatError
from pipeline.formats.records import Connection, RawBatch, ReadReport, decompress_chunk, normalize_msgtype

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_STATISTICS, OP_DATA_END = 0x0B, 0x0F
KNOWN_OPS = frozenset(range(0x01, 0x11))  # Header .. DataEnd (MCAP spec: opcodes 0x01-0x10)
COMPRESSIONS = ("", "zstd", "lz4")
RESYNC_BLOCK = 8 << 20  # bytes searched at a time for the next chunk after a damaged region


@numba.njit(cache=True)
def _walk_records(buf, limit):
    """Offsets of the complete records in ``buf[:limit]``: opcode, content start, content length."""
    n_max = limit // 9 + 1
    ops = np.empty(n_max, np.uint8)
    starts = np.empty(n_max, np.int64)
    lens = np.empty(n_max, np.int64)
    pos = 0
    n = 0
    while pos + 9 <= limit:
        ln = np.int64(0)
        for b in range(8):
            ln |= np.int64(buf[pos + 1 + b]) << (8 * b)
        if ln < 0 or pos + 9 + ln > limit:
            break
        ops[n] = buf[pos]
        starts[n] = pos + 9
        lens[n] = ln
        n += 1
        pos += 9 + ln
    return ops[:n], starts[:n], lens[:n], pos


def _u16(b, o):
    return struct.unpack_from("<H", b, o)[0]


def _string(b: memoryview, o: int) -> tuple[str, int]:
    n = struct.unpack_from("<I", b, o)[0]
    return bytes(b[o + 4: o + 4 + n]).decode("utf-8", "replace"), o + 4 + n


def _parse_schema(b: memoryview) -> tuple[int, str, str, bytes]:
    sid = _u16(b, 0)
    name, o = _string(b, 2)
    enc, o = _string(b, o)
    n = struct.unpack_from("<I", b, o)[0]
    return sid, name, enc, bytes(b[o + 4: o + 4 + n])


def _parse_channel(b: memoryview) -> tuple[int, int, str, str, dict[str, str]]:
    cid = _u16(b, 0)
    sid = _u16(b, 2)
    topic, o = _string(b, 4)
    enc, o = _string(b, o)
    meta_len = struct.unpack_from("<I", b, o)[0]
    o += 4
    end = o + meta_len
    meta = {}
    while o < end:
        k, o = _string(b, o)
        v, o = _string(b, o)
        meta[k] = v
    return cid, sid, topic, enc, meta


class McapScanner:
    """One front-to-back pass over an MCAP file (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.report = ReadReport(str(self.path), "mcap", size_bytes=self.path.stat().st_size)
        self.connections: dict[int, Connection] = {}
        self._schemas: dict[int, tuple[str, str, bytes]] = {}

    # -- records -------------------------------------------------------------------------------
    def _on_schema(self, content: memoryview) -> None:
        sid, name, enc, data = _parse_schema(content)
        self._schemas[sid] = (name, enc, data)

    def _on_channel(self, content: memoryview) -> None:
        cid, sid, topic, enc, meta = _parse_channel(content)
        if cid in self.connections:
            return
        name, _, data = self._schemas.get(sid, ("", "", b""))
        encoding = {"cdr": "cdr", "ros1": "ros1"}.get(enc, enc)
        latched = "durability: 1" in meta.get("offered_qos_profiles", "") or meta.get("latching") == "1"
        self.connections[cid] = Connection(cid, topic, normalize_msgtype(name), encoding,
                                           data.decode("utf-8", "replace"), latched)

    def _on_statistics(self, content: memoryview) -> None:
        o = 8 + 2 + 4 + 4 + 4 + 4 + 8 + 8
        n = struct.unpack_from("<I", content, o)[0]
        o += 4
        counts: dict[int, int] = {}
        for _ in range(n // 10):
            cid, cnt = struct.unpack_from("<HQ", content, o)
            counts[cid] = cnt
            o += 10
        self._stat_counts = counts

    def _batch_from_buffer(self, buf: np.ndarray, limit: int) -> tuple[RawBatch | None, int]:
        """Messages among the complete records of ``buf``; handles schema/channel records inline."""
        ops, starts, lens, end = _walk_records(buf, limit)
        other = np.nonzero(ops != OP_MESSAGE)[0]
        mv = memoryview(buf)
        for i in other:
            op = ops[i]
            content = mv[starts[i]: starts[i] + lens[i]]
            if op == OP_SCHEMA:
                self._on_schema(content)
            elif op == OP_CHANNEL:
                self._on_channel(content)
        msg = ops == OP_MESSAGE
        if not msg.any():
            return None, end
        s = starts[msg]
        ln = lens[msg]
        conn = buf[s].astype(np.int64) | (buf[s + 1].astype(np.int64) << 8)
        lt = np.zeros(s.shape[0], dtype=np.int64)
        for b in range(8):
            lt |= buf[s + 6 + b].astype(np.int64) << (8 * b)
        return RawBatch(conn, lt, s + 22, ln - 22, buf), end

    def _summary_definitions(self, f) -> None:
        """Schemas and channels from the summary section (copies of those in the data section), so
        that a damaged first chunk does not take the definitions with it. Needs an intact footer."""
        size = self.report.size_bytes
        if size < 8 + 37 + 8:
            return
        f.seek(size - 37)
        tail = f.read(37)
        if tail[29:] != MAGIC or tail[0] != OP_FOOTER:
            return
        summary_start = struct.unpack_from("<Q", tail, 9)[0]
        if not 8 < summary_start < size - 37:
            return
        f.seek(summary_start)
        buf = np.frombuffer(f.read(size - 37 - summary_start), dtype=np.uint8)
        ops, starts, lens, _ = _walk_records(buf, buf.shape[0])
        mv = memoryview(buf)
        for op, s, ln in zip(ops.tolist(), starts.tolist(), lens.tolist()):
            try:
                if op == OP_SCHEMA:
                    self._on_schema(mv[s: s + ln])
                elif op == OP_CHANNEL:
                    self._on_channel(mv[s: s + ln])
            except (struct.error, UnicodeDecodeError):
                continue

    def _chunk_at(self, f, at: int) -> tuple[int, bytes] | None:
        """(length, content) when a valid chunk record starts at byte ``at``: a plausible header, a
        known compression, and records that decompress to the declared size and CRC."""
        size = self.report.size_bytes
        f.seek(at)
        head = f.read(9 + 28 + 4 + 16)
        if len(head) < 9 + 32 or head[0] != OP_CHUNK:
            return None
        ln = struct.unpack_from("<Q", head, 1)[0]
        start, end, usize, crc = struct.unpack_from("<QQQI", head, 9)
        clen = struct.unpack_from("<I", head, 9 + 28)[0]
        if ln < 40 or at + 9 + ln > size or end < start or clen > 16 or usize > (1 << 34):
            return None
        try:
            comp = head[9 + 32: 9 + 32 + clen].decode("ascii")
        except UnicodeDecodeError:
            return None
        if comp not in COMPRESSIONS:
            return None
        f.seek(at + 9)
        content = f.read(ln)
        mv = memoryview(content)
        o = 28 + 4 + clen
        rlen = struct.unpack_from("<Q", mv, o)[0]
        if o + 8 + rlen != ln:
            return None
        try:
            raw = decompress_chunk(comp, bytes(mv[o + 8:]), False, "MCAP")
        except Exception:
            return None
        if len(raw) != usize or (crc and zlib.crc32(raw) != crc):
            return None
        if not crc:  # no CRC written: the records must tile the decompressed bytes exactly
            buf = np.frombuffer(raw, dtype=np.uint8)
            if _walk_records(buf, buf.shape[0])[3] != buf.shape[0]:
                return None
        return ln, content

    def _resync(self, f, pos: int) -> int | None:
        """The start of the next valid chunk after byte ``pos`` (a damaged region), or None."""
        size = self.report.size_bytes
        at = pos + 1
        while at < size - 9:
            f.seek(at)
            block = f.read(RESYNC_BLOCK + 64)
            i = block.find(bytes([OP_CHUNK]))
            while i >= 0:
                if self._chunk_at(f, at + i) is not None:
                    return at + i
                i = block.find(bytes([OP_CHUNK]), i + 1)
            at += RESYNC_BLOCK
        return None

    def batches(self) -> Iterator[RawBatch]:
        """Yield message batches in file order; fills ``self.report`` as it goes."""
        rep = self.report
        self._stat_counts: dict[int, int] | None = None
        with open(self.path, "rb") as f:
            if f.read(8) != MAGIC:
                raise LogFormatError(f"{self.path}: not an MCAP file (bad magic)")
            self._summary_definitions(f)
            f.seek(8)
            pos = 8
            pending = bytearray()  # consecutive top-level records of an unchunked file
            in_data = True
            saw_footer = False
            while True:
                head = f.read(9)
                if len(head) < 9:
                    break
                op = head[0]
                ln = struct.unpack_from("<Q", head, 1)[0]
                if op == OP_FOOTER:
                    saw_footer = True
                    rep.complete_bytes = rep.size_bytes
                    break
                if op not in KNOWN_OPS or pos + 9 + ln > rep.size_bytes:
                    # A damaged region (an unknown opcode, a length past the end) or the end of a cut
                    # file: read on from the next chunk that checks out, if there is one.
                    nxt = self._resync(f, pos) if in_data else None
                    if nxt is not None:
                        rep.skipped_region(pos, nxt, "whose CRC checks")
                        f.seek(nxt)
                        pos = nxt
                        continue
                    f.seek(pos + 9)
                    if op == OP_CHUNK and in_data:
                        batch = self._partial_chunk(f.read())
                        if batch is not None:
                            yield batch
                    break
                if op == OP_CHUNK:
                    content = f.read(ln)
                    if pending:
                        yield from self._flush_pending(pending)
                    batch = self._chunk(content, pos)
                    if batch is not None:
                        yield batch
                elif op in (OP_MESSAGE, OP_SCHEMA, OP_CHANNEL):
                    content = f.read(ln)
                    if op == OP_MESSAGE and in_data:
                        pending += head + content
                        if len(pending) > (8 << 20):
                            yield from self._flush_pending(pending)
                    elif op == OP_SCHEMA:
                        self._on_schema(memoryview(content))
                    elif op == OP_CHANNEL:
                        self._on_channel(memoryview(content))
                elif op == OP_STATISTICS:
                    self._on_statistics(memoryview(f.read(ln)))
                else:
                    if op == OP_DATA_END:
                        in_data = False
                    f.seek(ln, 1)
                pos += 9 + ln
                rep.complete_bytes = pos
            if pending:
                yield from self._flush_pending(pending)
            rep.truncated = not saw_footer
        if self._stat_counts is not None:
            declared: dict[str, int] = {}
            for cid, cnt in self._stat_counts.items():
                conn = self.connections.get(cid)
                if conn is not None:
                    declared[conn.topic] = declared.get(conn.topic, 0) + cnt
            rep.declared_counts = declared
        else:
            rep.indexed = False

    def _flush_pending(self, pending: bytearray) -> Iterator[RawBatch]:
        buf = np.frombuffer(bytes(pending), dtype=np.uint8)
        pending.clear()
        batch, _ = self._batch_from_buffer(buf, buf.shape[0])
        if batch is not None:
            yield batch

    def _chunk(self, content: bytes, pos: int = 0) -> RawBatch | None:
        mv = memoryview(content)
        try:
            start, end, usize, crc = struct.unpack_from("<QQQI", mv, 0)
            comp, o = _string(mv, 28)
            rlen = struct.unpack_from("<Q", mv, o)[0]
        except struct.error:
            start = end = 0
            comp, rlen, o = "?", 0, 0
        data = bytes(mv[o + 8: o + 8 + rlen])
        try:
            if comp not in COMPRESSIONS:
                raise ValueError(f"unknown compression {comp[:16]!r}")
            raw = decompress_chunk(comp, data, False, "MCAP")
            if crc and zlib.crc32(raw) != crc:
                raise ValueError("CRC mismatch")
            if len(raw) != usize:
                raise ValueError(f"size {len(raw)} != {usize}")
            buf = np.frombuffer(raw, dtype=np.uint8)
            if _walk_records(buf, buf.shape[0])[3] != buf.shape[0]:
                raise ValueError("its records do not parse")  # dropped whole: nothing is invented
        except LogFormatError:
            raise
        except Exception as exc:
            self.report.corrupt_chunks += 1
            self.report.warn(f"skipped a corrupt chunk at byte {pos} ({comp or 'uncompressed'}, {exc}) covering "
                             f"{(end - start) * 1e-9:.3f} s of messages")
            return None
        batch, _ = self._batch_from_buffer(buf, buf.shape[0])
        return batch

    def _partial_chunk(self, content: bytes) -> RawBatch | None:
        """Decode what a chunk cut short by the end of the file still holds."""
        if len(content) < 40:
            return None
        mv = memoryview(content)
        comp, o = _string(mv, 28)
        data = bytes(mv[o + 8:])
        try:
            raw = decompress_chunk(comp, data, True, "MCAP")
        except Exception:
            return None
        buf = np.frombuffer(raw, dtype=np.uint8)
        batch, _ = self._batch_from_buffer(buf, buf.shape[0])
        if batch is not None:
            self.report.recovered_from_partial_chunk += len(batch)
        return batch
