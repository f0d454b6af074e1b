"""DVC stage ``ingest``: the calibration log and every flight listed in params.yaml, each to its
per-flight folder under ``ingest.output``; unchanged logs (same file size and modification time,
same parameters, same code) are skipped."""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.formats.ingest import ingest
from stages.common import flight_key, flight_logs, is_current, load_params, prune, run_flights, run_stage, write_key

INGEST_CODE = ("stages/ingest.py", "pipeline/formats")


def log_entries() -> dict[str, dict]:
    """name -> {log, imu_topic, camera_topic, truth_topic, camchain, imu_instance}: the calibration log
    (as ``calibration.name``) and every flight (stages.common.flight_logs)."""
    entries = {}
    cal = load_params("calibration", default=None)
    if cal and cal.get("log"):
        entries[cal.get("name", "static")] = {"log": cal["log"]}
    return entries | flight_logs()


def log_stat(path: str) -> dict:
    # A content hash of multi-GB logs on every `dvc repro` would cost more than it saves; size and
    # mtime change whenever a log is rewritten. meta.json records the full sha256 of what was read.
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file())
        return {str(f.relative_to(p)): [f.stat().st_size, f.stat().st_mtime_ns] for f in files}
    st = os.stat(p) if p.exists() else None
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns} if st else {"missing": True}


def main() -> None:
    params = load_params("ingest")
    root = Path(params.get("output", "data/flights"))
    entries = log_entries()
    prune(root, "ingest", set(entries))

    def one(name: str) -> str | None:
        entry = entries[name]
        key = flight_key("ingest", {"log": entry["log"], "stat": log_stat(entry["log"])}, [params, entry], INGEST_CODE)
        if is_current(root / name, "ingest", key):
            return None
        meta = ingest(entry["log"], root / name, imu_topic=entry.get("imu_topic"),
                      camera_topic=entry.get("camera_topic"), truth_topic=entry.get("truth_topic"),
                      camchain=entry.get("camchain"), imu_instance=entry.get("imu_instance"),
                      warn=lambda w: print(f"ingest {name}: warning: {w}"))
        write_key(root / name, "ingest", key)
        frames = meta["camera"]["frames"] if meta["camera"] else 0
        return f"{entry['log']} -> {root / name}/ ({meta['imu']['count']} IMU samples, {frames} frames)"

    run_flights("ingest", list(entries), one)


if __name__ == "__main__":
    run_stage(main)
