"""The estimators on flights of other kinds than the tuning ones, each with the noise model taken from
the flight's own still start (no calibration log): a consumer IMU without warm-up (seed 21), a
400-Hz consumer IMU with a warm-up drift (seed 22), a tactical IMU (seed 23). Prints total-angle,
tilt and yaw RMSE [deg] and the NEES share inside its 95 % bound for every estimator.

    python benchmarks/bench_fuse_kinds.py [--cache DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "kinds")
    args = ap.parse_args()
    from pipeline.formats.ingest import ingest
    from pipeline.sim.simulate import simulate
    from stages.flow import run_flow
    from stages.fuse import run_fuse
    from tests.conftest import short_flight

    def flight(seed: int, **kw):
        cfg = dataclasses.replace(short_flight(150.0, fps=20.0, texel_m=0.04, seed=seed), **kw)
        return dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, altitude_m=25.0))

    kinds = {
        "consumer, no warm-up (seed 21)": flight(21),
        "consumer 400 Hz, warm-up (seed 22)": flight(22, imu_rate_hz=400.0, imu_overrides={
            "gyro.thermal_drift": [-0.008, 0.012, 0.01], "gyro.thermal_time_constant_s": 60.0}),
        "tactical (seed 23)": flight(23, imu_preset="tactical"),
    }
    args.cache.mkdir(parents=True, exist_ok=True)
    for i, (name, cfg) in enumerate(kinds.items()):
        d = args.cache / f"k{i}_s{cfg.seed}"
        if not (d / "flow.parquet").exists():
            simulate(cfg, d.with_suffix(".mcap"))
            ingest(d.with_suffix(".mcap"), d)
            run_flow(d)
        r = run_fuse(d, out_dir=d / "fuse")
        print(f"{name}: noise from {r['noise']['source']}; fallbacks: {[f['what'] for f in r['fallbacks']]}")
        for est, m in r["estimators"].items():
            e = m["rmse_deg"]
            nees = m.get("nees_inside_95")
            print(f"  {est:15s} total {e['total']:6.2f}  tilt {e['tilt']:5.2f}  yaw {e['yaw']:6.2f}"
                  + ("" if nees is None else f"  NEES inside 95 % {nees:.2f}"))


if __name__ == "__main__":
    main()
