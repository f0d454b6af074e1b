"""End-to-end: `flightfuse run` on one flight, `flightfuse batch` on a Dask cluster with a corrupt log."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.estimation.fuse import ESTIMATORS
from pipeline.sim.simulate import SimConfig, simulate
from tests.conftest import short_flight
from tests.test_cli import flightfuse


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    simulate(short_flight(60.0), root / "flight.mcap")
    simulate(SimConfig(kind="static", duration_s=300.0, seed=3, camera=False, truth=False), root / "static.mcap")
    res = flightfuse("run", str(root / "flight.mcap"), "-o", str(root / "out"), "--calibration", str(root / "static.mcap"))
    assert res.returncode == 0, res.stderr
    return root / "out", res


def test_run_writes_every_stage_and_a_self_contained_report(run_dir):
    out, res = run_dir
    for name in ("imu.parquet", "frames.parquet", "camera.yaml", "truth.parquet", "meta.json", "flow.parquet",
                 "attitude.parquet", "metrics.json", "report.html", "attitude.png", "error.png", "bias.png",
                 "trajectory.tum", "attitude.mcap", "calib/imu_noise.yaml", "calib/allan.png"):
        assert (out / name).exists(), name
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5  # attitude, error, bias, flow, Allan: all embedded
    assert not re.search(r"(src|href)=['\"]https?:", html)  # opens offline
    assert "report.html" in res.stdout and "fused" in res.stdout
    assert not list(out.glob(".*.part")) and not list(out.glob("**/*.part"))


def test_tum_export_is_the_fused_attitude_in_tum_order(run_dir):
    out, _ = run_dir
    tum = np.loadtxt(out / "trajectory.tum")
    att = pq.read_table(out / "attitude.parquet").to_pandas()
    fused = att[att.estimator == "fused"].sort_values("t_ns")
    assert tum.shape == (len(fused), 8)
    np.testing.assert_allclose(tum[:, 0], fused.t_ns.to_numpy() * 1e-9, atol=1e-9)
    np.testing.assert_allclose(tum[:, 4:8], fused[["qx", "qy", "qz", "qw"]].to_numpy(), atol=1e-8)
    truth = pq.read_table(out / "truth.parquet").to_pandas()
    assert np.abs(tum[:, 3]).max() == pytest.approx(truth.pz.abs().max(), rel=0.05)  # position from the truth


def test_attitude_mcap_decodes_with_the_reference_reader(run_dir):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out, _ = run_dir
    att = pq.read_table(out / "attitude.parquet").to_pandas()
    seen: dict[str, list] = {}
    with open(out / "attitude.mcap", "rb") as f:
        for schema, channel, message, ros_msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            assert schema.name == "geometry_msgs/msg/PoseStamped"
            seen.setdefault(channel.topic, []).append(ros_msg)
    assert set(seen) == {f"/flightfuse/{e}/pose" for e in ESTIMATORS if e != "px4_ekf2"} | {"/truth/pose"}
    first = att[att.estimator == "fused"].sort_values("t_ns").iloc[0]
    m = seen["/flightfuse/fused/pose"][0]
    assert m.header.frame_id == "world"
    assert m.pose.orientation.w == pytest.approx(first.qw) and m.pose.orientation.z == pytest.approx(first.qz)
    assert len(seen["/flightfuse/fused/pose"]) == (att.estimator == "fused").sum()


def test_batch_on_a_local_dask_cluster_reports_the_corrupt_log_and_finishes_the_rest(tmp_path):
    logs = []
    base = short_flight(60.0, camera=False)
    for i in range(19):
        path = tmp_path / "logs" / f"f{i:02d}.mcap"
        simulate(dataclasses.replace(base, seed=100 + i), path)
        logs.append(path)
    bad = tmp_path / "logs" / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(0).bytes(5000))
    logs.insert(7, bad)
    res = flightfuse("batch", *map(str, logs), "-o", str(tmp_path / "out"), "--executor", "dask", "--workers", "2",
                     "--quiet")
    assert res.returncode == 3, res.stderr  # some failed
    assert "broken" in res.stderr and res.stderr.count("failed:") == 1
    summary = pd.read_parquet(tmp_path / "out" / "summary.parquet")
    assert len(summary) == 19 and "broken" not in set(summary.flight)
    assert summary.rmse_total_ahrs.notna().all() and (summary.noise_source == "static-segments").all()
    assert "19 of 20 flight(s) done, 1 failed" in res.stdout
    index = (tmp_path / "out" / "index.html").read_text()
    assert "broken" in index and "f18/report.html" in index
