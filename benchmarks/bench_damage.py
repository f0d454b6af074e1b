"""Recovery from damaged logs, as the damage-anywhere issue measured it: logs written by the reference
writers (mcap's for MCAP, rosbags' for ROS 1) with 240 k IMU messages, damaged once each way, read
back by `ingest`; prints the share of the IMU messages recovered and the warnings.

    python benchmarks/bench_damage.py [--formats mcap:zstd mcap:lz4 ros1:none ros1:bz2 ros1:lz4] [--cache DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DAMAGES = ("4 KB zeroed at 80 %", "byte flipped at 70 %", "100 bytes inserted at 30 %", "4 KB zeroed at the start",
           "cut at 60 %")


def damage(data: bytes, kind: str, start: int) -> bytes:
    b = bytearray(data)
    n = len(b)
    if kind == DAMAGES[0]:
        b[int(0.8 * n):int(0.8 * n) + 4096] = bytes(4096)
    elif kind == DAMAGES[1]:
        b[int(0.7 * n)] ^= 0xFF
    elif kind == DAMAGES[2]:
        b[int(0.3 * n):int(0.3 * n)] = bytes(range(100))
    elif kind == DAMAGES[3]:
        b[start:start + 4096] = bytes(4096)
    else:
        del b[int(0.6 * n):]
    return bytes(b)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--formats", nargs="+", default=["mcap:zstd", "mcap:lz4", "ros1:none", "ros1:bz2", "ros1:lz4"])
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "damage")
    args = ap.parse_args()
    import pyarrow.parquet as pq

    from pipeline.errors import FlightfuseError
    from pipeline.formats.ingest import ingest
    from tests.formats.builders import START, write_imu_log

    n = 240_000
    args.cache.mkdir(parents=True, exist_ok=True)
    for spec in args.formats:
        fmt, comp = spec.split(":")
        ext = ".mcap" if fmt == "mcap" else ".bag"
        src = args.cache / f"src_{fmt}_{comp}{ext}"
        if not src.exists():
            write_imu_log(src, fmt, START + np.arange(n, dtype=np.int64) * 5_000_000, compression=comp)
        data = src.read_bytes()
        for kind in DAMAGES:
            log = args.cache / f"damaged{ext}"
            log.write_bytes(damage(data, kind, 8 if fmt == "mcap" else 13))
            warnings: list[str] = []
            try:
                ingest(log, args.cache / "out", warn=warnings.append)
                got = pq.read_table(args.cache / "out" / "imu.parquet").num_rows / n
                print(f"{spec:10s} {kind:28s} {100 * got:6.1f} %  " + "; ".join(w[:100] for w in warnings)[:240])
            except FlightfuseError as exc:
                print(f"{spec:10s} {kind:28s}  error: {exc}")


if __name__ == "__main__":
    main()
