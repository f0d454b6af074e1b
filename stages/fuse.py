"""DVC stage ``fuse``: imu.parquet (+ flow.parquet, truth.parquet) and imu_noise.yaml ->
attitude.parquet (every estimator) and metrics.json. ``run_fuse`` is what ``flightfuse fuse`` calls."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from scipy.spatial.transform import Rotation, Slerp

from pipeline.errors import FlightfuseError
from pipeline.estimation.noise import NoiseRequest, resolve
from pipeline.estimation.fuse import estimate_all, metrics
from pipeline.tables import write_json, write_table
from stages.common import load_params, run_stage

ATT_UNITS = {"t_ns": "ns", "roll": "rad", "pitch": "rad", "yaw": "rad", "bias_x": "rad/s", "bias_y": "rad/s",
             "bias_z": "rad/s", "sigma_roll": "rad", "sigma_pitch": "rad", "sigma_yaw": "rad"}


def noise_request(noise_file: Path | None = None, datasheet: str | None = None,
                  values: dict | None = None) -> NoiseRequest:
    """Read the noise file (if any) into a request; the model itself is resolved against the flight."""
    document = None
    if noise_file is not None:
        path = Path(noise_file)
        if not path.is_file():
            raise FlightfuseError(f"{path}: no such noise file (run flightfuse allan, or pass a Kalibr imu.yaml)")
        try:
            document = (yaml.safe_load(path.read_text()) or {}, str(path))
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise FlightfuseError(f"{path}: not YAML ({exc.__class__.__name__})") from None
    return NoiseRequest(document, datasheet, dict(values or {}))


def run_fuse(flight: Path, noise_file: Path | None = None, datasheet: str | None = None,
             values: dict | None = None) -> dict:
    """Fuse one flight. The noise model comes from ``noise_file`` (flightfuse or Kalibr yaml), else the
    named datasheet preset, else explicit values, else the flight's own static segments."""
    flight = Path(flight)
    if not (flight / "imu.parquet").exists():
        raise FlightfuseError(f"{flight}: no imu.parquet (run flightfuse ingest first)")
    imu = pq.read_table(flight / "imu.parquet").to_pandas()
    t = imu["t_ns"].to_numpy()
    g = imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = imu[["accel_x", "accel_y", "accel_z"]].to_numpy()
    request = noise_request(noise_file, datasheet, values)
    model = resolve(request, t, g, a)
    noise = model.gyro
    flow = None
    if (flight / "flow.parquet").exists():
        fl = pq.read_table(flight / "flow.parquet").to_pandas()
        flow = {"t0_ns": fl["t0_ns"].to_numpy(), "t1_ns": fl["t1_ns"].to_numpy(),
                "rotvec": fl[["rx", "ry", "rz"]].to_numpy(),
                "cov": fl[[f"cov_{i}{j}" for i in "xyz" for j in "xyz"]].to_numpy().reshape(-1, 3, 3),
                "ok": fl["ok"].to_numpy()}
    truth = pq.read_table(flight / "truth.parquet").to_pandas() if (flight / "truth.parquet").exists() else None
    q0 = truth[["qw", "qx", "qy", "qz"]].to_numpy()[0] if truth is not None else None
    est, init, info = estimate_all(t, g, a, noise, flow, q0)

    cols: dict[str, list] = {}
    for name, (q, bias, sig, _) in est.items():
        eul = Rotation.from_quat(q, scalar_first=True).as_euler("ZYX")[:, ::-1]
        part = {"t_ns": t, "estimator": np.full(t.size, name), "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2],
                "qz": q[:, 3], "roll": eul[:, 0], "pitch": eul[:, 1], "yaw": eul[:, 2], "bias_x": bias[:, 0],
                "bias_y": bias[:, 1], "bias_z": bias[:, 2]}
        s = sig if sig is not None else np.full((t.size, 3), np.nan)
        part |= {"sigma_roll": s[:, 0], "sigma_pitch": s[:, 1], "sigma_yaw": s[:, 2]}
        for k, v in part.items():
            cols.setdefault(k, []).append(v)
    table = pa.table({k: np.concatenate(v) for k, v in cols.items()})
    write_table(table, flight / "attitude.parquet", ATT_UNITS,
                metadata={"frame": "quaternion w,x,y,z body(FLU)->world(ENU); sigmas are of the body-frame "
                                   "attitude error about each body axis"})
    rate = 1e9 / float(np.median(np.diff(t)))
    result = {"noise_source": model.description, "noise": model.summary(rate), "initialisation": {"static_start_s": init.static_s,
                                                               "heading": init.heading_source, "notes": init.notes},
              "flow": None if flow is None else {"pairs": int(flow["ok"].size), "ok": int(flow["ok"].sum())},
              "filters": info, "estimators": {}}
    if flow is None:
        result["notes"] = ["no flow.parquet: only imu_only and ahrs were run"]
    if truth is not None:
        tt = truth["t_ns"].to_numpy()
        slerp = Slerp((tt - tt[0]) * 1e-9, Rotation.from_quat(truth[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True))
        m = (t >= tt[0]) & (t <= tt[-1])
        q_true = slerp((t[m] - tt[0]) * 1e-9).as_quat(scalar_first=True)
        for name, (q, _, _, P) in est.items():
            result["estimators"][name] = metrics(t[m], q[m], q_true, P[m] if P is not None else None)
        result["truth"] = "truth.parquet"
    else:
        result["truth"] = None
        result["notes"] = result.get("notes", []) + ["no ground truth: no error metrics; compare the estimators"]
    write_json(result, flight / "metrics.json")
    return result


def main() -> None:
    params = load_params("fuse")
    root = Path(params.get("root", "data/flights"))
    for name in params.get("flights", []):
        r = run_fuse(root / name, Path(params["noise"]) if params.get("noise") else None,
                     datasheet=params.get("noise_datasheet"), values=params.get("noise_values"))
        rm = {k: round(v["rmse_deg"]["total"], 3) for k, v in r["estimators"].items()}
        print(f"fuse: {root / name}: total-angle RMSE [deg] {json.dumps(rm)}")


if __name__ == "__main__":
    run_stage(main)
