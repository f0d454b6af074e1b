"""The estimators on every simulated flight dynamics (coupled multirotor, independent attitude on a
figure-eight, rotor drag in gusty wind), three seeds each, through simulate, ingest, flow and fuse.
Each flight: 150 s, a 15-s still start, a gyro warm-up drift the still start cannot see. Prints per
flight the total and tilt RMSE of each estimator, fused against gyro integration (imu_only) and the
best peer, the NEES share, and the tilt updates by source; with ``--ground grass`` also the flow's
accuracy against the truth (median, p99, share ok).

    python benchmarks/bench_fuse_dynamics.py [--seeds 1 2 3] [--ground natural|grass] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def flow_pairs_against_truth(folder: Path, truth_doc: dict):
    """flow.parquet's rows (a DataFrame), each pair's start on the truth's clock [s from its first pose]
    and the truth's rotation vector over the pair (n, 3) [rad], judged on the true camera-IMU offset."""
    import pandas as pd
    import pyarrow.parquet as pq
    from scipy.spatial.transform import Rotation, Slerp

    df = pq.read_table(folder / "flow.parquet").to_pandas()
    offset = json.loads(pq.read_schema(folder / "flow.parquet").metadata[b"flightfuse"])["time_offset_s"]
    tr = pd.read_parquet(folder / "truth.parquet")
    tt = tr["t_ns"].to_numpy()
    slerp = Slerp((tt - tt[0]) * 1e-9, Rotation.from_quat(tr[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True))
    shift = int(round((truth_doc["camera"]["timeshift_cam_imu_s"] - offset) * 1e9))  # judged on the true clock
    span = (tt[-1] - tt[0]) * 1e-9
    ta = np.clip((df["t0_ns"].to_numpy() + shift - tt[0]) * 1e-9, 0, span)
    tb = np.clip((df["t1_ns"].to_numpy() + shift - tt[0]) * 1e-9, 0, span)
    return df, ta, (slerp(ta).inv() * slerp(tb)).as_rotvec()


def flow_errors_deg(folder: Path, truth_doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """Each flow pair's rotation error against the truth [deg], and its ok flag."""
    df, _, true = flow_pairs_against_truth(folder, truth_doc)
    err = np.degrees(np.linalg.norm(true - df[["rx", "ry", "rz"]].to_numpy(), axis=1))
    return err, df["ok"].to_numpy()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--kinds", nargs="+", default=["coupled", "independent", "drag_wind"])
    ap.add_argument("--ground", default="natural")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "dynamics")
    args = ap.parse_args()
    from pipeline.formats.ingest import ingest
    from pipeline.sim.simulate import simulate, truth_path_for
    from stages.flow import run_flow
    from stages.fuse import run_fuse
    from tests.estimation.test_dynamics import NOISE_YAML, dynamics_flight

    args.cache.mkdir(parents=True, exist_ok=True)
    (args.cache / "noise.yaml").write_text(NOISE_YAML)
    names = ("imu_only", "fused", "fused_smoothed", "ahrs", "ahrs_smoothed", "vqf", "vqf_offline", "imufusion")
    print("| flight | " + " | ".join(names) + " | fused / imu_only | fused / best peer | NEES fused / smoothed | "
          "tilt updates camera / accel |")
    print("|" + "---|" * (len(names) + 5))
    for kind in args.kinds:
        for seed in args.seeds:
            d = args.cache / f"{kind}_{args.ground}_{seed}"
            log = d.with_suffix(".mcap")
            if not (d / "flow.parquet").exists():
                simulate(dynamics_flight(kind, seed, ground=args.ground), log)
                ingest(log, d)
                run_flow(d)
            r = run_fuse(d, args.cache / "noise.yaml", out_dir=d / "fuse")
            est = r["estimators"]
            tot = {k: v["rmse_deg"]["total"] for k, v in est.items()}
            tilt = {k: v["rmse_deg"]["tilt"] for k, v in est.items()}
            peer = min(tot[p] for p in ("vqf", "vqf_offline", "imufusion") if p in tot)
            upd = r["filters"]["fused"]["tilt_updates"]
            cells = [f"{tot[k]:.2f} ({tilt[k]:.2f})" for k in names]
            line = (f"| {kind} {seed} | " + " | ".join(cells) + f" | {tot['fused'] / tot['imu_only']:.2f} | "
                    f"{tot['fused'] / peer:.2f} | {est['fused']['nees_inside_95']:.2f} / "
                    f"{est['fused_smoothed']['nees_inside_95']:.2f} | {upd['camera']} / {upd['accelerometer']} |")
            if args.ground != "natural":
                err, ok = flow_errors_deg(d, json.loads(truth_path_for(log).read_text()))
                line += (f" flow: {ok.mean():.3f} ok, median {np.median(err[ok]):.4f}, p99 "
                         f"{np.quantile(err[ok], 0.99):.4f}, max ok {err[ok].max():.3f} deg")
            print(line, flush=True)
    print("cells: total-angle RMSE (tilt RMSE) [deg]")


if __name__ == "__main__":
    main()
