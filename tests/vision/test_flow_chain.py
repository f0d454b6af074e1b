"""The flow chain on a simulated 20 fps flight: accuracy against the true rotations, and flags."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation, Slerp

import dataclasses
from types import SimpleNamespace

from pipeline.formats.ingest import ingest
from pipeline.sim.simulate import simulate
from stages.flow import run_flow
from tests.conftest import short_flight


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("flow")
    # The setting: 640x480 at 20 fps, a survey at the default-like altitude of 25 m.
    cfg = short_flight(80.0, fps=20.0, texel_m=0.04)
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, altitude_m=25.0))
    truth = simulate(cfg, root / "f.mcap")
    ingest(root / "f.mcap", root / "f")
    summary = run_flow(root / "f")  # the stage, as the CLI and DVC run it
    df = pq.read_table(root / "f" / "flow.parquet").to_pandas()
    res = SimpleNamespace(t0_ns=df["t0_ns"].to_numpy(), t1_ns=df["t1_ns"].to_numpy(),
                          rotvec=df[["rx", "ry", "rz"]].to_numpy(), ok=df["ok"].to_numpy(),
                          reason=df["reason"].tolist(), time_offset_s=summary["time_offset_s"],
                          camera_yaml=root / "f" / "camera.yaml")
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
    assert ok.mean() > 0.3  # 70 s with 12 s on the ground and long climbs at low altitude
    assert np.median(err[ok]) <= 0.01
    assert np.quantile(err[ok], 0.99) <= 0.05


def test_the_time_offset_is_estimated(flow_run):
    res, _, truth = flow_run
    assert abs(res.time_offset_s - truth["camera"]["timeshift_cam_imu_s"]) < 0.006


def test_every_bad_measurement_is_flagged(flow_run):
    res, err, _ = flow_run
    assert not np.any((err > 1.0) & res.ok)
    assert all(r for r, o in zip(res.reason, res.ok) if not o)  # a reason for every flag


def test_the_static_start_on_the_ground_is_measured_where_it_is_sharp(flow_run):
    res, err, truth = flow_run
    t = (res.t0_ns - res.t0_ns[0]) * 1e-9
    first = t < 5.0  # 0.3 m above the ground: the renderer's detail layer gives it texture
    assert res.ok[first].mean() > 0.8
    # What passes the gates there is close to the true (zero) rotation.
    assert np.all(err[first & res.ok] < 0.05)


def test_the_flow_process_draws_no_plot_and_imports_no_matplotlib(flow_run, tmp_path):
    """The quality plot is the report's (drawn from flow.parquet): the flow stage writes tables alone,
    and its process imports neither matplotlib nor pandas (their imports were a second of every run)."""
    import subprocess
    import sys

    res, _, _ = flow_run
    flight = res.camera_yaml.parent
    code = ("import sys; from pathlib import Path; from stages.flow import run_flow; "
            f"run_flow(Path({str(flight)!r}), out_dir=Path({str(tmp_path)!r})); "
            "sys.exit(3 if 'matplotlib' in sys.modules else 4 if 'pandas' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["flow.parquet", "keyframes.parquet"]
