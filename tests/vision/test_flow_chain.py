"""The flow chain on a simulated 20 fps flight: accuracy against the true rotations, and flags."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from pipeline.formats.ingest import ingest
from pipeline.sim.simulate import simulate
from pipeline.vision.decode import to_gray
from pipeline.vision.flow import CameraModel, compute_flow
from pipeline.vision.gyro_prior import GyroAttitude, static_bias
from tests.conftest import short_flight


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("flow")
    truth = simulate(short_flight(70.0, fps=20.0, texel_m=0.02), root / "f.mcap")
    ingest(root / "f.mcap", root / "f")
    imu = pd.read_parquet(root / "f" / "imu.parquet")
    cam = yaml.safe_load((root / "f" / "camera.yaml").read_text())["cam0"]
    t, g = imu["t_ns"].to_numpy(), imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    gyro = GyroAttitude.from_imu(t, g, static_bias(t, g))

    def frames():
        for b in pq.ParquetFile(root / "f" / "frames.parquet").iter_batches(batch_size=64):
            c = b.to_pydict()
            for i in range(len(c["t_ns"])):
                yield c["t_ns"][i], to_gray(c["encoding"][i], c["data"][i], c["width"][i], c["height"][i], c["step"][i])

    res = compute_flow(frames(), CameraModel.from_camchain(cam), gyro)
    tr = pd.read_parquet(root / "f" / "truth.parquet")
    tt = tr["t_ns"].to_numpy()
    slerp = Slerp((tt - tt[0]) * 1e-9, Rotation.from_quat(tr[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True))
    shift = int(round((truth["camera"]["timeshift_cam_imu_s"] - res.time_offset_s) * 1e9))  # judge on the true clock
    span = (tt[-1] - tt[0]) * 1e-9
    a = slerp(np.clip((res.t0_ns + shift - tt[0]) * 1e-9, 0, span))
    b = slerp(np.clip((res.t1_ns + shift - tt[0]) * 1e-9, 0, span))
    err = np.degrees(np.linalg.norm((a.inv() * b).as_rotvec() - res.rotvec, axis=1))
    return res, err, truth


def test_flow_rotations_are_accurate_where_ok(flow_run):
    res, err, _ = flow_run
    ok = res.ok
    assert ok.mean() > 0.5
    assert np.median(err[ok]) <= 0.01


def test_every_bad_measurement_is_flagged(flow_run):
    res, err, _ = flow_run
    assert not np.any((err > 1.0) & res.ok)
    assert all(r for r, o in zip(res.reason, res.ok) if not o)  # a reason for every flag


def test_the_blurry_static_start_on_the_ground_is_mostly_flagged(flow_run):
    res, err, truth = flow_run
    t = (res.t0_ns - res.t0_ns[0]) * 1e-9
    first = t < 5.0  # 0.3 m above a ground texture with 2 cm texels: little usable texture
    assert res.ok[first].mean() < 0.5
    # What passes the gates there is close to the true (zero) rotation.
    assert np.all(err[first & res.ok] < 0.15)
