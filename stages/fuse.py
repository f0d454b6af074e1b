"""DVC stage ``fuse``: imu.parquet (+ flow.parquet, truth.parquet) and imu_noise.yaml ->
attitude.parquet (every estimator) and metrics.json. ``run_fuse`` is what ``flightfuse fuse`` calls."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from scipy.spatial.transform import Rotation

from pipeline.errors import FlightfuseError
from pipeline.estimation.noise import NoiseRequest, resolve
from pipeline.formats.ingest import PX4_ATTITUDE
from pipeline.calib.static_segments import static_segments
from pipeline.estimation.fuse import estimate_all, metrics, rest_tilt_residual, truth_alignment
from pipeline.so3 import interpolate_quaternions
from pipeline.tables import write_json, write_table
from stages.common import file_digest, flight_key, flight_logs, is_current, load_params, prune, run_flights, run_stage, write_key

ATT_UNITS = {"t_ns": "ns", "roll": "rad", "pitch": "rad", "yaw": "rad", "bias_x": "rad/s", "bias_y": "rad/s",
             "bias_z": "rad/s", "sigma_roll": "rad", "sigma_pitch": "rad", "sigma_yaw": "rad"}


#: Truth axes differing from the IMU's by more than this [deg] are rotated onto them before the
#: metrics (simulated truth is in the IMU's axes: 0.01-0.05 deg is what the rate fit then finds).
ALIGN_MIN_DEG = 0.5
REST_CHECK_DEG = 0.1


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


def flow_measurements(table: pa.Table) -> dict:
    """flow.parquet (its table) as the filter takes it: t0_ns, t1_ns, rotvec (n, 3), cov (n, 3, 3), ok (the
    pairs used: ok, and those usable about the optical axis alone, whose covariance is wide across it),
    axial_ok (those), and where the flow stage wrote them optical_axis_body (3,), normal_prior and
    normal_sensitivity (session 27), translation (n, 3) and camera_position_body_m (3,) (session 28);
    with_keyframes adds the camera's tilt measurements (up_t_ns, up (m, 3), up_cov (m, 3, 3))."""
    fl = table.to_pandas()
    # Both written since session 17.
    axial = fl["axial_ok"].to_numpy(dtype=bool) if "axial_ok" in fl else np.zeros(len(fl), bool)
    out = {"t0_ns": fl["t0_ns"].to_numpy(), "t1_ns": fl["t1_ns"].to_numpy(), "rotvec": fl[["rx", "ry", "rz"]].to_numpy(),
           "cov": fl[[f"cov_{i}{j}" for i in "xyz" for j in "xyz"]].to_numpy().reshape(-1, 3, 3),
           "ok": fl["ok"].to_numpy(dtype=bool) | axial, "axial_ok": axial}
    if "dr_dn_zz" in fl:  # written since session 27
        out["normal_prior"] = fl[[f"normal_{a}" for a in "xyz"]].to_numpy()
        out["normal_sensitivity"] = fl[[f"dr_dn_{a}{b}" for a in "xyz" for b in "xyz"]].to_numpy().reshape(-1, 3, 3)
    if "translation_z" in fl:  # written since session 28
        out["translation"] = fl[[f"translation_{a}" for a in "xyz"]].to_numpy()
    meta = json.loads((table.schema.metadata or {}).get(b"flightfuse", b"{}"))
    if meta.get("optical_axis_body") is not None:
        out["optical_axis_body"] = np.asarray(meta["optical_axis_body"], dtype=float)
    if meta.get("camera_position_body_m") is not None:
        out["camera_position_body_m"] = np.asarray(meta["camera_position_body_m"], dtype=float)
    return out


def with_keyframes(flow: dict, kf) -> dict:
    """The flow dict with keyframes.parquet's ground normals as tilt events (up_t_ns, up (m, 3),
    up_cov (m, 3, 3)): world up in the body frame at each keyframe measurement's end."""
    m = kf["up_ok"].to_numpy(dtype=bool)
    return flow | {"up_t_ns": kf["t1_ns"].to_numpy()[m], "up": kf[["up_x", "up_y", "up_z"]].to_numpy()[m],
                   "up_cov": kf[[f"up_cov_{a}{b}" for a in "xyz" for b in "xyz"]].to_numpy()[m].reshape(-1, 3, 3)}


def px4_estimate(att, t_ns: np.ndarray) -> np.ndarray:
    """PX4's own attitude (px4_attitude.parquet, from a ULog's vehicle_attitude) at the IMU's stamps:
    slerp inside its span, its first / last value held outside (n, 4)."""
    ta = att["t_ns"].to_numpy()
    qa = att[["qw", "qx", "qy", "qz"]].to_numpy()
    tc = np.clip(t_ns, ta[0], ta[-1])
    _, q = interpolate_quaternions(ta, qa, tc)
    return q


def run_fuse(flight: Path, noise_file: Path | None = None, datasheet: str | None = None,
             values: dict | None = None, flow_dir: Path | None = None, out_dir: Path | None = None) -> dict:
    """Fuse one flight. The noise model comes from ``noise_file`` (flightfuse or Kalibr yaml), else the
    named datasheet preset, else explicit values, else the flight's own static segments."""
    flight = Path(flight)
    flow_dir = Path(flow_dir) if flow_dir is not None else flight
    out = Path(out_dir) if out_dir is not None else flight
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
    if (flow_dir / "flow.parquet").exists():
        flow = flow_measurements(pq.read_table(flow_dir / "flow.parquet"))
        if (flow_dir / "keyframes.parquet").exists():
            flow = with_keyframes(flow, pq.read_table(flow_dir / "keyframes.parquet").to_pandas())
    truth = pq.read_table(flight / "truth.parquet").to_pandas() if (flight / "truth.parquet").exists() else None
    alignment = None
    segs = static_segments(t, g, a, min_duration_s=2.0)  # the filters' still start and the rest check's
    if truth is not None:
        t_truth, q_truth = truth["t_ns"].to_numpy(), truth[["qw", "qx", "qy", "qz"]].to_numpy()
        # Motion capture tracks a marker body whose axes are set by hand: express the truth in the
        # IMU's axes when the angular rates say they differ (by more than ALIGN_MIN_DEG and 4 sigma).
        R_al, angle, used, sigma, offset = truth_alignment(t_truth, q_truth, t, g)
        applied = angle > max(ALIGN_MIN_DEG, 4.0 * sigma)
        q_aligned = (Rotation.from_quat(q_truth, scalar_first=True) * Rotation.from_matrix(R_al).inv()).as_quat(
            scalar_first=True)
        # At rest the accelerometer reads the vertical in the IMU's axes: an alignment that makes the
        # truth's vertical disagree with it more (by REST_CHECK_DEG) is a fit to something else
        # (g-sensitivity, marker flex in fast translation), not the marker axes; it is not applied.
        rest_raw = rest_tilt_residual(t, a, segs, t_truth, q_truth)
        rest_al = rest_tilt_residual(t, a, segs, t_truth, q_aligned)
        refuted = rest_raw is not None and rest_al is not None and rest_al > rest_raw + REST_CHECK_DEG
        applied = applied and not refuted
        if applied:
            q_truth = q_aligned
        alignment = {"angle_deg": round(angle, 3), "sigma_deg": round(sigma, 3), "rate_samples": used,
                     "clock_offset_ms": round(offset * 1e3, 2),
                     "rest_tilt_residual_deg": None if rest_raw is None else
                     {"as_recorded": round(rest_raw, 3), "aligned": round(rest_al, 3)},
                     "applied": bool(applied)}
        if refuted:
            alignment["not_applied_because"] = "the accelerometer at rest disagrees with the aligned truth"
    q0 = q_truth[0] if truth is not None else None
    est, init, info = estimate_all(t, g, a, noise, flow, q0, accel_noise_density=model.accel_white, segs=segs)
    updates = info.pop("fused_updates", None)
    if updates is not None:
        # Where the fused filter's updates came from, per sample with any (the report plots them).
        k = np.nonzero(updates)[0]
        write_table(pa.table({"t_ns": t[k], "accelerometer_tilt": (updates[k] & 1) > 0, "camera_tilt": (updates[k] & 2) > 0,
                              "zero_rate": (updates[k] & 4) > 0, "flow": (updates[k] & 8) > 0}),
                    out / "updates.parquet", {"t_ns": "ns"},
                    metadata={"estimator": "fused", "meaning": "true where the sample carries an update from that source"})
    else:
        (out / "updates.parquet").unlink(missing_ok=True)
    if (flight / PX4_ATTITUDE).exists():
        est["px4_ekf2"] = (px4_estimate(pq.read_table(flight / PX4_ATTITUDE).to_pandas(), t), np.full((t.size, 3), np.nan),
                           None, None)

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
    write_table(table, out / "attitude.parquet", ATT_UNITS,
                metadata={"frame": "quaternion w,x,y,z body(FLU)->world(ENU); sigmas are of the body-frame "
                                   "attitude error about each body axis"})
    rate = 1e9 / float(np.median(np.diff(t)))
    result = {"noise_source": model.description, "noise": model.summary(rate), "initialisation": {"static_start_s": init.static_s,
                                                               "heading": init.heading_source, "notes": init.notes},
              "flow": None if flow is None else {"pairs": int(flow["ok"].size),
                                                 "ok": int((flow["ok"] & ~flow["axial_ok"]).sum()),
                                                 "axial_only": int(flow["axial_ok"].sum())},
              "filters": info, "estimators": {}}
    # Every fallback taken, by name, so that no run silently differs from what was asked for.
    fallbacks = []
    if flow is None:
        result["notes"] = ["no flow.parquet: only imu_only and ahrs were run"]
        fallbacks.append({"what": "no optical flow", "fallback": "fused not run; ahrs (gyro + accel) is the best estimate"})
    elif not flow["ok"].any():
        fallbacks.append({"what": "no usable flow pair", "fallback": "fused equals ahrs"})
    if init.static_s == 0:
        fallbacks.append({"what": "no motionless start", "fallback": "gyro bias 0 (left to the filter), roll/pitch "
                                                                     "from the first second's accelerometer"})
    fallbacks += [{"what": "gyro bias drifting at the still start", "fallback": n}
                  for n in init.notes if n.startswith("gyro bias drifting")]
    if model.source == "static-segments":
        fallbacks.append({"what": "no noise model given", "fallback": "noise from the flight's own static segments; "
                                                                      "unresolved terms from a conservative default"})
    fallbacks += [{"what": "noise model for another rate", "fallback": n} for n in model.notes if "made for" in n]
    if truth is None:
        fallbacks.append({"what": "no ground truth", "fallback": "heading starts at zero; no error metrics"})
    result["fallbacks"] = fallbacks
    if truth is not None:
        m, q_true = interpolate_quaternions(t_truth, q_truth, t)
        for name, (q, _, _, P) in est.items():
            result["estimators"][name] = metrics(t[m], q[m], q_true, P[m] if P is not None else None)
        result["truth"] = "truth.parquet"
        result["truth_alignment"] = alignment
    else:
        result["truth"] = None
        result["notes"] = result.get("notes", []) + ["no ground truth: no error metrics; compare the estimators"]
    write_json(result, out / "metrics.json")
    return result


FUSE_CODE = ("stages/fuse.py", "pipeline/estimation", "pipeline/calib", "pipeline/so3.py")


def main() -> None:
    params = load_params("fuse")
    flights = sorted(flight_logs())
    src, flow_root = Path(params.get("input", "data/flights")), Path(params.get("flow", "data/flow"))
    dst = Path(params.get("output", "data/fuse"))
    noise = Path(params["noise"]) if params.get("noise") else None
    prune(dst, "fuse", set(flights))

    def one(name: str) -> str | None:
        flight, flow_dir, out = src / name, flow_root / name, dst / name
        inputs = {n: file_digest(flight / n) for n in ("imu.parquet", "truth.parquet", PX4_ATTITUDE)}
        inputs |= {"flow.parquet": file_digest(flow_dir / "flow.parquet"), "noise": file_digest(noise) if noise else None,
                   "keyframes.parquet": file_digest(flow_dir / "keyframes.parquet")}
        key = flight_key("fuse", inputs, params, FUSE_CODE)
        if is_current(out, "fuse", key):
            return None
        r = run_fuse(flight, noise, datasheet=params.get("noise_datasheet"), values=params.get("noise_values"),
                     flow_dir=flow_dir, out_dir=out)
        write_key(out, "fuse", key)
        rm = {k: round(v["rmse_deg"]["total"], 3) for k, v in r["estimators"].items()}
        return f"{name}: total-angle RMSE [deg] {json.dumps(rm)} -> {out}/"

    run_flights("fuse", flights, one)


if __name__ == "__main__":
    run_stage(main)
