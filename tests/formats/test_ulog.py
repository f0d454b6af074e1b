"""PX4 ULog logs (../shared/data/px4/: a real flight and two SITL logs from pyulog's test data): values
against pyulog's own, the FRD/NED -> FLU/ENU conversion, PX4's estimate as a peer, cut and corrupt
copies, the CLI end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyulog import ULog

from pipeline.errors import LogFormatError
from pipeline.estimation.fuse import tilt_errors
from pipeline.formats.ingest import ingest
from pipeline.formats.summary import summarize
from pipeline.formats.ulog import read_ulog

PX4 = Path(__file__).resolve().parents[3] / "shared" / "data" / "px4"
REAL = PX4 / "sample.ulg"
SITL = PX4 / "sample_logging_tagged_and_default_params.ulg"
EVENTS = PX4 / "sample_px4_events.ulg"

needs_px4 = pytest.mark.skipif(not PX4.is_dir(), reason="../shared/data/px4/ is not beside the clone")


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).with_name("flightfuse")), *args], capture_output=True, text=True)


@needs_px4
@pytest.mark.parametrize("log", [REAL, SITL, EVENTS], ids=lambda p: p.stem)
def test_imu_equals_pyulogs_sensor_combined_in_flu_and_ns(log, tmp_path):
    meta = ingest(log, tmp_path / "f")
    imu = pq.read_table(tmp_path / "f" / "imu.parquet").to_pandas()
    ref = ULog(str(log), ["sensor_combined"]).get_dataset("sensor_combined").data
    assert meta["format"] == "ulog" and meta["imu"]["source"]["topics"] == "sensor_combined"
    np.testing.assert_array_equal(imu["t_ns"].to_numpy(), ref["timestamp"].astype(np.int64) * 1000)
    sign = np.array([1.0, -1.0, -1.0])  # FRD -> FLU
    for i, a in enumerate("xyz"):
        np.testing.assert_array_equal(imu[f"gyro_{a}"].to_numpy(), sign[i] * ref[f"gyro_rad[{i}]"].astype(np.float64))
        np.testing.assert_array_equal(imu[f"accel_{a}"].to_numpy(),
                                      sign[i] * ref[f"accelerometer_m_s2[{i}]"].astype(np.float64))
    assert pq.read_table(tmp_path / "f" / "imu.parquet").schema.field("gyro_x").metadata[b"unit"] == b"rad/s"


@needs_px4
def test_frames_on_the_ground_and_pxs_estimate_agree_with_ours(tmp_path):
    """Before take-off the vehicle stands level-ish: FLU's z reads +g; PX4's attitude, converted from
    FRD -> NED to FLU -> ENU, has the same tilt as the accelerometer's."""
    ingest(REAL, tmp_path / "f")
    imu = pq.read_table(tmp_path / "f" / "imu.parquet").to_pandas()
    first = imu.iloc[:200]
    assert first["accel_z"].mean() > 9.0
    att = pq.read_table(tmp_path / "f" / "px4_attitude.parquet").to_pandas()
    q = att[["qw", "qx", "qy", "qz"]].to_numpy()[:20]
    from scipy.spatial.transform import Rotation

    up_px4 = Rotation.from_quat(q, scalar_first=True).inv().apply([0.0, 0.0, 1.0])  # world up in body axes
    f = first[["accel_x", "accel_y", "accel_z"]].to_numpy().mean(axis=0)
    angle = np.degrees(np.arccos(np.clip(up_px4 @ (f / np.linalg.norm(f)), -1, 1)))
    assert angle.max() < 1.0, angle


@needs_px4
def test_sitl_ground_truth_and_px4_ekf2_as_a_peer(tmp_path):
    r = cli("ingest", str(SITL), "-o", str(tmp_path / "f"))
    assert r.returncode == 0, r.stderr
    assert "truth" in r.stdout and "px4" in r.stdout
    truth = pq.read_table(tmp_path / "f" / "truth.parquet").to_pandas()
    assert len(truth) > 1000 and np.isfinite(truth[["px", "py", "pz"]].to_numpy()).all()
    r = cli("fuse", str(tmp_path / "f"))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "f" / "metrics.json").read_text())
    est = doc["estimators"]
    assert {"ahrs", "ahrs_smoothed", "vqf_offline", "px4_ekf2"} <= set(est)
    # PX4's EKF2 against SITL's truth: well under a degree of tilt (measured 0.22; ours 0.20).
    assert est["px4_ekf2"]["rmse_deg"]["tilt"] < 0.5 and est["ahrs"]["rmse_deg"]["tilt"] < 0.5
    r = cli("report", str(tmp_path / "f"))
    assert r.returncode == 0, r.stderr
    assert "not ground truth" in (tmp_path / "f" / "report.html").read_text()


@needs_px4
def test_an_imu_instance_is_taken_when_asked(tmp_path):
    meta = ingest(SITL, tmp_path / "f", imu_instance=1)
    assert meta["imu"]["source"]["topics"] == "sensor_gyro + sensor_accel" and meta["imu"]["source"]["instance"] == 1
    ref = [d for d in ULog(str(SITL), ["sensor_gyro"]).data_list if d.multi_id == 1][0].data
    imu = pq.read_table(tmp_path / "f" / "imu.parquet").to_pandas()
    t_ref = np.where(ref["timestamp_sample"] > 0, ref["timestamp_sample"], ref["timestamp"]).astype(np.int64) * 1000
    keep = np.isin(t_ref, imu["t_ns"].to_numpy())  # a gyro sample before the first accelerometer one is left out
    assert keep.sum() == len(imu) >= len(t_ref) - 1
    np.testing.assert_array_equal(imu["gyro_y"].to_numpy(), -ref["y"].astype(np.float64)[keep])
    with pytest.raises(LogFormatError, match="no IMU instance 7"):
        ingest(SITL, tmp_path / "g", imu_instance=7)


@needs_px4
def test_a_cut_log_gives_every_complete_message_before_the_cut(tmp_path):
    data = REAL.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: len(data) * 6 // 10 + 7])  # mid-message, as power loss leaves it
    warnings: list[str] = []
    ingest(cut, tmp_path / "f", warn=warnings.append)
    full = pq.read_table(_ingested(REAL, tmp_path / "full") / "imu.parquet").column("t_ns").to_numpy()
    part = pq.read_table(tmp_path / "f" / "imu.parquet").column("t_ns").to_numpy()
    ref = ULog(str(cut), ["sensor_combined"]).get_dataset("sensor_combined").data["timestamp"]
    assert part.size == ref.size and 0.5 * full.size < part.size < full.size
    np.testing.assert_array_equal(part, full[: part.size])
    assert any("cut" in w and "incomplete message" in w for w in warnings), warnings


def _ingested(log: Path, out: Path) -> Path:
    if not (out / "imu.parquet").exists():
        ingest(log, out)
    return out


@needs_px4
@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=st.floats(0.05, 0.95), length=st.integers(1, 4096), kind=st.sampled_from(["zero", "flip", "insert"]))
def test_damaged_ulog_never_tracebacks_nor_half_writes(tmp_path, start, length, kind):
    data = bytearray(EVENTS.read_bytes())
    at = int(start * len(data))
    if kind == "zero":
        data[at:at + length] = bytes(min(length, len(data) - at))
    elif kind == "flip":
        data[at] ^= 0xFF
    else:
        data[at:at] = bytes(range(256)) * (length // 256 + 1)
    log = tmp_path / f"damaged_{kind}_{at}_{length}.ulg"
    log.write_bytes(bytes(data))
    out = tmp_path / f"out_{kind}_{at}_{length}"
    r = cli("ingest", str(log), "-o", str(out))
    if r.returncode == 0:
        assert (out / "imu.parquet").exists() and (out / "meta.json").exists()
    else:
        assert r.stderr.startswith("error:") and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not out.exists() or not any(out.iterdir())


@needs_px4
def test_inspect_lists_topics_with_instances():
    s = summarize(SITL)
    names = {t.topic for t in s.topics}
    assert {"sensor_gyro[0]", "sensor_gyro[1]", "sensor_gyro[2]", "sensor_combined[0]"} <= names
    assert s.format == "ulog" and 10.0 < s.duration_s < 12.0
    c = read_ulog(SITL)
    assert c.truth is not None and c.px4_attitude is not None


def test_fifo_messages_unpack_into_samples_in_order():
    """sensor_gyro_fifo / sensor_accel_fifo: int16 arrays times scale, dt apart, the newest sample at
    timestamp_sample, only the valid ones (none of the shared logs has them: a known answer here)."""
    from pipeline.formats.ulog import _samples

    d = {"timestamp": np.array([10000, 20000]), "timestamp_sample": np.array([9000, 19000]),
         "dt": np.array([1000.0, 1000.0]), "scale": np.array([0.5, 0.5]), "samples": np.array([3, 2])}
    for a, base in zip("xyz", (1, 10, 100)):
        for j in range(4):
            d[f"{a}[{j}]"] = np.array([base * (j + 1), base * (j + 5)])
    t, v = _samples(d)
    np.testing.assert_array_equal(t, [7000, 8000, 9000, 18000, 19000])
    np.testing.assert_array_equal(v[:, 0], [0.5, 1.0, 1.5, 2.5, 3.0])
    np.testing.assert_array_equal(v[:, 2], [50.0, 100.0, 150.0, 250.0, 300.0])
