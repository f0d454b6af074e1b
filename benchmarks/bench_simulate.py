"""Simulator speed and peak memory on the issue's sizes: a 2-hour 200 Hz static log and a
10-minute 20 fps flight (640x480 JPEG). Each run is a fresh process; peak RSS from getrusage.

    python benchmarks/bench_simulate.py [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, resource, sys, time
from pipeline.sim.simulate import SimConfig, simulate
kind, duration, path = sys.argv[1], float(sys.argv[2]), sys.argv[3]
t0 = time.perf_counter()
truth = simulate(SimConfig(kind=kind, duration_s=duration, camera=(kind == "flight"), truth=(kind == "flight")), path)
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "messages": sum(truth["message_counts"].values())}))
"""


def run(kind: str, duration: float, path: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, kind, str(duration), str(path)], capture_output=True,
                         text=True, check=True)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["size_mb"] = (sum(f.stat().st_size for f in path.rglob("*")) if path.is_dir() else path.stat().st_size) / 1e6
    out["realtime_factor"] = duration / out["wall_s"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="a tenth of the sizes")
    args = ap.parse_args()
    scale = 0.1 if args.quick else 1.0
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="ff-bench-sim-"))
    cases = [("static", 7200 * scale, out_dir / "static.mcap"), ("static", 7200 * scale, out_dir / "static.bag"),
             ("flight", max(600 * scale, 120), out_dir / "flight.mcap")]
    print(f"{'case':28s} {'wall [s]':>9s} {'x realtime':>10s} {'peak RSS [MB]':>14s} {'file [MB]':>10s} {'messages':>9s}")
    for kind, duration, path in cases:
        r = run(kind, duration, path)
        print(f"{kind + ' ' + str(int(duration)) + ' s ' + path.suffix:28s} {r['wall_s']:9.1f} "
              f"{r['realtime_factor']:10.1f} {r['maxrss_mb']:14.0f} {r['size_mb']:10.1f} {r['messages']:9d}")
        path.unlink() if path.is_file() else None


if __name__ == "__main__":
    main()
