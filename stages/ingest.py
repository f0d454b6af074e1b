"""DVC stage ``ingest``: every log listed in params.yaml to its per-flight folder."""

from __future__ import annotations

from pathlib import Path

from pipeline.formats.ingest import ingest
from stages.common import load_params, run_stage


def main() -> None:
    params = load_params("ingest")
    root = Path(params.get("root", "data/flights"))
    for name, entry in (params.get("logs") or {}).items():
        entry = entry if isinstance(entry, dict) else {"log": entry}
        meta = ingest(entry["log"], root / name, imu_topic=entry.get("imu_topic"),
                      camera_topic=entry.get("camera_topic"), truth_topic=entry.get("truth_topic"),
                      camchain=entry.get("camchain"), warn=lambda w, n=name: print(f"ingest {n}: warning: {w}"))
        frames = meta["camera"]["frames"] if meta["camera"] else 0
        print(f"ingest: {entry['log']} -> {root / name}/ ({meta['imu']['count']} IMU samples, {frames} frames)")


if __name__ == "__main__":
    run_stage(main)
