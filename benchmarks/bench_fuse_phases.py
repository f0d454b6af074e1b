"""Where a fused flight's error is: per flight phase (still start, climb, yaw spin, survey, hover,
descent, still end), the tilt and total-angle RMSE of fused, fused_smoothed and gyro integration
(imu_only), and the flow's own heading error summed over the phase's used pairs (the part of the
heading a chain of pairs cannot undo) beside the heading the unused pairs turned (left to the gyro).

Reads flights as ``bench_fuse_dynamics.py`` leaves them in its cache (FOLDER/flow.parquet,
FOLDER/truth.parquet, FOLDER/fuse/attitude.parquet, FOLDER.mcap.truth.json); flights without
fuse outputs are fused first (noise from the cache's noise.yaml).

    python benchmarks/bench_fuse_dynamics.py --kinds drag_wind --seeds 17 --cache DIR
    python benchmarks/bench_fuse_phases.py DIR [drag_wind_natural_17 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_fuse_dynamics beside it

ESTIMATORS = ("fused", "fused_smoothed", "imu_only")


def flow_heading_errors_deg(folder: Path, truth_doc: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per flow pair: its start on the truth's clock [s from the truth's first pose], its error about
    body z (flow - truth) [deg], the truth's turn about z [deg], and whether the filter used it (ok or
    axial_ok)."""
    from bench_fuse_dynamics import flow_pairs_against_truth

    df, ta, true = flow_pairs_against_truth(folder, truth_doc)
    used = df["ok"].to_numpy() | df["axial_ok"].to_numpy()
    return ta, np.degrees(df["rz"].to_numpy() - true[:, 2]), np.degrees(true[:, 2]), used


def phase_rmse_deg(folder: Path, phases: list[dict]) -> dict[str, list[tuple[float, float]]]:
    """Per estimator, per phase: (tilt RMSE, total-angle RMSE) [deg] against truth.parquet."""
    import pandas as pd

    from pipeline.estimation.fuse import attitude_errors, tilt_errors
    from pipeline.so3 import interpolate_quaternions

    tr = pd.read_parquet(folder / "truth.parquet")
    att = pd.read_parquet(folder / "fuse" / "attitude.parquet")
    t_tr, q_tr = tr["t_ns"].to_numpy(), tr[["qw", "qx", "qy", "qz"]].to_numpy()
    out = {}
    for name in ESTIMATORS:
        a = att[att["estimator"] == name]
        t, q = a["t_ns"].to_numpy(), a[["qw", "qx", "qy", "qz"]].to_numpy()
        inside, q_true = interpolate_quaternions(t_tr, q_tr, t)
        tilt = np.degrees(tilt_errors(q[inside], q_true))
        total = np.degrees(np.linalg.norm(attitude_errors(q[inside], q_true), axis=1))
        s = (t[inside] - t_tr[0]) * 1e-9
        rows = []
        for p in phases:
            k = (s >= p["start_s"]) & (s < p["end_s"])
            rows.append((float(np.sqrt(np.mean(tilt[k] ** 2))), float(np.sqrt(np.mean(total[k] ** 2))))
                        if k.any() else (float("nan"), float("nan")))
        out[name] = rows
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("cache", type=Path)
    ap.add_argument("flights", nargs="*", help="folder names in CACHE (default: every flight with a flow)")
    args = ap.parse_args()
    from stages.fuse import run_fuse

    names = args.flights or sorted(p.parent.name for p in args.cache.glob("*/flow.parquet"))
    for name in names:
        folder = args.cache / name
        doc = json.loads((args.cache / f"{name}.mcap.truth.json").read_text())
        phases = doc["trajectory"]["phases"]
        if not (folder / "fuse" / "attitude.parquet").exists():
            run_fuse(folder, args.cache / "noise.yaml", out_dir=folder / "fuse")
        rmse = phase_rmse_deg(folder, phases)
        ta, z_err, z_true, used = flow_heading_errors_deg(folder, doc)
        print(f"{name}: tilt / total RMSE [deg] by phase; flow heading error summed over used pairs, "
              f"turn of the unused ones [deg]")
        print("| estimator | " + " | ".join(p["name"] for p in phases) + " |")
        print("|" + "---|" * (len(phases) + 1))
        for est, rows in rmse.items():
            print(f"| {est} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in rows) + " |")
        cells = []
        for p in phases:
            k = (ta >= p["start_s"]) & (ta < p["end_s"])
            cells.append(f"{z_err[k & used].sum():+.3f} ({int((k & ~used).sum())} unused, {z_true[k & ~used].sum():+.3f})")
        print("| flow heading | " + " | ".join(cells) + " |")
        print(flush=True)


if __name__ == "__main__":
    main()
