"""Helpers shared by the stage modules: reading params.yaml, reporting errors as one line."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import yaml

from pipeline.errors import FlightfuseError


_REQUIRED = object()


def load_params(section: str, path: str | Path = "params.yaml", default=_REQUIRED):
    if not Path(path).is_file():
        raise FlightfuseError(f"{path}: no such file (run the stages from the repository root)")
    params = yaml.safe_load(Path(path).read_text()) or {}
    if section not in params:
        if default is not _REQUIRED:
            return default
        raise FlightfuseError(f"{path} has no '{section}' section")
    return params[section]


def flight_logs(path: str | Path = "params.yaml") -> dict[str, dict]:
    """Every flight: name -> {log, imu_topic, camera_topic, truth_topic, camchain, imu_instance}.

    The logs are found by content in the folders of ``logs:`` (a folder or a list; a file or ROS 2 bag
    directory whose content is an MCAP, ROS 1 bag, ROS 2 bag or PX4 ULog; name = file stem), the
    calibration log left out; ``flights:`` adds per-flight overrides by name (or ``name: path`` for a
    log kept elsewhere). Adding a flight is dropping its log into a logs folder."""
    from pipeline.errors import LogFormatError
    from pipeline.formats.summary import detect_format

    folders = load_params("logs", path, default=[]) or []
    folders = [folders] if isinstance(folders, str) else list(folders)
    cal = load_params("calibration", path, default=None) or {}
    cal_log = Path(cal["log"]).resolve() if cal.get("log") else None
    found: dict[str, dict] = {}
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            if p.name.startswith(".") or (cal_log is not None and p.resolve() == cal_log):
                continue
            try:
                detect_format(p)
            except LogFormatError:
                continue  # not a log (a README, a truth.json beside a simulated log)
            name = p.name if p.is_dir() else p.stem
            if name in found:
                raise FlightfuseError(f"two logs named {name!r}: {found[name]['log']} and {p} (rename one)")
            found[name] = {"log": str(p)}
    for name, entry in (load_params("flights", path, default={}) or {}).items():
        entry = {"log": entry} if isinstance(entry, str) else dict(entry or {})
        if "log" not in entry and name not in found:
            raise FlightfuseError(f"params.yaml flights: {name!r} has overrides but no log in the logs folders")
        found[name] = found.get(name, {}) | entry
    return found


def run_stage(main: Callable[[], None]) -> None:
    """Run a stage's main; a user error is one line on stderr and exit code 2, anything else one line
    and exit code 1 (``FLIGHTFUSE_DEBUG=1`` shows the traceback)."""
    import os

    try:
        main()
    except FlightfuseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:
        if os.environ.get("FLIGHTFUSE_DEBUG"):
            raise
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)


# Per-flight keys. DVC reruns a whole stage when any of its dependencies changes; with hundreds of
# flights in one stage that must not mean reprocessing all of them. Every stage therefore writes, next
# to each flight's outputs, a key made of the digests of that flight's inputs, the stage's parameters
# and the code the stage runs, and skips a flight whose key has not changed.
REPO = Path(__file__).resolve().parent.parent


def file_digest(path: Path) -> str | None:
    import hashlib

    path = Path(path)
    if not path.exists():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def code_digest(*parts: str) -> str:
    """Digest of the Python sources under the given repo-relative files or folders."""
    import hashlib

    h = hashlib.sha256()
    for part in parts:
        p = REPO / part
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(REPO)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def flight_key(stage: str, inputs: dict, params: object, code: tuple[str, ...]) -> str:
    import hashlib
    import json

    doc = {"stage": stage, "inputs": inputs, "params": params, "code": code_digest(*code)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _key_path(out_dir: Path, stage: str) -> Path:
    return Path(out_dir) / f".flightfuse-{stage}.key"


def is_current(out_dir: Path, stage: str, key: str) -> bool:
    p = _key_path(out_dir, stage)
    return p.exists() and p.read_text().strip() == key


def write_key(out_dir: Path, stage: str, key: str) -> None:
    from pipeline.tables import atomic_path

    with atomic_path(_key_path(out_dir, stage)) as tmp:
        tmp.write_text(key + "\n")


def prune(root: Path, stage: str, keep: set[str]) -> list[str]:
    """Remove per-flight folders of ``stage`` under ``root`` that are no longer listed."""
    import shutil

    removed = []
    if Path(root).is_dir():
        for d in Path(root).iterdir():
            if d.is_dir() and d.name not in keep and _key_path(d, stage).exists():
                shutil.rmtree(d)
                removed.append(d.name)
    return removed


def run_flights(stage: str, names: list[str], one: Callable[[str], str | None]) -> None:
    """Run ``one(name)`` for every flight (it returns a line to print, or None when it skipped); a
    failing flight is reported and the others still run; the stage fails at the end if any did."""
    failed = []
    skipped = 0
    for name in names:
        try:
            line = one(name)
        except FlightfuseError as exc:
            failed.append(name)
            print(f"{stage}: {name}: error: {exc}", file=sys.stderr)
            continue
        if line is None:
            skipped += 1
        else:
            print(f"{stage}: {line}")
    if skipped:
        print(f"{stage}: {skipped} flight(s) unchanged, skipped")
    if failed:
        raise FlightfuseError(f"{stage}: {len(failed)} of {len(names)} flight(s) failed: {', '.join(failed)}")
