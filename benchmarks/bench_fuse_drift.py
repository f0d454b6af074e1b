"""The fuse issue's scenario over several seeds: a consumer-MEMS flight with a gyro warm-up drift
(up to 0.9 deg/s, time constant 40 s) that the still start cannot see, through ingest, flow and fuse.
Prints each estimator's total-angle RMSE, the fused / imu_only and fused / best-peer ratios, and the
filters' share of samples with the attitude NEES inside its 95 % bound.

    python benchmarks/bench_fuse_drift.py [--duration 150] [--seeds 7 8 9] [--cache DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

NOISE = """gyro:
  filter: {white: 2.0e-4, bias_instability: 4.8e-5, rate_random_walk: 3.0e-6, correlation_time_s: 100.0}
rate_hz: 200.0
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=150.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9])
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "drift")
    args = ap.parse_args()
    from pipeline.formats.ingest import ingest
    from pipeline.sim.simulate import simulate
    from stages.flow import run_flow
    from stages.fuse import run_fuse
    from tests.conftest import short_flight

    args.cache.mkdir(parents=True, exist_ok=True)
    (args.cache / "noise.yaml").write_text(NOISE)
    for seed in args.seeds:
        d = args.cache / f"d{args.duration:g}_s{seed}"
        if not (d / "flow.parquet").exists():
            cfg = short_flight(args.duration, fps=20.0, texel_m=0.04, seed=seed)
            cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, altitude_m=25.0),
                                      imu_overrides={"gyro.thermal_drift": [0.01, -0.01, 0.015],
                                                     "gyro.thermal_time_constant_s": 40.0})
            simulate(cfg, d.with_suffix(".mcap"))
            ingest(d.with_suffix(".mcap"), d)
            run_flow(d)
        r = run_fuse(d, args.cache / "noise.yaml", out_dir=d / "fuse")
        tot = {k: v["rmse_deg"]["total"] for k, v in r["estimators"].items()}
        tilt = {k: v["rmse_deg"]["tilt"] for k, v in r["estimators"].items()}
        peer = min(tot.get(p, float("inf")) for p in ("vqf", "vqf_offline", "imufusion"))
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.2f} (tilt {tilt[k]:.2f})" for k, v in tot.items())
              + f" | fused/imu_only {tot['fused'] / tot['imu_only']:.2f}, fused/best peer {tot['fused'] / peer:.2f}"
              + " | NEES inside 95 %: " + ", ".join(f"{k} {v['nees_inside_95']:.2f} (tilt {v['nees_tilt_inside_95']:.2f})"
                                                  for k, v in r["estimators"].items() if "nees_inside_95" in v))


if __name__ == "__main__":
    main()
