"""Filter speed: IMU samples per second of the error-state KF (numba), with and without flow.

    python benchmarks/bench_fuse.py [FLIGHT_DIR [FLOW_DIR]]  (default: data/flights/flight and
                                                              data/flow/flight, from make demo)
Side by side on the same data: the peer AHRS baselines VQF (C++ batch call, raw and through our
wrapper), offline VQF, and imufusion (one Python call per sample, its only API).
The demo flight's IMU is repeated 10 times (30 min at 200 Hz) so that timings are not start-up.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.estimation.eskf import FilterConfig, GyroNoise, run_filter


def main() -> None:
    flight = Path(sys.argv[1] if len(sys.argv) > 1 else "data/flights/flight")
    imu = pq.read_table(flight / "imu.parquet").to_pandas()
    t = imu["t_ns"].to_numpy()
    g = imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = imu[["accel_x", "accel_y", "accel_z"]].to_numpy()
    span = int(t[-1] - t[0]) + int(np.median(np.diff(t)))
    T = np.concatenate([t + k * span for k in range(10)])
    G, A = np.tile(g, (10, 1)), np.tile(a, (10, 1))
    flow = None
    flow_dir = Path(sys.argv[2] if len(sys.argv) > 2 else "data/flow/flight")
    if (flow_dir / "flow.parquet").exists():
        from stages.fuse import flow_measurements

        one = flow_measurements(pq.read_table(flow_dir / "flow.parquet"))
        flow = {"t0_ns": np.concatenate([one["t0_ns"] + k * span for k in range(10)]),
                "t1_ns": np.concatenate([one["t1_ns"] + k * span for k in range(10)]),
                "rotvec": np.tile(one["rotvec"], (10, 1)), "cov": np.tile(one["cov"], (10, 1, 1)),
                "ok": np.tile(one["ok"], 10)}
    P0 = np.diag([1e-4] * 3 + [1e-8] * 3)
    noise = GyroNoise(2e-4, 3e-6, 5e-5, 100.0)
    run_filter(T[:2000], G[:2000], A[:2000], np.eye(3), np.zeros(3), P0, noise, FilterConfig(), flow)  # compile
    print(f"{T.size} IMU samples")
    from pipeline.estimation.ahrs import run_ahrs

    rest = np.zeros(T.size, bool)
    run_ahrs(T[:2000], G[:2000], A[:2000], np.eye(3), np.zeros(3), P0, noise, rest[:2000])  # compile
    for label, smooth in (("ahrs (velocity-aided, forward)", False), ("ahrs + ahrs_smoothed (RTS)", True)):
        best = 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            run_ahrs(T, G, A, np.eye(3), np.zeros(3), P0, noise, rest, smooth=smooth)
            best = max(best, T.size / (time.perf_counter() - t0))
        print(f"  {label:30s} {best / 1e6:6.2f} M samples/s")
    for name, cfg in (("gyro only (propagation)", FilterConfig(use_accel=False, use_flow=False)),
                      ("gated-gravity ESKF, no flow", FilterConfig(use_flow=False)), ("fused (gyro + accel + flow)", FilterConfig())):
        best = 0.0
        for _ in range(5):  # best of five: this VM's speed varies by tens of per cent
            t0 = time.perf_counter()
            run_filter(T, G, A, np.eye(3), np.zeros(3), P0, noise, cfg, flow)
            best = max(best, T.size / (time.perf_counter() - t0))
        print(f"  {name:30s} {best / 1e6:6.2f} M samples/s")
    import os

    from pipeline.calib.static_segments import static_segments
    from pipeline.estimation.fuse import motionless_end_prior
    from pipeline.estimation.smoother import combine_two_filters, run_forward_backward

    cfg = FilterConfig()
    # As estimate_all runs it: the backward pass from the motionless end's own prior, both passes at
    # once on two threads where two cores are usable, then the combination.
    end = motionless_end_prior(T, G, A, np.eye(3), noise, static_segments(T, G, A, min_duration_s=2.0))
    common = {"t_ns": T, "gyro": G, "accel": A, "noise": noise, "config": cfg, "flow": flow}
    forward = common | {"R0": np.eye(3), "b0": np.zeros(3), "P0": P0}
    backward = common | {"R_end": end[0], "b_end": end[1], "P_end": end[2]}
    cores = os.sched_getaffinity(0)
    for label, pin in (("fused_smoothed (fwd|bwd+comb.)", None), ("  the same on one core", {min(cores)})):
        if pin:
            os.sched_setaffinity(0, pin)
        best = 0.0
        for i in range(6):  # the first call also loads the compiled combination helpers: not counted
            t0 = time.perf_counter()
            fwd, bwd = run_forward_backward(forward, backward)
            combine_two_filters(fwd, bwd, cfg.accel_tilt_floor_rad)
            if i:
                best = max(best, T.size / (time.perf_counter() - t0))
        print(f"  {label:30s} {best / 1e6:6.2f} M samples/s")
    os.sched_setaffinity(0, cores)
    try:  # the peers' own calls, without our wrappers' heading alignment: the references
        from vqf import VQF, offlineVQF

        dt = float(np.median(np.diff(T))) * 1e-9
        Gc, Ac = np.ascontiguousarray(G), np.ascontiguousarray(A)
        for name, fn in (("VQF.updateBatch (raw)", lambda: VQF(dt).updateBatch(Gc, Ac)),
                         ("vqf.offlineVQF (raw)", lambda: offlineVQF(Gc, Ac, None, dt))):
            best = 0.0
            for _ in range(5):
                t0 = time.perf_counter()
                fn()
                best = max(best, T.size / (time.perf_counter() - t0))
            print(f"  {name:30s} {best / 1e6:6.2f} M samples/s")
    except ImportError:
        pass
    from pipeline.estimation.peers import run_imufusion, run_vqf, run_vqf_offline

    for name, fn in (("vqf (peer)", run_vqf), ("vqf_offline (peer)", run_vqf_offline), ("imufusion (peer)", run_imufusion)):
        t0 = time.perf_counter()
        if fn(T, G, A, np.zeros(3), np.eye(3), 0) is None:
            print(f"  {name:30s} not installed")
            continue
        print(f"  {name:30s} {T.size / (time.perf_counter() - t0) / 1e6:6.2f} M samples/s")


if __name__ == "__main__":
    main()
