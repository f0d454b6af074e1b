"""DVC stage ``report``: per flight, report.html (self-contained) with the comparison PNGs, a TUM
trajectory and an MCAP of the estimated attitude; across flights, summary.parquet, index.html, the
DVC metrics file and plots. ``run_report`` and ``write_batch_report`` are what the CLI calls."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FlightfuseError
from pipeline.estimation.fuse import ESTIMATORS
from pipeline.report.exports import write_attitude_mcap, write_tum
from pipeline.report.flight_plots import plot_attitude, plot_batch_rmse, plot_bias, plot_errors, plot_tilt_updates
from pipeline.report.html import batch_report, flight_report
from pipeline.tables import atomic_path, column_values, write_json, write_table
from stages.common import (file_digest, flight_logs, flight_key, is_current, load_params, prune, run_flights, run_stage,
                           write_key)

REPORT_CODE = ("stages/report.py", "pipeline/report")


def _png(path: Path, draw) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        draw(tmp)
    return path


def run_report(flight: Path, out_dir: Path | None = None, flow_dir: Path | None = None, fuse_dir: Path | None = None,
               calib_dir: Path | None = None, name: str | None = None) -> dict:
    """Report of one flight; every input folder defaults to the flight folder (the ``flightfuse run``
    layout). Returns the flight's summary row."""
    import json

    flight = Path(flight)
    out = Path(out_dir) if out_dir is not None else flight
    flow_dir = Path(flow_dir) if flow_dir is not None else flight
    fuse_dir = Path(fuse_dir) if fuse_dir is not None else flight
    name = name or flight.name
    for need in (fuse_dir / "attitude.parquet", fuse_dir / "metrics.json"):
        if not need.exists():
            raise FlightfuseError(f"{need}: missing (run flightfuse fuse first)")
    att = pq.read_table(fuse_dir / "attitude.parquet").to_pandas()
    metrics = json.loads((fuse_dir / "metrics.json").read_text())
    truth = pq.read_table(flight / "truth.parquet").to_pandas() if (flight / "truth.parquet").exists() else None
    meta = json.loads((flight / "meta.json").read_text()) if (flight / "meta.json").exists() else {}
    out.mkdir(parents=True, exist_ok=True)

    images = [("Attitude of every estimator" + (" and the truth" if truth is not None else ""),
               _png(out / "attitude.png", lambda p: plot_attitude(att, truth, p, title=f"Attitude: {name}")))]
    if truth is not None:
        images.append(("Error over time with the filters' 3-sigma bounds",
                       _png(out / "error.png", lambda p: plot_errors(att, truth, p, title=f"Attitude error: {name}"))))
    images.append(("Gyro bias estimates", _png(out / "bias.png", lambda p: plot_bias(att, p, title=f"Gyro bias: {name}"))))
    if (fuse_dir / "updates.parquet").exists():
        upd = pq.read_table(fuse_dir / "updates.parquet").to_pandas()
        images.append(("Where the fused tilt came from: camera (ground normal) and accelerometer updates",
                       _png(out / "updates.png", lambda p: plot_tilt_updates(upd, p, title=f"Fused filter updates: {name}"))))
    if (flow_dir / "flow.parquet").exists():
        from pipeline.report.flow_plot import plot_flow_quality

        table = pq.read_table(flow_dir / "flow.parquet")
        columns = {c: column_values(table, c) for c in table.column_names if c not in ("method", "reason")}
        images.append(("Optical-flow quality", _png(out / "flow_quality.png", lambda p: plot_flow_quality(columns, p))))
    if calib_dir is not None and (Path(calib_dir) / "allan.png").exists():
        images.append(("Allan deviation of the calibration log, with the five-term fit", Path(calib_dir) / "allan.png"))

    best = "fused" if "fused" in set(att["estimator"]) else "ahrs"
    write_tum(att, best, truth, out / "trajectory.tum")
    topics = write_attitude_mcap(att, truth, out / "attitude.mcap")
    src = meta.get("source", {})
    facts = [("log", src.get("path", "-")), ("sha256", src.get("sha256", "-")),
             ("noise model", f"{metrics.get('noise', {}).get('source', '-')}: {metrics.get('noise_source', '-')}"),
             ("heading", metrics.get("initialisation", {}).get("heading", "-")),
             ("flow pairs ok", "-" if not metrics.get("flow") else f"{metrics['flow']['ok']} of {metrics['flow']['pairs']}"
              + (f" (+{metrics['flow']['axial_only']} about the optical axis only)" if metrics["flow"].get("axial_only") else "")),
             ("exports", f"trajectory.tum ({best}), attitude.mcap ({', '.join(topics)})"),
             ("frames", "quaternions w,x,y,z body FLU -> world ENU; errors about body axes")]
    if "px4_ekf2" in set(att["estimator"]):
        facts.append(("px4_ekf2", "PX4's own attitude estimate (EKF2) from the log's vehicle_attitude: a peer "
                                  "shown beside the others, not ground truth"))
    with atomic_path(out / "report.html", suffix=".html") as tmp:
        tmp.write_text(flight_report(name, metrics, images, facts))
    return summary_row(name, metrics, meta)


def summary_row(name: str, metrics: dict, meta: dict | None = None) -> dict:
    row = {"flight": name, "noise_source": metrics.get("noise", {}).get("source"),
           "flow_pairs_ok": (metrics.get("flow") or {}).get("ok"),
           "duration_s": (meta or {}).get("imu", {}).get("duration_s")}
    for est, m in metrics.get("estimators", {}).items():
        row[f"rmse_total_{est}"] = m["rmse_deg"]["total"]
        row[f"rmse_tilt_{est}"] = m["rmse_deg"].get("tilt")
        row[f"max_total_{est}"] = m["max_deg"]["total"]
        row[f"heading_drift_{est}"] = m["heading_drift_deg_per_min"]
        if "nees_inside_95" in m:
            row[f"nees_inside_95_{est}"] = m["nees_inside_95"]
    return row


SUMMARY_UNITS = {"duration_s": "s", **{f"{p}_{e}": u for p, u in (("rmse_total", "deg"), ("rmse_tilt", "deg"), ("max_total", "deg"),
                                                                   ("heading_drift", "deg/min"))
                                       for e in ESTIMATORS}}


def write_batch_report(root: Path, rows: list[dict], failures: list[tuple[str, str]]) -> pd.DataFrame:
    """summary.parquet, rmse.png and index.html under ``root``; returns the summary table."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(rows)
    if df.empty:
        df = pd.DataFrame({"flight": pd.Series([], dtype=str)})
    write_table(pa.Table.from_pandas(df, preserve_index=False), root / "summary.parquet",
                {k: v for k, v in SUMMARY_UNITS.items() if k in df.columns})
    image = None
    if any(c.startswith("rmse_total_") for c in df.columns):
        image = _png(root / "rmse.png", lambda p: plot_batch_rmse(df, p))
    columns = [c for c in df.columns if c != "flight"]
    with atomic_path(root / "index.html", suffix=".html") as tmp:
        tmp.write_text(batch_report(df.to_dict("records"), columns, failures, image))
    return df


def main() -> None:
    params = load_params("report")
    flights = sorted(flight_logs())
    src = Path(params.get("input", "data/flights"))
    flow_root, fuse_root = Path(params.get("flow", "data/flow")), Path(params.get("fuse", "data/fuse"))
    calib = Path(params.get("calib", "data/calib"))
    dst = Path(params.get("output", "data/report"))
    prune(dst, "report", set(flights))
    rows: dict[str, dict] = {}

    def one(name: str) -> str | None:
        import json

        inputs = {"attitude": file_digest(fuse_root / name / "attitude.parquet"),
                  "metrics": file_digest(fuse_root / name / "metrics.json"),
                  "flow": file_digest(flow_root / name / "flow.parquet"),
                  "allan_png": file_digest(calib / "allan.png"), "truth": file_digest(src / name / "truth.parquet")}
        key = flight_key("report", inputs, params, REPORT_CODE)
        out = dst / name
        if is_current(out, "report", key):
            meta = json.loads((src / name / "meta.json").read_text())
            rows[name] = summary_row(name, json.loads((fuse_root / name / "metrics.json").read_text()), meta)
            return None
        rows[name] = run_report(src / name, out, flow_root / name, fuse_root / name, calib, name)
        write_key(out, "report", key)
        return f"{name}: {out}/report.html"

    run_flights("report", flights, one)
    df = write_batch_report(dst, [rows[n] for n in flights], [])
    # DVC metrics and plots live outside the report folder (DVC outputs may not overlap).
    metrics = {r["flight"]: {k: v for k, v in r.items() if k != "flight" and v is not None} for r in df.to_dict("records")}
    write_json(metrics, Path(params.get("metrics", "data/metrics.json")))
    plots = Path(params.get("plots", "data/plots"))
    plots.mkdir(parents=True, exist_ok=True)
    long = df.melt(id_vars=["flight"], value_vars=[c for c in df.columns if c.startswith("rmse_total_")],
                   var_name="estimator", value_name="rmse_total_deg")
    long["estimator"] = long["estimator"].str.removeprefix("rmse_total_")
    with atomic_path(plots / "rmse.csv", suffix=".csv") as tmp:
        long.to_csv(tmp, index=False)
    if (dst / "rmse.png").exists():
        with atomic_path(plots / "rmse.png", suffix=".png") as tmp:
            shutil.copyfile(dst / "rmse.png", tmp)
    print(f"report: {dst}/index.html ({len(flights)} flight(s)); metrics {params.get('metrics', 'data/metrics.json')}")


if __name__ == "__main__":
    run_stage(main)
