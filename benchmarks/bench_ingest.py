"""Ingest speed and memory against the reference readers.

1. IMU extraction (the whole ``ingest`` of a static log: scan, bulk decode, sort, Parquet, hash)
   against merely iterating the raw records with rosbags (ROS 1 bag, ROS 2 sqlite3 and mcap bags)
   and with the mcap library (bare MCAP). Target: at most 1.5x the raw iteration.
2. Peak memory of ingesting a multi-GB image log (raw mono8 frames). Target: < 500 MB.

    python benchmarks/bench_ingest.py [--hours 2] [--image-gb 2] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SIM = """
import sys
from pipeline.sim.simulate import SimConfig, simulate
from pipeline.sim.trajectory import SurveyPlan
kind, dur, path, fmt = sys.argv[1], float(sys.argv[2]), sys.argv[3], sys.argv[4]
if kind == "static":
    cfg = SimConfig(kind="static", duration_s=dur, camera=False, truth=False)
else:
    cfg = SimConfig(kind="flight", duration_s=dur, image_format="raw", texture_px=1024)
simulate(cfg, path, fmt)
"""

RAW_ROSBAGS = """
import sys, time
from pathlib import Path
from rosbags.highlevel import AnyReader
t0 = time.perf_counter(); n = 0
with AnyReader([Path(sys.argv[1])]) as r:
    conns = [c for c in r.connections if c.msgtype == "sensor_msgs/msg/Imu"]
    for _ in r.messages(connections=conns):
        n += 1
print(time.perf_counter() - t0, n)
"""

RAW_MCAP = """
import sys, time
from mcap.reader import make_reader
t0 = time.perf_counter(); n = 0
with open(sys.argv[1], "rb") as f:
    for _ in make_reader(f).iter_messages(topics=["/imu/data"], log_time_order=False):
        n += 1
print(time.perf_counter() - t0, n)
"""

INGEST = """
import sys, time, resource
from pipeline.formats.ingest import ingest
t0 = time.perf_counter()
meta = ingest(sys.argv[1], sys.argv[2])
print(time.perf_counter() - t0, meta["imu"]["count"], resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""

EXTRACT = """
import sys, time
import numpy as np
from pipeline.formats.open_log import open_log
from pipeline.formats.decode import IMU_FIELDS, decode_header_f64
t0 = time.perf_counter()
s = open_log(sys.argv[1]); n = 0
for b in s.batches():
    for cid in np.unique(b.conn).tolist():
        c = s.connections[cid]
        if c.msgtype == "sensor_msgs/msg/Imu":
            n += decode_header_f64(b.select(b.conn == cid), c, IMU_FIELDS)[0].size
print(time.perf_counter() - t0, n)
"""


def py(code: str, *args: str) -> list[str]:
    res = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(res.stderr)
    return res.stdout.split()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--image-gb", type=float, default=2.0)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    dur = args.hours * 3600
    cases = [("ros1", "static.bag", RAW_ROSBAGS), ("ros2-sqlite3", "static_db3", RAW_ROSBAGS),
             ("ros2-mcap", "static_ros2mcap", RAW_ROSBAGS), ("mcap", "static.mcap", RAW_MCAP)]
    py("import pipeline.formats.ingest")  # numba cache warm-up outside the timings
    print(f"IMU extraction, static log {args.hours:g} h at 200 Hz ({int(dur * 200)} messages)")
    print("extract = scan + bulk-decode the IMU (what the raw iteration is compared with); ingest adds sorting,")
    print("clock choice, Parquet writing and the source hash")
    print(f"{'format':14s} {'raw iteration [s]':>18s} {'extract [s]':>12s} {'ratio':>6s} {'ingest [s]':>11s} {'ratio':>6s}"
          f" {'msgs/s (extract)':>17s}")
    results = {}
    for fmt, name, raw_code in cases:
        path = args.cache / f"{args.hours:g}h_{name}"
        if not path.exists():
            py(SIM, "static", str(dur), str(path), fmt)
        t_raw, n_raw = py(raw_code, str(path))
        t_ext, n_ext = py(EXTRACT, str(path))
        with tempfile.TemporaryDirectory() as out:
            t_ing, n_ing, rss = py(INGEST, str(path), out)
        assert int(n_ext) == int(n_raw) == int(n_ing)
        r_ext, r_ing = float(t_ext) / float(t_raw), float(t_ing) / float(t_raw)
        results[fmt] = {"raw_s": float(t_raw), "extract_s": float(t_ext), "ingest_s": float(t_ing),
                        "extract_ratio": r_ext, "ingest_ratio": r_ing, "messages": int(n_ing)}
        print(f"{fmt:14s} {float(t_raw):18.2f} {float(t_ext):12.2f} {r_ext:6.2f} {float(t_ing):11.2f} {r_ing:6.2f}"
              f" {int(n_ext) / float(t_ext):17.0f}")

    # Memory on a multi-GB raw image log: 640x480 mono8 at 20 fps is 6.1 MB/s.
    seconds = max(args.image_gb * 1e9 / (640 * 480 * 20), 120)
    path = args.cache / f"images_{args.image_gb:g}GB.mcap"
    if not path.exists():
        py(SIM, "flight", str(seconds), str(path), "mcap")
    with tempfile.TemporaryDirectory() as out:
        t_ing, n_ing, rss = py(INGEST, str(path), out)
    size_gb = path.stat().st_size / 1e9
    print(f"\nimage log {size_gb:.2f} GB ({seconds:.0f} s of raw 640x480 frames): ingest {float(t_ing):.1f} s, "
          f"peak RSS {float(rss):.0f} MB")
    results["image_log"] = {"size_gb": size_gb, "ingest_s": float(t_ing), "peak_rss_mb": float(rss)}
    print(json.dumps(results))


if __name__ == "__main__":
    main()
