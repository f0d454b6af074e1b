"""End-to-end: the installed ``flightfuse`` command, as a user runs it."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def flightfuse(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe = shutil.which("flightfuse") or str(Path(sys.executable).with_name("flightfuse"))
    return subprocess.run([exe, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def test_help_lists_commands_with_examples():
    res = flightfuse("--help")
    assert res.returncode == 0
    assert "simulate" in res.stdout and "inspect" in res.stdout
    for cmd in ("simulate", "inspect"):
        sub = flightfuse(cmd, "--help")
        assert sub.returncode == 0 and "Examples" in sub.stdout


def test_simulate_then_inspect(tmp_path):
    log = tmp_path / "static.mcap"
    res = flightfuse("simulate", "static", str(log), "--duration", "20", "--seed", "3", "--quiet")
    assert res.returncode == 0, res.stderr
    assert log.exists() and (tmp_path / "static.mcap.truth.json").exists()
    info = flightfuse("inspect", str(log))
    assert info.returncode == 0, info.stderr
    assert "/imu/data" in info.stdout and " 4000 " in info.stdout
    assert re.search(r"(199\.9\d|200\.0\d)", info.stdout)  # rate from log times, which carry latency jitter


@pytest.mark.parametrize("content", [b"", b"hello world, not a log", b"#ROSBAG V2.0\n\x00\x00"])
def test_bad_input_is_one_clear_line(tmp_path, content):
    bad = tmp_path / "bad.bag"
    bad.write_bytes(content)
    res = flightfuse("inspect", str(bad))
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "bad.bag" in lines[0]


def test_bad_parameters_do_not_leave_partial_output(tmp_path):
    out = tmp_path / "f.mcap"
    res = flightfuse("simulate", "flight", str(out), "--duration", "20")
    assert res.returncode == 2 and "too short" in res.stderr and "Traceback" not in res.stderr
    res = flightfuse("simulate", "static", str(out), "--duration", "5", "--set", "gyro.nonsense=1")
    assert res.returncode == 2 and "unknown IMU error term" in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_ingest_and_inspect_a_truncated_log(tmp_path):
    log = tmp_path / "s.bag"
    assert flightfuse("simulate", "static", str(log), "--duration", "60", "--quiet").returncode == 0
    data = log.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    res = flightfuse("ingest", str(cut), "-o", str(tmp_path / "out"))
    assert res.returncode == 0, res.stderr
    assert "warning:" in res.stderr and "truncated" in res.stderr and "Traceback" not in res.stderr
    assert (tmp_path / "out" / "imu.parquet").exists() and (tmp_path / "out" / "meta.json").exists()
    info = flightfuse("inspect", str(cut))
    assert info.returncode == 0 and "truncated" in info.stdout + info.stderr


def test_ingest_refuses_a_non_log_without_output(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x00" * 100)
    res = flightfuse("ingest", str(bad), "-o", str(tmp_path / "out"))
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "not a flight log" in res.stderr
    assert not (tmp_path / "out").exists()


def test_allan_from_a_static_log(tmp_path):
    import yaml

    log = tmp_path / "static.mcap"
    assert flightfuse("simulate", "static", str(log), "--duration", "900", "--seed", "4", "--quiet").returncode == 0
    res = flightfuse("allan", str(log), "-o", str(tmp_path / "calib"))
    assert res.returncode == 0, res.stderr
    for name in ("allan.parquet", "imu_noise.yaml", "kalibr_imu.yaml", "allan.png", "static_segments.parquet"):
        assert (tmp_path / "calib" / name).exists(), name
    kalibr = yaml.safe_load((tmp_path / "calib" / "kalibr_imu.yaml").read_text())
    assert set(kalibr) == {"accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                           "gyroscope_random_walk", "rostopic", "update_rate"}
    truth = __import__("json").loads((tmp_path / "static.mcap.truth.json").read_text())
    n_true = max(truth["imu"]["model"]["gyro"]["white"])
    assert abs(kalibr["gyroscope_noise_density"] / n_true - 1) < 0.05
    assert kalibr["update_rate"] == 200.0 and kalibr["rostopic"] == "/imu/data"


def test_allan_on_a_log_that_never_stops_moving(tmp_path):
    log = tmp_path / "f.mcap"
    assert flightfuse("simulate", "flight", str(log), "--duration", "120", "--no-camera", "--quiet").returncode == 0
    res = flightfuse("allan", str(log), "-o", str(tmp_path / "calib"), "--min-static", "120")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "static data" in res.stderr and not (tmp_path / "calib").exists()
