"""Memory and time of the CLI on long static logs, as a user meets them: whole processes under
``/usr/bin/time -v``. For each length (hours, at --rate Hz) it simulates the log once (cached), then
prints wall time and peak RSS of ``flightfuse ingest`` and ``flightfuse allan``, and of a plain
``allantools.oadev`` script on the same six columns and taus (the peer), in the same run.

    python benchmarks/bench_long_logs.py [--hours 3 12 24] [--rate 400] [--cache DIR]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent

PEER = """
import sys, time
import numpy as np, pyarrow.parquet as pq, allantools
t = pq.read_table(sys.argv[1] + "/imu.parquet")
taus = pq.read_table(sys.argv[2] + "/allan.parquet").to_pandas()
rate = float(sys.argv[3])
for name in ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"):
    sensor, axis = name.split("_")
    tau = taus[(taus.sensor == sensor) & (taus.axis == axis)].tau_s.to_numpy()
    allantools.oadev(t.column(name).to_numpy(), rate=rate, data_type="freq", taus=tau)
"""


def timed(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS MB) of a whole process."""
    p = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", p.stderr).group(1)
    parts = [float(x) for x in wall.split(":")]
    secs = parts[-1] + 60 * parts[-2] + (3600 * parts[-3] if len(parts) > 2 else 0)
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1)) / 1024
    return secs, rss


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, nargs="+", default=[3, 12, 24])
    ap.add_argument("--rate", type=float, default=400.0)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "long")
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    ff = str(BIN / "flightfuse")
    print("| log | samples | ingest s / MB | allan s / MB | allantools.oadev s / MB | allan / allantools |")
    print("|---|---|---|---|---|---|")
    for h in args.hours:
        log = args.cache / f"static_{h:g}h_{args.rate:g}hz.mcap"
        if not log.exists():
            subprocess.run([ff, "simulate", "static", str(log), "--duration", str(h * 3600), "--imu-rate",
                            str(args.rate), "--compression", "zstd", "-q"], check=True, capture_output=True)
        flight = args.cache / f"static_{h:g}h"
        ing = timed([ff, "ingest", str(log), "-o", str(flight)])
        cal = timed([ff, "allan", str(flight), "-o", str(flight / "calib")])
        peer = (float("nan"), float("nan"))
        if not args.no_peer:
            script = args.cache / "peer.py"
            script.write_text(PEER)
            peer = timed([sys.executable, str(script), str(flight), str(flight / "calib"), str(args.rate)])
        n = int(h * 3600 * args.rate)
        print(f"| {h:g} h x {args.rate:g} Hz | {n / 1e6:.1f} M | {ing[0]:.1f} / {ing[1]:.0f} | {cal[0]:.1f} / {cal[1]:.0f} "
              f"| {peer[0]:.1f} / {peer[1]:.0f} | {cal[0] / peer[0]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
