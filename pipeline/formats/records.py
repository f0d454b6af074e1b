"""What every log reader yields: connections, batches of raw messages, and a report of the read.

A reader walks the file once, front to back, and yields :class:`RawBatch` objects: the payloads of
many messages as slices of one buffer (a decompressed chunk, typically), so that consumers can decode
fixed-layout messages in bulk with numpy instead of one Python object per message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np


@numba.njit(cache=True)
def _gather(buffer, start, size):
    out = np.empty((start.shape[0], size), np.uint8)
    for i in range(start.shape[0]):
        s = start[i]
        out[i, :] = buffer[s: s + size]
    return out


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/Imu`` (ROS 1, Dashing-era ROS 2) -> ``sensor_msgs/msg/Imu``."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


@dataclass(frozen=True)
class Connection:
    """A topic as the file declares it."""

    id: int
    topic: str
    msgtype: str  # normalised, with /msg/
    encoding: str  # "cdr" or "ros1"
    msgdef: str = ""
    latched: bool = False


@dataclass
class RawBatch:
    """Messages as slices of ``buffer``: message i is ``buffer[start[i]:start[i] + length[i]]``."""

    conn: np.ndarray  # int, connection id per message
    log_time: np.ndarray  # int64 ns
    start: np.ndarray  # int64 offsets into buffer
    length: np.ndarray  # int64
    buffer: np.ndarray  # uint8

    def __len__(self) -> int:
        return int(self.conn.shape[0])

    def payload(self, i: int) -> memoryview:
        s = int(self.start[i])
        return memoryview(self.buffer)[s: s + int(self.length[i])]

    def select(self, mask: np.ndarray) -> "RawBatch":
        return RawBatch(self.conn[mask], self.log_time[mask], self.start[mask], self.length[mask], self.buffer)

    def rows(self, size: int) -> np.ndarray:
        """All payloads as an (n, size) uint8 matrix; every message must be ``size`` bytes long."""
        return _gather(self.buffer, self.start.astype(np.int64), int(size))


@dataclass
class ReadReport:
    """What a read found wrong or missing, in words and in numbers."""

    path: str
    format: str
    size_bytes: int = 0
    complete_bytes: int = 0  # bytes up to the end of the last complete record
    truncated: bool = False
    indexed: bool = True
    corrupt_chunks: int = 0
    recovered_from_partial_chunk: int = 0
    declared_counts: dict[str, int] | None = None  # topic -> count the file says it holds
    warnings: list[str] = field(default_factory=list)

    def warn(self, text: str) -> None:
        self.warnings.append(text)

    def skipped_region(self, start: int, end: int, how: str) -> None:
        """A damaged region the reader resynchronised past: counted, and said with its byte range."""
        self.corrupt_chunks += 1
        self.warn(f"damaged data from byte {start} to {end} ({end - start} bytes) skipped: read on from the next "
                  f"chunk {how}")

    @property
    def lost_bytes(self) -> int:
        return max(self.size_bytes - self.complete_bytes, 0) if self.truncated else 0


def decompress_chunk(kind: str, data: bytes, partial: bool, container: str) -> bytes:
    """Decompress a chunk of an MCAP ('' / zstd / lz4) or ROS 1 (none / bz2 / lz4) log.

    With ``partial`` the data is the beginning of a cut-off chunk: stream decompressors return what
    its bytes hold (zstd and lz4 block by block, bz2 only whole 900 kB blocks).
    """
    if kind in ("", "none"):
        return data
    if kind == "zstd":
        import zstandard

        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=1 << 31)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data) if partial else lz4.frame.decompress(data)
    if kind == "bz2":
        import bz2

        return bz2.BZ2Decompressor().decompress(data) if partial else bz2.decompress(data)
    from pipeline.errors import LogFormatError

    raise LogFormatError(f"unsupported {container} chunk compression {kind!r}")
