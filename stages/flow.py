"""DVC stage ``flow``: frames.parquet + camera.yaml + imu.parquet -> flow.parquet, keyframes.parquet
(their quality plot is the report's: stages.report).

``run_flow`` is also what ``flightfuse flow`` calls.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import yaml

from pipeline.calib.static_segments import static_segments
from pipeline.errors import FlightfuseError
from pipeline.executor import usable_cpus
from pipeline.tables import arrow_table, column_values, write_table
from pipeline.vision.decode import to_gray
from pipeline.vision.flow import CameraModel, FlowConfig, finish_flow, measure_first_pass, measure_pairs
from pipeline.vision.gyro_prior import GyroAttitude, TiltPrior, initial_tilt, static_bias
from stages.common import file_digest, flight_key, flight_logs, is_current, load_params, prune, run_flights, run_stage, write_key

FLOW_UNITS = {"t0_ns": "ns", "t1_ns": "ns", "rx": "rad", "ry": "rad", "rz": "rad", "residual_px": "px",
              "gyro_disagreement_deg": "deg", **{f"cov_{a}{b}": "rad^2" for a in "xyz" for b in "xyz"},
              **{f"normal_{a}": "1" for a in "xyz"}, **{f"dr_dn_{a}{b}": "rad" for a in "xyz" for b in "xyz"},
              **{f"translation_{a}": "1" for a in "xyz"}}
KEYFRAME_UNITS = FLOW_UNITS | {"up_x": "1", "up_y": "1", "up_z": "1", "parallax": "1",
                               **{f"up_cov_{a}{b}": "rad^2" for a in "xyz" for b in "xyz"}}


def keyframe_columns(kf: dict) -> dict:
    """keyframes.parquet's columns from the flow's keyframe measurements."""
    cols = {"t0_ns": kf["t0_ns"], "t1_ns": kf["t1_ns"], "rx": kf["rotvec"][:, 0], "ry": kf["rotvec"][:, 1],
            "rz": kf["rotvec"][:, 2]}
    for i, a_ in enumerate("xyz"):
        for j, b_ in enumerate("xyz"):
            cols[f"cov_{a_}{b_}"] = kf["cov"][:, i, j]
    cols |= {"ok": kf["ok"], "reason": kf["reason"],
             "gyro_disagreement_deg": kf["gyro_disagreement_deg"],
             "up_x": kf["up"][:, 0], "up_y": kf["up"][:, 1], "up_z": kf["up"][:, 2]}
    for i, a_ in enumerate("xyz"):
        for j, b_ in enumerate("xyz"):
            cols[f"up_cov_{a_}{b_}"] = kf["up_cov"][:, i, j]
    return cols | {"up_ok": kf["up_ok"], "up_reason": kf["up_reason"],
                   "parallax": kf["parallax"], "common": kf["common"], "inliers": kf["inliers"],
                   "residual_px": kf["residual_px"]}


def iter_frames(path: Path, undecodable: list[int], span: tuple[int, int] | None = None,
                rows: list[int] | None = None):
    """Decoded frames of frames.parquet, all or rows ``span[0]..span[1]`` (inclusive), streamed. The
    row indices of undecodable frames go to ``undecodable``, those yielded to ``rows`` (if given)."""
    # pre_buffer=False: with pyarrow's default read-ahead, iterating a multi-GB frames file keeps
    # every buffered column chunk alive (measured: 1.1 GB RSS for 12 000 JPEG frames; 190 MB without).
    pf = pq.ParquetFile(path, pre_buffer=False)
    lo, hi = span if span is not None else (0, pf.metadata.num_rows - 1)
    groups, first = [], None
    row = 0
    for g in range(pf.metadata.num_row_groups):
        n = pf.metadata.row_group(g).num_rows
        if row + n > lo and row <= hi:
            groups.append(g)
            first = row if first is None else first
        row += n
    if not groups:
        return
    index = first
    for batch in pf.iter_batches(batch_size=64, row_groups=groups):
        c = batch.to_pydict()
        for i in range(len(c["t_ns"])):
            index += 1
            if not lo <= index - 1 <= hi:
                continue
            try:
                img = to_gray(c["encoding"][i], c["data"][i], c["width"][i], c["height"][i], c["step"][i],
                              c["big_endian"][i])
            except FlightfuseError:
                undecodable.append(index - 1)
                continue
            if rows is not None:
                rows.append(index - 1)
            yield int(c["t_ns"][i]), img


def _measure_span(frames_path: Path, span: tuple[int, int], model, gyro, cfg, tilt, still, vignetting):
    undecodable: list[int] = []
    return (measure_pairs(iter_frames(frames_path, undecodable, span), model, gyro, cfg, None, tilt, still, vignetting),
            undecodable)


IMU_AXES = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
SPAN_FRAMES = 1200  # frames per independently tracked span (60 s at 20 fps)


def run_flow(flight: Path, time_offset: str | float = "auto", progress=None, out_dir: Path | None = None,
             workers: int | None = None) -> dict:
    """Flow of one per-flight folder; outputs go to ``out_dir`` (default: the flight folder)."""
    flight = Path(flight)
    out = Path(out_dir) if out_dir is not None else flight
    for name in ("frames.parquet", "camera.yaml", "imu.parquet"):
        if not (flight / name).exists():
            raise FlightfuseError(f"{flight}: no {name} (ingest a log with a camera topic first)")
    cam = (yaml.safe_load((flight / "camera.yaml").read_text()) or {}).get("cam0", {})
    if not cam.get("intrinsics"):
        raise FlightfuseError(f"{flight}/camera.yaml has no intrinsics (no CameraInfo in the log): pass "
                              "--camchain to ingest")
    model = CameraModel.from_camchain(cam)
    # ParquetFile.read, not read_table: the latter imports pyarrow.dataset and pandas (0.4 s a process).
    imu = pq.ParquetFile(flight / "imu.parquet").read(columns=["t_ns", *IMU_AXES])
    t = column_values(imu, "t_ns")
    g = np.column_stack([column_values(imu, c) for c in IMU_AXES[:3]])
    a = np.column_stack([column_values(imu, c) for c in IMU_AXES[3:]])
    gyro = GyroAttitude.from_imu(t, g, static_bias(t, g))
    tilt = None
    if initial_tilt(t, a) is not None:
        # The ground's normal prior comes from the AHRS (gyro + accelerometer gravity): its tilt does
        # not drift like the gyro's alone, and every degree of tilt error biases the flow rotation.
        # A generic consumer-MEMS noise model (the flow stage has no noise input): the filter's tilt
        # is held by gravity, so the exact values matter little; a warm-up seen at the still start
        # still raises the bias noise (pipeline.estimation.fuse.warmup_bias_psd).
        from pipeline.estimation.eskf import GyroNoise
        from pipeline.estimation.fuse import ahrs_attitude
        from pipeline.so3 import quat_from_matrix

        R_ahrs = ahrs_attitude(t, g, a, GyroNoise(2e-4, 1e-5, 5e-5, 100.0))
        tilt = TiltPrior(GyroAttitude(t, quat_from_matrix(R_ahrs)), np.eye(3), model.R_body_cam)
    # The motionless segments (as the fuse stage finds them): there the camera does not translate.
    still = np.array([[t[sg.start], t[sg.stop - 1]] for sg in static_segments(t, g, a, min_duration_s=2.0)],
                     dtype=np.int64).reshape(-1, 2)
    cfg = FlowConfig(time_offset=time_offset)
    frames_path = flight / "frames.parquet"
    n_frames = pq.ParquetFile(frames_path).metadata.num_rows
    # First the vignetting, over the flight's first moving frames (tracking only), so that every span
    # is flattened from its first frame; the leading motionless pairs are measured there once.
    first_undecodable: list[int] = []
    first_rows: list[int] = []
    first = measure_first_pass(iter_frames(frames_path, first_undecodable, rows=first_rows), model, gyro, cfg, tilt,
                               still)
    restart = first_rows[first.restart] if first_rows else n_frames - 1  # as a row of frames.parquet
    undecodable = [r for r in first_undecodable if r < restart]
    # None: too few moving frames in the whole flight, so none in any span either.
    vignetting = np.zeros(3) if first.vignetting is None else first.vignetting
    # The spans are fixed by the frame count, never by the machine: the same log gives the same
    # flow.parquet on 2 cores and on 64 (only the number of threads working through them differs).
    # Neighbouring spans share their boundary frame, so no pair is lost; tracks restart there.
    n_spans = max(1, int(np.ceil((n_frames - 1) / SPAN_FRAMES)))
    bounds = np.minimum(np.arange(n_spans + 1) * SPAN_FRAMES, n_frames - 1)
    spans = [(max(int(bounds[k]), restart), int(bounds[k + 1])) for k in range(n_spans) if bounds[k + 1] > restart]
    workers = min(workers or usable_cpus(), max(len(spans), 1))
    if len(spans) <= 1:
        pairs = first.rows
        if spans:
            pairs = pairs + measure_pairs(iter_frames(frames_path, undecodable, spans[0]), model, gyro, cfg, progress,
                                          tilt, still, vignetting)
    else:
        # Spans of the frame sequence measured concurrently in threads: OpenCV releases the GIL in
        # decoding, tracking and fitting (1.4x on 2 cores on the demo flight; spawned processes were
        # no faster once their start-up is paid, and cannot run inside Dask's daemonic workers).
        with ThreadPoolExecutor(workers) as pool:
            parts = list(pool.map(lambda sp: _measure_span(frames_path, sp, model, gyro, cfg, tilt, still, vignetting),
                                  spans))
        undecodable += [r for part in parts for r in part[1]]
        pairs = first.rows + [r for part in parts for r in part[0]]
    res = finish_flow(pairs, model, gyro, cfg)
    if res.t0_ns.size == 0:
        raise FlightfuseError(f"{flight}: fewer than two decodable frames")
    cols = {"t0_ns": res.t0_ns, "t1_ns": res.t1_ns, "rx": res.rotvec[:, 0], "ry": res.rotvec[:, 1],
            "rz": res.rotvec[:, 2]}
    for i, a_ in enumerate("xyz"):
        for j, b_ in enumerate("xyz"):
            cols[f"cov_{a_}{b_}"] = res.cov[:, i, j]
    cols |= {"tracks": res.tracks, "inliers": res.inliers, "residual_px": res.residual_px,
             "method": res.method, "ok": res.ok,
             "axial_ok": res.axial_ok, "reason": res.reason,
             "gyro_disagreement_deg": res.gyro_disagreement_deg, "flattened": res.flattened}
    for i, a_ in enumerate("xyz"):
        cols[f"normal_{a_}"] = res.normal_prior[:, i]
        for j, b_ in enumerate("xyz"):
            cols[f"dr_dn_{a_}{b_}"] = res.normal_sensitivity[:, i, j]
        # The camera's displacement over the pair over its distance to the ground (u = t/d, -R_bc u).
        cols[f"translation_{a_}"] = res.translation[:, i]

    summary = {
        "pairs": int(res.ok.size), "ok": int(res.ok.sum()),
        "axial_ok": int(res.axial_ok.sum()),  # zooming: about the optical axis only
        "keyframes": int(res.keyframes["ok"].size),
        "keyframe_rotations_ok": int(res.keyframes["ok"].sum()), "ground_normals_ok": int(res.keyframes["up_ok"].sum()),
        "time_offset_s": res.time_offset_s, "time_offset_source": res.time_offset_source,
        "time_offset_estimate_s": None if not np.isfinite(res.time_offset_estimate_s) else res.time_offset_estimate_s,
        "time_offset_estimate_sigma_s": None if not np.isfinite(res.time_offset_sigma_s) else res.time_offset_sigma_s,
        "camera_yaml_timeshift_s": model.timeshift_s, "tilt_prior": tilt is not None,
        "optical_axis_body": [float(v) for v in model.R_body_cam[:, 2]],  # the camera's z axis in the body frame
        "camera_position_body_m": [float(v) for v in model.position_body_m],  # its optical centre [m]
        "undecodable_frames": len(undecodable),
        "vignetting_log_coeffs": res.vignetting,  # the flight's (stage: one first pass): log V = a x^2 + b y^2 + c r^4 (pipeline.vision.vignetting)
        "frame": "body FLU; rotation vector of R_b0b1 (body at t1 relative to body at t0); times on the IMU clock",
    }
    write_table(arrow_table(keyframe_columns(res.keyframes)), out / "keyframes.parquet", KEYFRAME_UNITS, metadata={
        "frame": "body FLU; rotation vector of R_b0b1 from keyframe (t0) to frame (t1), chained; up_*: world up "
                 "in the body frame at t1 from the ground plane's normal; times on the IMU clock"})
    write_table(arrow_table(cols), out / "flow.parquet", FLOW_UNITS, metadata=summary)
    # The quality plot is the report's, drawn from flow.parquet (stages.report): a plot is reproducible
    # from the saved results, and the flow process imports no matplotlib (0.5-1 s of every run).
    (out / "flow_quality.png").unlink(missing_ok=True)  # an earlier version's, which would no longer match
    return summary


FLOW_CODE = ("stages/flow.py", "pipeline/vision", "pipeline/estimation", "pipeline/so3.py")


def flow_inputs(flight: Path) -> dict:
    # frames.parquet can be gigabytes: its content is pinned by meta.json (source hash, counts).
    return {n: file_digest(flight / n) for n in ("meta.json", "camera.yaml", "imu.parquet")}


def main() -> None:
    params = load_params("flow")
    flights = sorted(flight_logs())
    src, dst = Path(params.get("input", "data/flights")), Path(params.get("output", "data/flow"))
    prune(dst, "flow", set(flights))

    def one(name: str) -> str | None:
        flight, out = src / name, dst / name
        key = flight_key("flow", flow_inputs(flight), params, FLOW_CODE)
        if is_current(out, "flow", key):
            return None
        if not (flight / "frames.parquet").exists():
            for stale in ("flow.parquet", "keyframes.parquet", "flow_quality.png"):
                (out / stale).unlink(missing_ok=True)
            line = f"{name}: no camera frames, no flow"
        else:
            s = run_flow(flight, params.get("time_offset", "auto"), out_dir=out)
            axial = f" (+{s['axial_ok']} zooming, about the optical axis only)" if s["axial_ok"] else ""
            line = (f"{name}: {s['ok']} of {s['pairs']} pairs ok{axial}; camera-IMU offset {s['time_offset_s'] * 1e3:.1f} ms "
                    f"({s['time_offset_source']}) -> {out}/")
        write_key(out, "flow", key)
        return line

    run_flights("flow", flights, one)


if __name__ == "__main__":
    run_stage(main)
