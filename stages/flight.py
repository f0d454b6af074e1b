"""Every stage for one flight into one folder (what ``flightfuse run`` and each task of
``flightfuse batch`` do): ingest -> flow (when the log has a camera) -> fuse -> report.

The folder then holds the per-flight files of every stage side by side (imu.parquet ... flow.parquet,
attitude.parquet, metrics.json, report.html, trajectory.tum, attitude.mcap); a calibration log, if
given, is calibrated into ``calib/`` beside them. Returns the flight's summary row with the seconds
each stage took.
"""

from __future__ import annotations

import time
from pathlib import Path

from pipeline.errors import FlightfuseError


def calibrate_log(static_log: Path, out_dir: Path) -> Path:
    """Allan calibration of a static log into ``out_dir``; returns the imu_noise.yaml path."""
    from stages.allan import run_allan

    run_allan(Path(static_log), Path(out_dir))
    return Path(out_dir) / "imu_noise.yaml"


def process_flight(log: str | Path, out_dir: str | Path, noise: str | Path | None = None,
                   datasheet: str | None = None, values: dict | None = None, time_offset: str | float = "auto",
                   calib_dir: str | Path | None = None, progress=None) -> dict:
    from pipeline.formats.ingest import ingest
    from stages.flow import run_flow
    from stages.fuse import run_fuse
    from stages.report import run_report

    log, out = Path(log), Path(out_dir)
    say = progress or (lambda stage: None)
    timings: dict[str, float] = {}
    warnings: list[str] = []

    t0 = time.perf_counter()
    say("ingest")
    meta = ingest(log, out, warn=warnings.append)
    timings["ingest_s"] = time.perf_counter() - t0
    if meta.get("camera") and (out / "frames.parquet").exists():
        t0 = time.perf_counter()
        say("flow")
        try:
            run_flow(out, time_offset)
        except FlightfuseError as exc:
            warnings.append(f"flow: {exc}; fused without flow")
            (out / "flow.parquet").unlink(missing_ok=True)
            (out / "keyframes.parquet").unlink(missing_ok=True)
        timings["flow_s"] = time.perf_counter() - t0
    else:
        (out / "flow.parquet").unlink(missing_ok=True)
        (out / "keyframes.parquet").unlink(missing_ok=True)
    t0 = time.perf_counter()
    say("fuse")
    run_fuse(out, Path(noise) if noise else None, datasheet=datasheet, values=values)
    timings["fuse_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("report")
    row = run_report(out, calib_dir=Path(calib_dir) if calib_dir else None, name=out.name)
    timings["report_s"] = time.perf_counter() - t0
    row |= timings
    row["warnings"] = len(warnings)
    row["log"] = str(log)
    return row
