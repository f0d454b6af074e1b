"""A 10-minute flight (200 Hz IMU, 20 fps 640x480 JPEG) through every stage (ingest, flow, fuse,
report), timed per stage, against real time. Target: at least 10x faster than real time on 2 cores.

    python benchmarks/bench_pipeline.py [--minutes 10] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench")
    args = ap.parse_args()
    from pipeline.sim.simulate import SimConfig, simulate
    from stages.flight import process_flight

    args.cache.mkdir(parents=True, exist_ok=True)
    log = args.cache / f"flight_{args.minutes:g}min.mcap"
    if not log.exists():  # in a child process, so that its memory does not count below
        import multiprocessing

        cfg = SimConfig(kind="flight", duration_s=args.minutes * 60, seed=5, fps=20, image_format="jpeg")
        p = multiprocessing.get_context("spawn").Process(target=simulate, args=(cfg, log))
        p.start()
        p.join()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        row = process_flight(log, Path(tmp) / "flight")
        total = time.perf_counter() - t0
    real = args.minutes * 60
    stages = {k.removesuffix("_s"): row[k] for k in ("ingest_s", "flow_s", "fuse_s", "report_s") if k in row}
    print(f"{args.minutes:g}-minute flight ({real:.0f} s): all stages {total:.1f} s = {real / total:.1f}x real time")
    for k, v in stages.items():
        print(f"  {k:8s} {v:7.1f} s  {100 * v / total:5.1f} %")
    print(f"  peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print(json.dumps({"total_s": total, "speed_x_real_time": real / total, "stages_s": stages}))


if __name__ == "__main__":
    main()
