"""Allan speed against allantools, and the coverage of the term intervals over many seeds.

    python benchmarks/bench_allan.py                 # 3 h at 200 Hz, six axes, ~100 log-spaced taus
    python benchmarks/bench_allan.py --coverage 40   # interval coverage over 40 simulated 20-min logs
"""

from __future__ import annotations

import argparse
import time

import allantools
import numpy as np

from pipeline.calib.calibrate import calibrate
from pipeline.sim.imu_model import ImuErrorStream, preset

RATE = 200.0


def static_imu(seconds: float, seed: int, overrides: dict | None = None):
    model = preset("consumer").with_overrides(overrides or {})
    stream = ImuErrorStream(model, RATE, np.random.default_rng(seed))
    n = int(seconds * RATE)
    g, a = [], []
    for c in range(0, n, 100_000):
        t = np.arange(c, min(c + 100_000, n)) / RATE
        z = np.zeros((t.size, 3))
        f = z.copy()
        f[:, 2] = 9.80665
        g.append(stream.apply("gyro", t, z, np.zeros(t.size, bool)))
        a.append(stream.apply("accel", t, f, np.zeros(t.size, bool)))
    return (np.arange(n) * int(1e9 / RATE)).astype(np.int64), np.vstack(g), np.vstack(a), model


def speed(hours: float) -> None:
    t_ns, g, a, _ = static_imu(hours * 3600, 0)
    calibrate(t_ns[:40000], g[:40000], a[:40000], min_static_s=10)  # numba compile outside the timing
    t0 = time.perf_counter()
    res = calibrate(t_ns, g, a, taus_count=100)
    ours = time.perf_counter() - t0
    taus = res.allan["gyro"].tau
    t0 = time.perf_counter()
    for col in range(3):
        allantools.oadev(g[:, col], rate=RATE, data_type="freq", taus=taus)
        allantools.oadev(a[:, col], rate=RATE, data_type="freq", taus=taus)
    ref = time.perf_counter() - t0
    print(f"{hours:g} h at {RATE:g} Hz, 6 axes, {taus.size} taus")
    print(f"  flightfuse calibrate (segments, ADEV, Greenhall EDF + chi2 CIs, octave ADEV, 5-term fits): {ours:.2f} s")
    print(f"  allantools.oadev on the same data and taus (ADEV only):                                   {ref:.2f} s")
    print(f"  ratio ours / allantools: {ours / ref:.2f}")


def coverage(seeds: int) -> None:
    truth = {"white": 5.0e-5, "bias_instability": 4.85e-5, "rate_random_walk": 8.0e-6}
    over = {f"gyro.{k}": 0.0 for k in ("quantization", "rate_ramp", "thermal_drift", "turn_on_bias", "scale_factor",
                                      "vibration")}
    over |= {f"gyro.{k}": v for k, v in truth.items()}
    hits = {k: [] for k in truth}
    for s in range(seeds):
        t_ns, g, a, _ = static_imu(1200, 1000 + s, over)
        res = calibrate(t_ns, g, a)
        for f in res.fits["gyro"]:
            for k, v in truth.items():
                e = f.terms[k]
                hits[k].append(e.lo <= v <= e.hi)
    for k, h in hits.items():
        print(f"  {k:18s} 95 % interval coverage over {len(h)} axis-logs: {100 * np.mean(h):.1f} %")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=3.0)
    ap.add_argument("--coverage", type=int, default=0)
    args = ap.parse_args()
    speed(args.hours)
    if args.coverage:
        coverage(args.coverage)
