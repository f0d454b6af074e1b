"""Attitude on real IMU recordings with motion-capture truth (../shared/data/real/), through the CLI as a
user runs it: `flightfuse ingest LOG`, then `flightfuse fuse DIR` with the noise a user has (the
log's own still parts; a Kalibr imu.yaml with the dataset's values where the log has none, as for
EuRoC). Prints per log the tilt RMSE [deg] of ahrs, ahrs_smoothed and the peers from metrics.json,
their ratios to offline VQF, the NEES share inside 95 % of ahrs and ahrs_smoothed, and offline VQF
recomputed against the truth as recorded (no axis alignment), which is how the shared README's
numbers were made, and two floors that no estimator gets under: the angle between the accelerometer
and the truth's vertical at rest ("rest floor", deg: accelerometer bias and the truth's own axes) and
the truth-IMU clock offset the rate fit finds (each millisecond of it costs |w| x 1 ms of tilt in
motion).

    python benchmarks/bench_real.py [--data DIR] [--cache DIR] [--mount NAME ...] [--only SUBSTR]

``--mount`` re-mounts every log (IMU axes and truth rotated together) before fusing: ``x_up``
(EuRoC's mounting), ``upside_down``, ``roll90``, or ``none`` (default: none only).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: EuRoC's IMU noise as its sensor.yaml gives it, in Kalibr's imu.yaml form (the log has no still part).
EUROC_KALIBR = {"accelerometer_noise_density": 2.0e-3, "accelerometer_random_walk": 3.0e-3,
                "gyroscope_noise_density": 1.6968e-04, "gyroscope_random_walk": 1.9393e-05,
                "rostopic": "/imu0", "update_rate": 200.0}

#: Re-mountings: the rotation from the original IMU axes to the new ones.
MOUNTS = {"none": np.eye(3),
          "x_up": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),  # old z is the new x
          "upside_down": np.diag([1.0, -1.0, -1.0]),
          "roll90": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])}


def flightfuse(*args: str) -> float:
    """Run the installed CLI; wall time [s]. A failure is printed and raised."""
    exe = Path(sys.executable).with_name("flightfuse")
    t0 = time.perf_counter()
    proc = subprocess.run([str(exe), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"flightfuse {' '.join(args)} failed: {proc.stderr.strip()}")
    return time.perf_counter() - t0


def remount(src: Path, dst: Path, R_m: np.ndarray) -> None:
    """A copy of an ingested folder with the IMU re-mounted: samples rotated by R_m (new = R_m old) and
    the truth's body axes with them (q_new = q_old R_m^T)."""
    import pyarrow.parquet as pq
    from scipy.spatial.transform import Rotation

    from pipeline.tables import write_table

    dst.mkdir(parents=True, exist_ok=True)
    imu = pq.read_table(src / "imu.parquet")
    cols = {c: imu.column(c).to_numpy() for c in imu.column_names}
    for s in ("gyro", "accel"):
        v = np.stack([cols[f"{s}_{a}"] for a in "xyz"], axis=1) @ R_m.T
        for i, a in enumerate("xyz"):
            cols[f"{s}_{a}"] = v[:, i]
    units = {"t_ns": "ns"} | {f"gyro_{a}": "rad/s" for a in "xyz"} | {f"accel_{a}": "m/s^2" for a in "xyz"}
    import pyarrow as pa

    write_table(pa.table(cols), dst / "imu.parquet", units)
    tr = pq.read_table(src / "truth.parquet")
    tc = {c: tr.column(c).to_numpy() for c in tr.column_names}
    q = np.stack([tc[k] for k in ("qw", "qx", "qy", "qz")], axis=1)
    qn = (Rotation.from_quat(q, scalar_first=True) * Rotation.from_matrix(R_m).inv()).as_quat(scalar_first=True)
    for i, k in enumerate(("qw", "qx", "qy", "qz")):
        tc[k] = qn[:, i]
    write_table(pa.table(tc), dst / "truth.parquet", {"t_ns": "ns"})
    for extra in ("meta.json",):
        if (src / extra).exists():
            (dst / extra).write_bytes((src / extra).read_bytes())


def vqf_offline_raw(folder: Path) -> float:
    """Offline VQF's tilt RMSE against the truth as recorded (no alignment), at every truth-covered sample."""
    import pyarrow.parquet as pq
    import vqf

    from pipeline.estimation.fuse import tilt_errors
    from pipeline.so3 import interpolate_quaternions

    imu = pq.read_table(folder / "imu.parquet").to_pandas()
    tr = pq.read_table(folder / "truth.parquet").to_pandas()
    t = imu["t_ns"].to_numpy()
    g = np.ascontiguousarray(imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy())
    a = np.ascontiguousarray(imu[["accel_x", "accel_y", "accel_z"]].to_numpy())
    out = vqf.offlineVQF(g, a, None, float(np.median(np.diff(t))) * 1e-9)
    m, q_true = interpolate_quaternions(tr["t_ns"].to_numpy(), tr[["qw", "qx", "qy", "qz"]].to_numpy(), t)
    return float(np.degrees(np.sqrt(np.mean(tilt_errors(out["quat6D"][m], q_true) ** 2))))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "real")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flightfuse-bench" / "real")
    ap.add_argument("--mount", nargs="+", default=["none"], choices=sorted(MOUNTS))
    ap.add_argument("--only", default="")
    args = ap.parse_args()
    import yaml

    logs = sorted(p for p in args.data.glob("*.mcap") if args.only in p.name)
    if not logs:
        raise SystemExit(f"no .mcap logs in {args.data}")
    args.cache.mkdir(parents=True, exist_ok=True)
    kalibr = args.cache / "euroc_kalibr_imu.yaml"
    kalibr.write_text(yaml.safe_dump(EUROC_KALIBR))
    names = ("ahrs", "ahrs_smoothed", "vqf_offline", "vqf", "imufusion")
    print(f"{'log':28s} {'mount':11s} " + " ".join(f"{n:>13s}" for n in names)
          + "   ahrs/vqfo smooth/vqfo  NEES3 ahrs smooth  NEES-tilt ahrs smooth  vqfo(raw truth)"
          + "  rest floor  clock [ms]  fuse [s]")
    ratios: dict[str, list] = {"ahrs": [], "ahrs_smoothed": []}
    for log in logs:
        base = args.cache / log.stem
        if not (base / "imu.parquet").exists():
            flightfuse("ingest", str(log), "-o", str(base))
        for mount in args.mount:
            folder = base if mount == "none" else args.cache / f"{log.stem}__{mount}"
            if mount != "none":
                remount(base, folder, MOUNTS[mount])
            out = args.cache / "fused" / f"{log.stem}__{mount}"
            noise = ["--noise", str(kalibr)] if "euroc" in log.name else []
            wall = flightfuse("fuse", str(folder), *noise, "-o", str(out))
            doc = json.loads((out / "metrics.json").read_text())
            est = doc["estimators"]
            al = doc.get("truth_alignment") or {}
            floor = (al.get("rest_tilt_residual_deg") or {}).get("as_recorded", float("nan"))
            tilt = {n: est[n]["rmse_deg"]["tilt"] if n in est else float("nan") for n in names}
            vo = tilt["vqf_offline"]
            r_a, r_s = tilt["ahrs"] / vo, tilt["ahrs_smoothed"] / vo
            ratios["ahrs"].append(r_a)
            ratios["ahrs_smoothed"].append(r_s)
            nees = [est[n].get(k, float("nan")) for k in ("nees_inside_95", "nees_tilt_inside_95")
                    for n in ("ahrs", "ahrs_smoothed")]
            raw = vqf_offline_raw(folder)
            print(f"{log.stem[:28]:28s} {mount:11s} " + " ".join(f"{tilt[n]:13.3f}" for n in names)
                  + f"   {r_a:9.2f} {r_s:11.2f}  {nees[0]:10.2f} {nees[1]:6.2f}  {nees[2]:14.2f} {nees[3]:6.2f}"
                  + f"  {raw:15.3f}  {floor:10.3f}  {al.get('clock_offset_ms', float('nan')):9.2f}  {wall:8.1f}")
    print(f"mean ratio to offline VQF: ahrs {np.mean(ratios['ahrs']):.3f}, "
          f"ahrs_smoothed {np.mean(ratios['ahrs_smoothed']):.3f} (over {len(ratios['ahrs'])} runs)")


if __name__ == "__main__":
    main()
