"""Flow speed as a user meets it: the whole `flightfuse flow` process (start-up, reading, tracking,
fitting, writing; its quality plot is the report's since session 16) against the plain OpenCV loop as a process of its own (decode +
goodFeaturesToTrack + calcOpticalFlowPyrLK every frame), both pinned to one core, alternating so
that both see the machine's same moments; wall time and peak RSS from /usr/bin/time -v.

    python benchmarks/bench_flow_process.py [FLIGHT_DIR] [--runs 2]   (default: data/flights/flight)

Each run gets a fresh folder with the flight's inputs linked (the flow stage writes its outputs there).
This VM's speed swings by up to 40 % within minutes (the plain loop alone took 38-55 s in one series),
so after the runs the ratio of the medians and of the best runs (timeit's rule: the least disturbed
run is the closest to the code's own cost) are printed as well.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PLAIN_LOOP = """
import sys
import cv2
import numpy as np
import pyarrow.parquet as pq
cv2.setNumThreads(1)
pf = pq.ParquetFile(sys.argv[1], pre_buffer=False)
prev = None
for batch in pf.iter_batches(batch_size=64, columns=["data"]):
    for data in batch.column(0).to_pylist():
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        if prev is not None:
            p0 = cv2.goodFeaturesToTrack(prev, 200, 0.01, 10)
            if p0 is not None:
                cv2.calcOpticalFlowPyrLK(prev, img, p0, None)
        prev = img
"""


def timed(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS [MB] of a command pinned to one core."""
    res = subprocess.run(["/usr/bin/time", "-v", "taskset", "-c", "0", *cmd], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed: {res.stderr.strip().splitlines()[-1]}")
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", res.stderr).group(1)
    parts = [float(p) for p in wall.split(":")]
    seconds = sum(p * 60 ** i for i, p in enumerate(reversed(parts)))
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr).group(1)) / 1024
    return seconds, rss


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("flight", nargs="?", type=Path, default=Path("data/flights/flight"))
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    exe = str(Path(sys.executable).with_name("flightfuse"))
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "plain_loop.py"
        script.write_text(PLAIN_LOOP)
        times = []
        for k in range(args.runs):
            work = Path(tmp) / f"flight{k}"
            work.mkdir()
            for name in ("camera.yaml", "imu.parquet", "meta.json", "frames.parquet"):
                (work / name).symlink_to((args.flight / name).resolve())
            ours, ours_mb = timed([exe, "flow", str(work), "-q"])
            plain, plain_mb = timed([sys.executable, str(script), str(args.flight / "frames.parquet")])
            print(f"run {k + 1}: flightfuse flow {ours:.1f} s / {ours_mb:.0f} MB, plain loop {plain:.1f} s / "
                  f"{plain_mb:.0f} MB: {plain / ours:.2f}x", flush=True)
            times.append((ours, plain))
            shutil.rmtree(work)
        ours_t, plain_t = (sorted(x) for x in zip(*times))
        med = lambda v: 0.5 * (v[(len(v) - 1) // 2] + v[len(v) // 2])  # noqa: E731
        print(f"median: flightfuse flow {med(ours_t):.1f} s, plain loop {med(plain_t):.1f} s: {med(plain_t) / med(ours_t):.2f}x; "
              f"best: {ours_t[0]:.1f} s, {plain_t[0]:.1f} s: {plain_t[0] / ours_t[0]:.2f}x; per run "
              f"{min(p / o for o, p in times):.2f}-{max(p / o for o, p in times):.2f}x")


if __name__ == "__main__":
    main()
