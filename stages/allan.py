"""DVC stage ``allan``: static segments, Allan deviation, five-term fit, Kalibr yaml and plot.

Reads a per-flight folder (``imu.parquet``, ``meta.json``) and writes ``static_segments.parquet``,
``allan.parquet``, ``imu_noise.yaml``, ``kalibr_imu.yaml`` and ``allan.png`` to the output folder,
every file through a temporary name. ``run_allan`` is also what ``flightfuse allan`` calls.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.calib.calibrate import calibrate_columns
from pipeline.calib.outputs import ALLAN_UNITS, allan_table, imu_noise_doc, kalibr_doc
from pipeline.errors import FlightfuseError
from pipeline.report.allan_plot import plot_allan
from pipeline.tables import write_table, write_yaml
from stages.common import file_digest, flight_key, is_current, load_params, run_stage, write_key


class ParquetColumns:
    """imu.parquet as a column source for calibrate_columns: one column read at a time, row group by
    row group into one preallocated array (reading a whole table would hold all of it, twice)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.n = pq.ParquetFile(path).metadata.num_rows

    def _read(self, name: str, dtype) -> np.ndarray:
        out = np.empty(self.n, dtype=dtype)
        pf = pq.ParquetFile(self.path, pre_buffer=False)
        i = 0
        for batch in pf.iter_batches(batch_size=1 << 20, columns=[name]):
            a = batch.column(0).to_numpy(zero_copy_only=False)
            out[i: i + a.size] = a
            i += a.size
        return out

    def times(self) -> np.ndarray:
        return self._read("t_ns", np.int64)

    def column(self, name: str) -> np.ndarray:
        return self._read(name, np.float64)


def load_imu(flight_dir: Path) -> tuple[ParquetColumns, dict]:
    path = flight_dir / "imu.parquet"
    if not path.exists():
        raise FlightfuseError(f"{flight_dir}: no imu.parquet (run flightfuse ingest first, or pass a log)")
    meta_path = flight_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return ParquetColumns(path), meta


def run_allan(source: Path, out_dir: Path, taus: int = 100, min_segment_s: float = 10.0,
              min_static_s: float = 60.0) -> dict:
    """Calibrate from a per-flight folder or a log (ingested to a temporary folder first)."""
    source = Path(source)
    tmp_ingest = None
    try:
        if not (source.is_dir() and (source / "imu.parquet").exists()):
            from pipeline.formats.ingest import ingest

            tmp_ingest = Path(tempfile.mkdtemp(prefix="flightfuse-allan-"))
            ingest(source, tmp_ingest / "flight")
            flight = tmp_ingest / "flight"
        else:
            flight = source
        columns, meta = load_imu(flight)
        res = calibrate_columns(columns, taus_count=taus, min_segment_s=min_segment_s, min_static_s=min_static_s)
        src = {"input": str(source), "log": meta.get("source", {}).get("path"),
               "sha256": meta.get("source", {}).get("sha256"), "imu_topic": meta.get("imu", {}).get("topic")}
        noise = imu_noise_doc(res, src)
        table = allan_table(res)
        out_dir = Path(out_dir)
        stage_dir = Path(tempfile.mkdtemp(prefix=".allan.", dir=out_dir.parent if out_dir.parent.exists() else None))
        try:
            segs = pa.table({"start_ns": pa.array([s.start_ns for s in res.segments], pa.int64()),
                             "end_ns": pa.array([s.end_ns for s in res.segments], pa.int64()),
                             "samples": pa.array([s.samples for s in res.segments], pa.int64())})
            write_table(segs, stage_dir / "static_segments.parquet", {"start_ns": "ns", "end_ns": "ns"})
            write_table(table, stage_dir / "allan.parquet", ALLAN_UNITS)
            write_yaml(noise, stage_dir / "imu_noise.yaml",
                       header="flightfuse IMU noise model from Allan variance (IEEE Std 952 five-term fit).")
            write_yaml(kalibr_doc(res, src["imu_topic"] or "/imu"), stage_dir / "kalibr_imu.yaml",
                       header="Kalibr imu.yaml. Per-sensor values are the largest axis (conservative); random walk\n"
                              "is the fitted K, or its 95 % upper bound where the data cannot resolve it.")
            plot_allan(table, noise, stage_dir / "allan.png", title=f"Allan deviation: {source.name}")
            out_dir.mkdir(parents=True, exist_ok=True)
            for p in stage_dir.iterdir():
                p.replace(out_dir / p.name)
        finally:
            shutil.rmtree(stage_dir, ignore_errors=True)
        return noise
    finally:
        if tmp_ingest is not None:
            shutil.rmtree(tmp_ingest, ignore_errors=True)


ALLAN_CODE = ("stages/allan.py", "pipeline/calib", "pipeline/report/allan_plot.py")


def main() -> None:
    params = load_params("allan")
    cal = load_params("calibration", default=None)
    if not cal:
        print("allan: no calibration log in params.yaml: nothing to do (fuse falls back to its own noise source)")
        return
    source = Path(params.get("input", "data/flights")) / cal.get("name", "static")
    out = Path(params["output"])
    key = flight_key("allan", {n: file_digest(source / n) for n in ("imu.parquet",)}, params, ALLAN_CODE)
    if is_current(out, "allan", key):
        print(f"allan: {source} unchanged, skipped")
        return
    noise = run_allan(source, out, taus=int(params.get("taus", 100)),
                      min_segment_s=float(params.get("min_segment_s", 10.0)),
                      min_static_s=float(params.get("min_static_s", 60.0)))
    write_key(out, "allan", key)
    g, a = noise["gyro"]["filter"], noise["accel"]["filter"]
    print(f"allan: {noise['static_seconds']:.0f} s static in {noise['segments']} segment(s); gyro N={g['white']:.3g} "
          f"B={g['bias_instability']:.3g}; accel N={a['white']:.3g} B={a['bias_instability']:.3g} -> {out}/")


if __name__ == "__main__":
    run_stage(main)
