"""The whole chain (simulate -> ingest -> flow -> fuse) on each kind of flight dynamics: the coupled
multirotor, a figure-eight whose roll and pitch are independent of its accelerations, and a
multirotor with rotor drag in a gusty wind. Each has a still start and a gyro bias that drifts after
it (a warm-up the still start cannot know). One seed each; benchmarks/bench_fuse_dynamics.py runs
three seeds each at full length."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from pipeline.formats.ingest import ingest
from pipeline.sim.simulate import SimConfig, simulate
from pipeline.sim.trajectory import SurveyPlan
from pipeline.vision.flow import CameraModel
from pipeline.vision.vignetting import _terms
from stages.flow import run_flow
from stages.fuse import run_fuse

NOISE_YAML = """
gyro:
  filter: {white: 2.0e-4, bias_instability: 4.8e-5, rate_random_walk: 3.0e-6, correlation_time_s: 100.0}
rate_hz: 200.0
"""


def dynamics_flight(dynamics: str, seed: int, duration_s: float = 150.0, **kw) -> SimConfig:
    """The benchmark's flights: 25 m, a 15-s still start, a gyro warm-up of 0.01-0.02 deg/s."""
    plan = dataclasses.replace(SurveyPlan(), altitude_m=25.0, static_start_s=15.0, leg_length_m=60.0)
    return SimConfig(kind="flight", dynamics=dynamics, duration_s=duration_s, seed=seed, plan=plan,
                     imu_overrides={"gyro.thermal_drift": [2e-4, -2e-4, 3e-4], "gyro.thermal_time_constant_s": 60.0},
                     **kw)


@pytest.fixture(scope="module", params=["coupled", "independent", "drag_wind"])
def flown(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    cfg = dynamics_flight(request.param, seed=1, duration_s=130.0, fps=10.0, texture_px=1024)
    simulate(cfg, root / "f.mcap")
    ingest(root / "f.mcap", root / "f")
    flow = run_flow(root / "f")
    (root / "noise.yaml").write_text(NOISE_YAML)
    return request.param, flow, run_fuse(root / "f", root / "noise.yaml"), root / "f"


def test_fused_beats_the_gyro_and_the_peers_on_every_dynamics(flown):
    kind, flow, r, _ = flown
    est = r["estimators"]
    total = {k: v["rmse_deg"]["total"] for k, v in est.items()}
    tilt = {k: v["rmse_deg"]["tilt"] for k, v in est.items()}
    print(kind, {k: round(v, 2) for k, v in total.items()}, {k: round(v, 2) for k, v in tilt.items()},
          r["filters"]["fused"]["tilt_updates"], flow["ok"], flow["pairs"])
    best_peer = min(total[p] for p in ("vqf", "vqf_offline", "imufusion"))
    assert tilt["fused"] <= tilt["imu_only"]
    # Measured (seed 1, 130 s at 10 fps, session 9): fused 0.34 / 0.36 / 0.40 deg against gyro
    # integration's 1.33 / 1.05 / 1.42 and the best peer's 1.70 / 1.33 / 1.76; the smoother 0.29 /
    # 0.32 / 0.32. Session 19: fused 0.200 / 0.235 / 0.177, the smoother 0.156 / 0.185 / 0.172.
    # (At 20 fps and 150 s, benchmarks/bench_fuse_dynamics.py, 0.04-0.22 of gyro's on most seeds.)
    assert total["fused"] < 0.4 * total["imu_only"]
    assert total["fused"] < 0.33 * best_peer
    assert total["fused_smoothed"] < total["fused"]
    assert est["fused"]["nees_inside_95"] >= 0.85 and est["fused_smoothed"]["nees_inside_95"] >= 0.85
    assert flow["ok"] >= 0.9 * flow["pairs"]


def test_lasting_accelerations_are_taken_out_by_the_flow_or_told_by_the_gravity_residuals_correlation(flown, tmp_path):
    """With the vehicle's acceleration from the flow's translation taken out of the specific force,
    what gravity leaves unexplained is about white on every kind. Without it (a flow.parquet older than
    session 28), rotor drag in gusts leaves it correlated over seconds, and the gravity windows of a
    burst count as one look."""
    from pipeline.estimation.fuse import GRAVITY_WHITE_RHO

    kind, _, r, flight = flown
    ab = r["filters"]["fused"]["accel_bias_m_s2"]
    kin = r["filters"]["fused"]["kinematic_acceleration"]
    print(kind, ab["gravity_residual_correlation"], ab["gravity_burst_s"], ab["gravity_burst_from"], kin)
    assert kin is not None and any(s["used"] for s in kin["spans"]) and kin["covered_s"] > 60.0
    assert ab["gravity_residual_correlation"] < GRAVITY_WHITE_RHO
    if kind == "drag_wind":
        for name in ("imu.parquet", "truth.parquet", "keyframes.parquet"):
            shutil.copy(flight / name, tmp_path / name)
        table = pq.read_table(flight / "flow.parquet")
        pq.write_table(table.drop_columns([f"translation_{a}" for a in "xyz"]), tmp_path / "flow.parquet")
        old = run_fuse(tmp_path, flight.parent / "noise.yaml", out_dir=tmp_path)
        ab = old["filters"]["fused"]["accel_bias_m_s2"]
        assert old["filters"]["fused"]["kinematic_acceleration"] is None
        assert ab["gravity_residual_correlation"] > GRAVITY_WHITE_RHO
        assert ab["gravity_burst_s"] > 0 and ab["gravity_burst_from"] in ("correlation", "widening")
    else:
        assert ab["gravity_burst_s"] == 0 and ab["gravity_burst_from"] is None


def test_the_flows_translation_gives_the_vehicles_acceleration(flown):
    """The acceleration from the flow (scaled by the accelerometer about the smoothed attitude) against
    the truth's, differentiated twice, over the spans it covers."""
    from scipy.signal import savgol_filter

    from pipeline.estimation.kinematics import kinematic_acceleration
    from pipeline.so3 import interpolate_quaternions, quat_to_matrix
    from stages.fuse import flow_measurements

    kind, _, _, flight = flown
    flow = flow_measurements(pq.read_table(flight / "flow.parquet"))
    imu = pq.read_table(flight / "imu.parquet").to_pandas()
    t = imu["t_ns"].to_numpy()
    att = pq.read_table(flight / "attitude.parquet").to_pandas()
    att = att[att["estimator"] == "fused_smoothed"]
    kin = kinematic_acceleration(t, imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(), imu[["accel_x", "accel_y", "accel_z"]].to_numpy(),
                                 quat_to_matrix(att[["qw", "qx", "qy", "qz"]].to_numpy()),
                                 att[["bias_x", "bias_y", "bias_z"]].to_numpy(), flow, flow["camera_position_body_m"])
    tr = pq.read_table(flight / "truth.parquet").to_pandas()
    tt = tr["t_ns"].to_numpy()
    a_w = savgol_filter(tr[["px", "py", "pz"]].to_numpy(), 41, 3, deriv=2, delta=float(np.median(np.diff(tt))) * 1e-9, axis=0)
    inside, q = interpolate_quaternions(tt, tr[["qw", "qx", "qy", "qz"]].to_numpy(), t)
    a_true = np.einsum("nji,nj->ni", quat_to_matrix(q), np.column_stack([np.interp(t[inside], tt, a_w[:, j]) for j in range(3)]))
    c = kin.covered[inside]
    err = np.sqrt(((kin.accel[inside][c] - a_true[c]) ** 2).mean(axis=0))
    size = np.sqrt((a_true[c] ** 2).mean(axis=0))
    print(kind, "covered", c.mean(), "error", err, "of", size, [(s.distance_m, s.sigma_m, s.used) for s in kin.spans])
    # Measured (session 28, seed 1 at 10 fps): 66-83 % covered (the still start and the take-off near the
    # ground, whose scale is not known to 10 %, are not), errors 0.011-0.024 m/s^2 of 0.21-0.54.
    assert c.mean() > 0.5
    assert np.all(err < 0.06) and np.all(err < 0.3 * size)


def test_the_camera_gives_tilt_updates_and_metrics_count_them(flown):
    kind, flow, r, _ = flown
    counts = r["filters"]["fused"]["tilt_updates"]
    assert set(counts) == {"camera", "accelerometer", "camera_rejected"}
    assert flow["ground_normals_ok"] > 0 and counts["camera"] > 0
    assert counts["camera_rejected"] <= 0.1 * max(counts["camera"], 1)


def test_the_vignetting_is_measured_once_for_the_flight_and_every_moving_pair_is_flat(flown):
    """130 s at 10 fps is two spans: both flattened from their first frame with the first pass's
    coefficients (the simulator's lens falls to 0.75 at the corner). The still start's pairs come
    from the first pass, unflattened (where the image does not move the vignetting leans no track),
    and every pair after it is flat."""
    _, flow, _, flight = flown
    (coeffs,) = flow["vignetting_log_coeffs"]
    model = CameraModel.from_camchain(yaml.safe_load((flight / "camera.yaml").read_text())["cam0"])
    corner = float(np.exp(_terms(np.array([0.0]), np.array([0.0]), model.K) @ np.array(coeffs))[0])
    assert 0.65 < corner < 0.9, corner
    df = pq.read_table(flight / "flow.parquet", columns=["t1_ns", "flattened"]).to_pandas()
    flat = df["flattened"].to_numpy()
    first = int(np.argmax(flat))
    assert flat[first:].all()
    t_rel = (df["t1_ns"].to_numpy() - df["t1_ns"].iloc[0]) * 1e-9
    assert 10.0 < t_rel[first] <= 15.5  # the 15-s still start, less its motionless margin
