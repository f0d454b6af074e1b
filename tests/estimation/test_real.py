"""The attitude estimators on real IMU recordings with motion-capture truth (../shared/data/real/,
BROAD trials and a EuRoC MAV segment), through the CLI as a user runs it: `flightfuse ingest`, then
`flightfuse fuse` with the noise a user has (the log's own still parts; EuRoC's Kalibr values).
Offline VQF (``vqf_offline``, the best offline peer) is in every metrics.json beside ours."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pipeline.estimation.fuse import tilt_errors
from pipeline.so3 import interpolate_quaternions
from pipeline.tables import write_table

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
EUROC_KALIBR = {"accelerometer_noise_density": 2.0e-3, "accelerometer_random_walk": 3.0e-3,
                "gyroscope_noise_density": 1.6968e-04, "gyroscope_random_walk": 1.9393e-05,
                "rostopic": "/imu0", "update_rate": 200.0}

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real/ is not beside the clone")


def cli(*args: str) -> None:
    exe = Path(sys.executable).with_name("flightfuse")
    proc = subprocess.run([str(exe), *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    root = tmp_path_factory.mktemp("real")
    (root / "euroc_imu.yaml").write_text(yaml.safe_dump(EUROC_KALIBR))
    done = {}

    def get(stem: str) -> Path:
        if stem not in done:
            cli("ingest", str(REAL / f"{stem}.mcap"), "-o", str(root / stem))
            done[stem] = root / stem
        return done[stem]

    get.root = root
    return get


def fuse(folder: Path, out: Path, euroc: bool = False) -> dict:
    noise = ["--noise", str(folder.parent / "euroc_imu.yaml")] if euroc else []
    cli("fuse", str(folder), *noise, "-o", str(out))
    return json.loads((out / "metrics.json").read_text())


def tilt_series(out: Path, folder: Path, estimator: str) -> tuple[np.ndarray, np.ndarray]:
    """Seconds since the first IMU sample and the per-sample tilt error [deg] of one estimator."""
    att = pq.read_table(out / "attitude.parquet").to_pandas()
    att = att[att["estimator"] == estimator]
    tr = pq.read_table(folder / "truth.parquet").to_pandas()
    t = att["t_ns"].to_numpy()
    m, q_true = interpolate_quaternions(tr["t_ns"].to_numpy(), tr[["qw", "qx", "qy", "qz"]].to_numpy(), t)
    err = np.degrees(tilt_errors(att[["qw", "qx", "qy", "qz"]].to_numpy()[m], q_true))
    return (t[m] - t[0]) * 1e-9, err


def remount_and_cut(src: Path, dst: Path, R_m: np.ndarray, start_s: float) -> None:
    """A re-mounted copy (IMU axes and truth rotated together: new = R_m old) that starts ``start_s``
    into the record."""
    dst.mkdir(parents=True, exist_ok=True)
    imu = pq.read_table(src / "imu.parquet").to_pandas()
    keep = imu["t_ns"] >= imu["t_ns"].iloc[0] + int(start_s * 1e9)
    imu = imu[keep].reset_index(drop=True)
    for s in ("gyro", "accel"):
        cols = [f"{s}_{a}" for a in "xyz"]
        imu[cols] = imu[cols].to_numpy() @ R_m.T
    units = {"t_ns": "ns"} | {f"gyro_{a}": "rad/s" for a in "xyz"} | {f"accel_{a}": "m/s^2" for a in "xyz"}
    write_table(pa.Table.from_pandas(imu, preserve_index=False), dst / "imu.parquet", units)
    tr = pq.read_table(src / "truth.parquet").to_pandas()
    tr = tr[tr["t_ns"] >= imu["t_ns"].iloc[0]].reset_index(drop=True)
    q = Rotation.from_quat(tr[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True) * Rotation.from_matrix(R_m).inv()
    tr[["qw", "qx", "qy", "qz"]] = q.as_quat(scalar_first=True)
    write_table(pa.Table.from_pandas(tr, preserve_index=False), dst / "truth.parquet", {"t_ns": "ns"})


def test_euroc_mav_flight_x_up_starting_in_motion(ingested, tmp_path):
    """EuRoC V1_02: the IMU mounted x up, no still part; before, ahrs diverged to 55 deg."""
    folder = ingested("euroc_V1_02_segment")
    doc = fuse(folder, tmp_path / "out", euroc=True)
    tilt = {k: v["rmse_deg"]["tilt"] for k, v in doc["estimators"].items()}
    print({k: round(v, 3) for k, v in tilt.items()})
    # Measured: ahrs 1.62, ahrs_smoothed 0.59, vqf_offline 1.70 (vqf 6.2, imufusion 48).
    assert tilt["ahrs"] <= tilt["vqf_offline"]
    assert tilt["ahrs_smoothed"] <= 0.5 * tilt["vqf_offline"]
    ts, err = tilt_series(tmp_path / "out", folder, "ahrs")
    after = ts >= 10.0
    assert err[after].max() < 5.0  # converged within 10 s, never above 5 deg after (measured 3.9)
    scale = doc["filters"]["ahrs"]
    assert scale["max_noise_scale"]["velocity"] <= scale["noise_scale_cap"]


def test_broad_trials_against_offline_vqf(ingested, tmp_path):
    """Two BROAD trials of other kinds: vigorous motion with rests (30, a magnet nearby: irrelevant
    without magnetometer) and slow translations (10)."""
    for stem, fwd_max, smooth_max in (("broad_30_disturbed_stationary_magnet_C", 1.1, 0.9),
                                      ("broad_10_undisturbed_slow_translation_A", 1.0, 1.02)):
        doc = fuse(ingested(stem), tmp_path / stem)
        est = doc["estimators"]
        tilt = {k: v["rmse_deg"]["tilt"] for k, v in est.items()}
        print(stem, {k: round(v, 3) for k, v in tilt.items()})
        # Measured: 30: ahrs 1.04x, smoothed 0.83x of offline VQF; 10: 0.93x, 0.99x.
        assert tilt["ahrs"] <= fwd_max * tilt["vqf_offline"]
        assert tilt["ahrs_smoothed"] <= smooth_max * tilt["vqf_offline"]
        for name in ("ahrs", "ahrs_smoothed"):
            assert est[name]["nees_tilt_inside_95"] >= 0.85, (name, est[name])
        assert doc["truth_alignment"]["applied"] is False  # BROAD's truth is in the IMU's axes already


def test_a_remounted_real_log_starting_in_motion_converges(ingested, tmp_path):
    """BROAD 09 (fast rotations) with its IMU turned x up, and again upside down, cut to start in
    the middle of its first motion (35 s): no still start, the tilt guessed from an accelerated second."""
    base = ingested("broad_09_undisturbed_fast_rotation_with_breaks_B")
    mounts = {"x_up": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]), "upside_down": np.diag([1.0, -1, -1])}
    for name, R_m in mounts.items():
        folder = tmp_path / name
        remount_and_cut(base, folder, R_m, 35.0)
        doc = fuse(folder, tmp_path / f"out_{name}")
        assert doc["initialisation"]["static_start_s"] == 0.0
        ts, err = tilt_series(tmp_path / f"out_{name}", folder, "ahrs")
        print(name, f"tilt at 10 s {err[ts >= 10][0]:.2f}, max after {err[ts >= 10].max():.2f}, "
                    f"RMSE {doc['estimators']['ahrs']['rmse_deg']['tilt']:.3f} deg")
        assert err[ts >= 10.0].max() < 5.0 and err[(ts >= 10.0) & (ts < 11.0)].max() < 2.0
