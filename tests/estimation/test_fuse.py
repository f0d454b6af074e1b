"""The fused estimator on a simulated flight whose gyro bias drifts after the still start."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.estimation.eskf import FilterConfig, GyroNoise, run_filter
from pipeline.estimation.fuse import ESTIMATORS
from pipeline.formats.ingest import ingest
from pipeline.sim.simulate import simulate
from stages.flow import run_flow
from stages.fuse import run_fuse
from tests.conftest import short_flight

NOISE_YAML = """
gyro:
  filter: {white: 2.0e-4, bias_instability: 4.8e-5, rate_random_walk: 3.0e-6, correlation_time_s: 100.0}
rate_hz: 200.0
"""


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuse")
    # The case: a consumer-MEMS flight of at least 2 minutes (150 s).
    cfg = short_flight(150.0, fps=20.0, texel_m=0.04)
    # A warm-up drift of up to 0.9 deg/s that the still start cannot see (time constant 40 s).
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, altitude_m=25.0),
                              imu_overrides={"gyro.thermal_drift": [0.01, -0.01, 0.015],
                                             "gyro.thermal_time_constant_s": 40.0})
    simulate(cfg, root / "f.mcap")
    ingest(root / "f.mcap", root / "f")
    run_flow(root / "f")
    (root / "noise.yaml").write_text(NOISE_YAML)
    return root / "f", run_fuse(root / "f", root / "noise.yaml")


def test_flow_fusion_beats_gyro_integration_under_an_unknown_bias(fused):
    _, r = fused
    total = {k: v["rmse_deg"]["total"] for k, v in r["estimators"].items()}
    print({k: round(v, 2) for k, v in total.items()},
          {k: v.get("nees_inside_95") for k, v in r["estimators"].items()})
    assert set(total) == set(ESTIMATORS) - {"px4_ekf2"}
    assert total["fused"] <= 0.25 * min(total["vqf"], total["imufusion"])  # and the best peer AHRS
    assert total["imu_only"] > 5.0  # the drift really hurts
    assert total["fused"] <= 0.1 * total["imu_only"]  # measured 0.035
    # The smoother beats the forward filter (measured 1.37 vs 1.41 deg).
    assert total["fused_smoothed"] < total["fused"]
    # Consistency: share of samples whose attitude NEES is inside its 95 % bound; the issue asks 0.9.
    # Measured 1.00 (fused), 0.94 (smoothed), 0.98 (ahrs, whose heading has no reference at all).
    nees = {k: r["estimators"][k]["nees_inside_95"] for k in ("ahrs", "fused", "fused_smoothed")}
    assert nees["fused"] >= 0.9 and nees["fused_smoothed"] >= 0.9 and nees["ahrs"] >= 0.75, nees
    # The gyro + accelerometer estimators hold the tilt in this accelerated multirotor flight
    # (measured 1.8 / 1.0 deg; offline VQF 4.7) and their tilt is consistent (0.92 / 0.83).
    tilt = {k: v["rmse_deg"]["tilt"] for k, v in r["estimators"].items()}
    assert tilt["ahrs"] < 3.0 and tilt["ahrs_smoothed"] < 0.75 * tilt["ahrs"]
    assert tilt["ahrs_smoothed"] < tilt["vqf_offline"]
    assert r["estimators"]["ahrs"]["nees_tilt_inside_95"] >= 0.85
    assert r["estimators"]["fused"]["rmse_deg"]["yaw"] < 0.5 * r["estimators"]["imu_only"]["rmse_deg"]["yaw"]
    assert r["filters"]["fused"]["flow_used"] > 100


def test_outputs_carry_every_estimator_with_units(fused):
    flight, r = fused
    t = pq.read_table(flight / "attitude.parquet")
    assert set(t.column("estimator").to_pylist()) == set(ESTIMATORS) - {"px4_ekf2"}
    assert t.schema.field("roll").metadata[b"unit"] == b"rad"
    q = np.stack([t.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")], axis=1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    doc = json.loads((flight / "metrics.json").read_text())
    assert doc["noise_source"].startswith("flightfuse imu_noise.yaml")
    assert doc["initialisation"]["heading"] == "first ground-truth sample"
    # The gravity windows are counted as bursts only as far as gravity's bias disagreed with the camera's.
    ba = doc["filters"]["fused"]["accel_bias_m_s2"]
    if ba["first_pass_widened_by"] is None:
        assert ba["gravity_burst_s"] == 0.0
    else:
        assert ba["gravity_burst_s"] == pytest.approx(2.0 * (ba["first_pass_widened_by"] - 1.0), abs=0.02)


def test_a_still_imu_stays_put_and_its_filter_is_consistent():
    rng = np.random.default_rng(0)
    n = 20_000
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    N = 2e-4
    gyro = rng.normal(0, N * np.sqrt(200.0), (n, 3)) + [1e-3, -2e-3, 5e-4]
    accel = rng.normal(0, 0.02, (n, 3)) + [0, 0, 9.80665]
    P0 = np.diag([1e-4] * 3 + [1e-5] * 3)
    out = run_filter(t, gyro, accel, np.eye(3), np.zeros(3), P0, GyroNoise(N, 3e-6, 4.8e-5, 100.0),
                     FilterConfig(use_flow=False))
    # Roll and pitch held by gravity; the x/y bias found from it.
    tilt = np.degrees(np.arccos(np.clip(out.R[-1][2, 2], -1, 1)))
    assert tilt < 0.2
    np.testing.assert_allclose(out.bias[-1, :2], [1e-3, -2e-3], atol=3e-4)


def test_the_same_flight_from_its_calibration_log_its_kalibr_yaml_and_its_own_still_start(fused, tmp_path):
    """Noise from (a) a calibration log of the same IMU model, (b) the Kalibr yaml written from it,
    (c) the flight's static segments: total-angle RMSE within 25 % (ahrs) and 40 % (fused, whose flow
    gating reacts to the bias model) of each other, and each run names its source (the tolerances
    documented in the README)."""
    from pipeline.sim.simulate import SimConfig
    from stages.allan import run_allan

    flight, _ = fused
    simulate(SimConfig(kind="static", duration_s=600.0, seed=11, camera=False, truth=False), tmp_path / "static.mcap")
    run_allan(tmp_path / "static.mcap", tmp_path / "calib")
    runs = {"calibration": run_fuse(flight, tmp_path / "calib" / "imu_noise.yaml"),
            "kalibr": run_fuse(flight, tmp_path / "calib" / "kalibr_imu.yaml"),
            "static-segments": run_fuse(flight)}
    for source, r in runs.items():
        assert r["noise"]["source"] == source
    assert json.loads((flight / "metrics.json").read_text())["noise"]["source"] == "static-segments"  # the last run
    for est, tol in (("ahrs", 0.25), ("fused", 0.40)):
        vals = [r["estimators"][est]["rmse_deg"]["total"] for r in runs.values()]
        assert max(vals) - min(vals) <= max(tol * min(vals), 0.3), (est, vals)
    assert runs["static-segments"]["noise"]["flags"]  # B and K were not measured: said so


def test_flow_does_not_depend_on_the_number_of_threads(fused, tmp_path):
    """Spans of the frame sequence are fixed by the frame count, so any number of threads gives the same file."""
    import pandas as pd

    from pipeline.executor import usable_cpus

    flight, _ = fused  # its flow ran on one thread per CPU of this machine; rerun on another count
    run_flow(flight, workers=1 if usable_cpus() > 1 else 2, out_dir=tmp_path / "other")
    a, b = (pd.read_parquet(d / "flow.parquet") for d in (flight, tmp_path / "other"))
    assert len(a) > 1200  # more than one span
    pd.testing.assert_frame_equal(a, b)


def test_cli_fuse_takes_the_flow_from_its_own_folder_and_writes_where_asked(fused, tmp_path):
    """The DVC layout keeps flow.parquet apart from the flight (data/flow/NAME): --flow and -o."""
    from tests.test_cli import flightfuse

    flight, _ = fused
    res = flightfuse("fuse", str(flight), "--noise-from-datasheet", "icm20602", "--flow", str(flight), "-o", str(tmp_path / "out"))
    assert res.returncode == 0, res.stderr
    assert "fused_smoothed" in res.stdout and "tilt" in res.stdout
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"fused", "fused_smoothed"} <= set(doc["estimators"]) and doc["truth_alignment"]["applied"] is False
    bad = flightfuse("fuse", str(flight), "--flow", str(tmp_path / "nowhere"))
    assert bad.returncode != 0 and "no flow.parquet" in bad.stderr and "Traceback" not in bad.stderr


def test_the_cameras_vertical_holds_the_tilt_where_the_accelerometer_misleads():
    """A figure-eight whose roll and pitch have nothing to do with its accelerations: gravity updates
    carry the horizontal acceleration, the ground's normal does not."""
    from pipeline.so3 import quat_from_matrix, quat_to_matrix

    plan, rng, t, t_ns, R_true, gyro, accel = _figure_eight_imu()
    # The camera's vertical at 5 Hz in flight, 0.2 deg noise, with its covariance.
    k = np.nonzero((t > plan.static_start_s + 20.0) & (np.arange(t.size) % 40 == 0))[0]
    flow = {"t0_ns": np.zeros(0, np.int64), "t1_ns": np.zeros(0, np.int64), "rotvec": np.zeros((0, 3)),
            "cov": np.zeros((0, 3, 3)), "ok": np.zeros(0, bool)} | _camera_vertical(t_ns, R_true, k, 0.2, rng)
    noise = GyroNoise(2e-4, 1e-5)
    P0 = np.diag([np.radians(0.5) ** 2] * 3 + [np.radians(0.05) ** 2] * 3)
    still = t < plan.static_start_s

    def tilt_rmse(out):
        return _tilt_rmse(out.R, R_true, t > plan.static_start_s)

    with_cam = run_filter(t_ns, gyro, accel, R_true[0], np.zeros(3), P0, noise, FilterConfig(), flow, still)
    without = run_filter(t_ns, gyro, accel, R_true[0], np.zeros(3), P0, noise,
                         FilterConfig(use_camera_tilt=False), flow, still)
    assert with_cam.camera_tilt_used > 0.9 * k.size and with_cam.camera_tilt_rejected < 0.05 * k.size
    assert without.camera_tilt_used == 0
    # Every update is marked in the per-sample record, by source.
    assert np.count_nonzero(with_cam.updates & 2) == with_cam.camera_tilt_used
    assert np.count_nonzero(with_cam.updates & 1) == with_cam.accel_used
    print(tilt_rmse(with_cam), tilt_rmse(without), with_cam.accel_used, without.accel_used)
    assert tilt_rmse(without) > 0.6  # gravity takes the accelerations for tilt (measured 0.83 deg)
    assert tilt_rmse(with_cam) < 0.5 * tilt_rmse(without)
    assert with_cam.accel_used < without.accel_used  # in motion the camera's vertical supersedes gravity's


def _tilt_rmse(R_est, R_true, mask) -> float:
    """RMS angle [deg] between the estimated and the true world up in the body frame over ``mask``."""
    up_est = np.einsum("nji,j->ni", R_est, [0.0, 0.0, 1.0])
    up_ref = np.einsum("nji,j->ni", R_true, [0.0, 0.0, 1.0])
    err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_ref, axis=1), -1.0, 1.0)))
    return float(np.sqrt(np.mean(err[mask] ** 2)))


def _flight_imu(traj, plan, rng, accel_bias=np.zeros(3), scale_gyro=np.zeros(3)):
    """A trajectory's IMU at 200 Hz (white gyro and accelerometer noise, an optional accelerometer
    bias and gyro scale error): t [s], t_ns, the true attitudes, gyro, accel."""
    t = np.arange(0.0, plan.duration_s, 1.0 / 200.0)
    R_true = traj.rotation(t)
    gyro = (1.0 + scale_gyro) * traj.angular_velocity(t) + rng.normal(0, 2e-4 * np.sqrt(200.0), (t.size, 3))
    accel = traj.specific_force(t, R_true) + accel_bias + rng.normal(0, 0.02, (t.size, 3))
    return t, np.round(t * 1e9).astype(np.int64), R_true, gyro, accel


def _camera_vertical(t_ns, R_true, k, sd_deg, rng) -> dict:
    """The camera's vertical (world up in the body frame) at samples ``k``, ``sd_deg`` of noise, with
    its covariance: the flow dict's tilt events."""
    up = np.einsum("nji,j->ni", R_true[k], [0.0, 0.0, 1.0])
    sd = np.radians(sd_deg)
    up = up + np.cross(rng.normal(0, sd, (k.size, 3)), up)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    return {"up_t_ns": t_ns[k], "up": up, "up_cov": np.array([sd**2 * (np.eye(3) - np.outer(u, u)) for u in up])}


def _survey_imu(bias_accel, scale_gyro=np.zeros(3), seed=0):
    """A coupled survey's IMU (still start, turns), with a known accelerometer bias and gyro scale."""
    from pipeline.sim.trajectory import SurveyPlan, survey_flight

    plan = SurveyPlan(duration_s=150.0, altitude_m=25.0, static_start_s=15.0)
    _, t_ns, R_true, gyro, accel = _flight_imu(survey_flight(plan), plan, np.random.default_rng(seed), bias_accel,
                                               scale_gyro)
    return t_ns, gyro, accel, R_true


def _figure_eight_imu():
    """The figure-eight whose roll and pitch have nothing to do with its accelerations (150 s, 15 s
    still start), its IMU by _flight_imu: plan, the generator its noise came from (later draws
    continue it), t, t_ns, the true attitudes, gyro, accel."""
    from pipeline.sim.trajectory import SurveyPlan, figure_eight_flight

    plan = SurveyPlan(duration_s=150.0, altitude_m=25.0, static_start_s=15.0)
    rng = np.random.default_rng(0)
    return (plan, rng) + _flight_imu(figure_eight_flight(plan, np.random.default_rng(4)), plan, rng)


def test_the_first_turns_find_the_accelerometer_bias_that_the_still_start_takes_for_tilt():
    from pipeline.estimation.fuse import accel_bias_from_flight, filter_setup, initialise
    from pipeline.so3 import quat_from_matrix

    def tilt_deg(R, R_true):
        return np.degrees(np.arccos(np.clip((R.T @ [0.0, 0.0, 1.0]) @ (R_true[0].T @ [0.0, 0.0, 1.0]), -1, 1)))

    bias = np.array([0.1, -0.2, 0.02])  # 1.3 deg of tilt at the still start (a 2-4 sigma consumer part)
    t, gyro, accel, R_true = _survey_imu(bias)
    su = filter_setup(t, gyro, accel, GyroNoise(2e-4, 1e-5), quat_from_matrix(R_true[0]))
    assert tilt_deg(su.init.R0, R_true) > 1.0
    found = accel_bias_from_flight(t, gyro, accel, su, FilterConfig(use_flow=False), None)
    assert found is not None
    b, P_b, span_s = found
    print(b, np.sqrt(np.diag(P_b)), span_s)
    assert span_s <= 120.0  # the survey's first turns, not the whole flight
    # Gravity and the gyro alone (no flow, no camera) over the first 60 s, one turn: measured
    # [0.092, -0.149] (sigma 0.041 on both), three quarters of the bias.
    np.testing.assert_allclose(b[:2], bias[:2], atol=0.08)
    assert np.all(np.sign(b[:2]) == np.sign(bias[:2]))
    # Re-levelled with it, the still start's tilt is the bias's error over g (1.3 -> 0.4 deg).
    assert tilt_deg(initialise(t, gyro, accel, None, su.segs, accel_bias=b).R0, R_true) < 0.5 * tilt_deg(su.init.R0, R_true)
    # Without a still start there is nothing to re-level: no first pass.
    su_moving = dataclasses.replace(su, init=dataclasses.replace(su.init, static_s=0.0))
    assert accel_bias_from_flight(t, gyro, accel, su_moving, FilterConfig(use_flow=False), None) is None


def _survey_flow(t: np.ndarray, R_true: np.ndarray, sd_deg: float, seed: int) -> dict:
    """Flow pairs at 20 fps over a 200-Hz log: the true relative rotations (body), sd_deg of noise."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    k0 = np.arange(0, t.size - 10, 10)
    k1 = k0 + 10
    rel = (Rotation.from_matrix(R_true[k0]).inv() * Rotation.from_matrix(R_true[k1])).as_rotvec()
    sd = np.radians(sd_deg)
    return {"t0_ns": t[k0], "t1_ns": t[k1], "rotvec": rel + rng.normal(0, sd, rel.shape),
            "cov": np.tile(np.eye(3) * sd**2, (k0.size, 1, 1)), "ok": np.ones(k0.size, bool)}


def test_the_flows_yaw_scale_is_applied_when_well_determined_even_if_small():
    """-0.04 % of yaw scale, 0.14 deg of heading a full turn, is about 2 sigma of its own fit here: not
    significant, still a better guess than zero, so applied (combined with the 0.5 % prior)."""
    from pipeline.estimation.fuse import gyro_scale_from_flow

    scale = np.array([0.0, 0.0, -0.0004])
    t, gyro, accel, R_true = _survey_imu(np.zeros(3), scale)
    flow = _survey_flow(t, R_true, 0.003, seed=1)
    gs = gyro_scale_from_flow(t, gyro, np.zeros(3), flow)
    print(gs)
    assert abs(gs.scale[2]) < 3.0 * gs.sigma[2]  # not significant
    assert gs.applied[2] and abs(gs.scale[2] - scale[2]) < 2.0 * gs.sigma[2]
    # Roll and pitch hardly turn on a survey: their fits are not believed, nothing is applied there.
    assert not gs.applied[:2].any() and np.all(gs.scale[:2] == 0.0)



def test_a_yaw_scale_from_few_fast_pairs_is_applied_about_the_optical_axis():
    """+0.8 % of yaw scale seen through noisier flow (a flight with few fast pairs): the fit's sigma
    (~0.15 %) is above SCALE_MAX_SIGMA but well below the 0.5 % prior. About the camera's optical
    axis, which the flow says, it is combined with the prior; without the axis it is not applied."""
    from pipeline.estimation.fuse import SCALE_MAX_SIGMA, SCALE_PRIOR_SIGMA, gyro_scale_from_flow

    scale = np.array([0.0, 0.0, 0.008])
    t, gyro, accel, R_true = _survey_imu(np.zeros(3), scale)
    flow = _survey_flow(t, R_true, 0.03, seed=2)
    blind = gyro_scale_from_flow(t, gyro, np.zeros(3), flow)
    assert SCALE_MAX_SIGMA < blind.sigma[2] < 0.5 * SCALE_PRIOR_SIGMA
    assert not blind.applied[2] and blind.scale[2] == 0.0
    down = gyro_scale_from_flow(t, gyro, np.zeros(3), flow | {"optical_axis_body": np.array([0.02, -0.01, -1.0])})
    assert down.applied[2] and abs(down.scale[2] - scale[2]) < 3.0 * down.sigma[2]
    assert not down.applied[:2].any()  # across the optical axis the bound stays


def test_a_measured_yaw_scale_lets_the_flow_keep_the_heading_through_the_turns():
    """A gyro left with 0.1 % of yaw scale and vibration in motion, accurate flow: with the 0.5 %
    prior allowed for in every pair (flow_scale_error) the flow weighs no more than the gyro in the
    survey's turns and the scale goes into the heading; where the scale is known to 0.1 %
    (flow_scale_error_axes, as estimate_all sets it once gyro_scale_from_flow removed it) the flow
    keeps the heading. The residual scale sigma is the fit combined with the prior."""
    from pipeline.estimation.fuse import SCALE_PRIOR_SIGMA, GyroScale, filter_setup
    from pipeline.so3 import quat_from_matrix

    t, gyro, accel, R_true = _survey_imu(np.zeros(3), np.array([0.0, 0.0, 0.001]))
    flow = _survey_flow(t, R_true, 0.003, seed=3)
    # Motor vibration between the still start (15 s) and the still end (10 s): broadband, 1e-3
    # rad/s/sqrt(Hz), which filter_setup measures as the white noise in motion.
    moving = (t > t[0] + 15e9) & (t < t[-1] - 10e9)
    gyro = gyro + np.where(moving[:, None], np.random.default_rng(4).normal(0, 1e-3 * np.sqrt(200.0), gyro.shape), 0.0)
    su = filter_setup(t, gyro, accel, GyroNoise(2e-4, 1e-5), quat_from_matrix(R_true[0]))
    assert su.noise.white_moving > 5e-4

    def heading_rmse_deg(cfg):
        res = run_filter(t, gyro, accel, su.init.R0, su.init.bias, su.P0, su.noise, cfg, flow, su.still)
        E = np.einsum("nij,nkj->nik", res.R, R_true)  # R_est R_true^T: the error in the world frame
        return float(np.sqrt(np.mean(np.degrees(np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1])) ** 2)))

    prior = heading_rmse_deg(FilterConfig(use_flow=True))
    known = heading_rmse_deg(FilterConfig(use_flow=True, flow_scale_error_axes=(0.005, 0.005, 0.001)))
    print(prior, known)  # 0.140 / 0.069 deg; 0.055 without any scale error
    assert known < 0.6 * prior
    gs = GyroScale(np.zeros(3), np.array([np.inf, SCALE_PRIOR_SIGMA, 1e-4]), 100, np.array([False, True, True]))
    np.testing.assert_allclose(gs.residual_sigma, [SCALE_PRIOR_SIGMA, SCALE_PRIOR_SIGMA / np.sqrt(2), 1e-4 / np.sqrt(1.0004)])


def test_the_camera_tilt_update_leaves_the_accelerometer_bias_alone():
    """A Schmidt update: the estimated block's covariance is the Kalman update's, the considered
    block (the accelerometer bias) and its estimate are untouched."""
    from pipeline.estimation.eskf import _apply, _apply_estimating

    rng = np.random.default_rng(3)
    M = rng.normal(size=(9, 9)) * 1e-3
    P = M @ M.T + np.eye(9) * 1e-6
    H = np.zeros((3, 9))
    H[:, 0:3] = rng.normal(size=(3, 3))
    C = P @ H.T
    Sy = H @ C + np.eye(3) * 1e-6
    y = rng.normal(size=3) * 1e-3
    R1, b1, P1 = np.eye(3), np.arange(6.0), P.copy()
    R2, b2, P2 = np.eye(3), np.arange(6.0), P.copy()
    assert _apply(R1, b1, P1, y, C, Sy, 1e9)[0] and _apply_estimating(R2, b2, P2, y, C, Sy, 1e9, 6)[0]
    np.testing.assert_allclose(R2, R1, atol=1e-15)
    np.testing.assert_allclose(b2[:3], b1[:3], atol=1e-15)
    np.testing.assert_array_equal(b2[3:], np.arange(3.0, 6.0))  # the accelerometer bias kept
    np.testing.assert_allclose(P2[:6, :6], P1[:6, :6], atol=1e-18)
    np.testing.assert_allclose(P2[6:, :6], P1[6:, :6], atol=1e-18)  # the cross terms as Kalman's
    np.testing.assert_array_equal(P2[6:, 6:], P[6:, 6:])  # its covariance kept
    assert np.linalg.eigvalsh(P2).min() > 0
    # With every state estimated it is the Kalman update.
    R3, b3, P3 = np.eye(3), np.arange(6.0), P.copy()
    _apply_estimating(R3, b3, P3, y, C, Sy, 1e9, 9)
    np.testing.assert_allclose(P3, P1, atol=1e-18)
    np.testing.assert_allclose(b3, b1, atol=1e-15)


def _windy_flight_with_camera(seed: int, bias: np.ndarray):
    """A multirotor in a gusty wind (rotor drag) from rest to rest with an accelerometer bias: flow pairs
    at 20 Hz (0.003 deg noise) and the camera's vertical at 2 Hz in flight (0.2 deg). Returns the
    plan, t [s], t_ns, R_true, gyro, accel, the flow without and with the camera's vertical."""
    from pipeline.sim.trajectory import SurveyPlan, windy_survey_flight
    from pipeline.so3 import matrix_to_rotvec

    plan = SurveyPlan(duration_s=150.0, altitude_m=25.0, static_start_s=15.0)
    rng = np.random.default_rng(seed)
    t, t_ns, R_true, gyro, accel = _flight_imu(windy_survey_flight(plan, np.random.default_rng(1)), plan, rng, bias)
    i0 = np.arange(0, t.size - 10, 10)
    rel = np.array([matrix_to_rotvec(R_true[a].T @ R_true[a + 10]) for a in i0])
    sf = np.radians(0.003)
    flow = {"t0_ns": t_ns[i0], "t1_ns": t_ns[i0 + 10], "rotvec": rel + rng.normal(0, sf, rel.shape),
            "cov": np.tile(np.eye(3) * sf**2, (i0.size, 1, 1)), "ok": np.ones(i0.size, bool)}
    k = np.nonzero((t > plan.static_start_s + 20.0) & (t < plan.duration_s - 30.0) & (np.arange(t.size) % 100 == 0))[0]
    return plan, t, t_ns, R_true, gyro, accel, flow, flow | _camera_vertical(t_ns, R_true, k, 0.2, rng)


def test_the_cameras_vertical_finds_the_accelerometer_bias_where_accelerations_mislead_gravity(monkeypatch):
    """A multirotor in a gusty wind (rotor drag), the record cut before it lands: gravity's estimate of
    the accelerometer bias carries the accelerations' mean; the camera's vertical carried back to the
    still start by the flow does not."""
    from pipeline.estimation.fuse import accel_bias_from_camera, accel_bias_from_net_velocity, filter_setup
    from pipeline.so3 import quat_from_matrix

    bias = np.array([0.08, -0.06, 0.03])
    plan, t, t_ns, R_true, gyro, accel, flow, cam = _windy_flight_with_camera(2, bias)
    n = int(np.searchsorted(t, 125.0))  # in flight: no motionless end
    t_ns, gyro, accel, cam, flow = t_ns[:n], gyro[:n], accel[:n], _cut(cam, t_ns[n - 1]), _cut(flow, t_ns[n - 1])
    su = filter_setup(t_ns, gyro, accel, GyroNoise(2e-4, 1e-5), quat_from_matrix(R_true[0]))
    assert accel_bias_from_net_velocity(t_ns, gyro, accel, su, FilterConfig(), cam) is None  # no rest at the end
    found = accel_bias_from_camera(t_ns, gyro, accel, su, FilterConfig(), cam)
    assert found is not None
    b, P = found
    sigma = np.sqrt(np.diag(P))
    print(b, sigma)
    # Measured: error (-0.003, -0.038, 0.001) m/s^2, sigma 0.017 / 0.017 / 0.020: the still start
    # alone takes the horizontal 0.1 m/s^2 for 0.6 deg of tilt; the camera's vertical leaves 0.04 of it.
    assert np.linalg.norm((b - bias)[:2]) < 0.5 * np.linalg.norm(bias[:2])
    assert abs(b[2] - bias[2]) < 0.01  # along the vertical: |f| - g at rest
    assert np.all(np.abs(b - bias) < 3.0 * sigma)  # its covariance says so
    # A long flight's passes reach only a window into it (here 15 s of normals): about the same answer
    # from a fraction of the flight (measured: error 0.049 m/s^2, 2.9 sigma).
    import pipeline.estimation.fuse as fuse

    monkeypatch.setattr(fuse, "CAMERA_BIAS_WINDOW_S", 15.0)
    b_w, P_w = accel_bias_from_camera(t_ns, gyro, accel, su, FilterConfig(), cam)
    print(b_w, np.sqrt(np.diag(P_w)))
    assert np.linalg.norm((b_w - bias)[:2]) < 0.6 * np.linalg.norm(bias[:2])
    assert np.all(np.abs(b_w - bias) < 3.0 * np.sqrt(np.diag(P_w)))
    # Without the camera's vertical there is nothing to anchor the tilt: no estimate.
    assert accel_bias_from_camera(t_ns, gyro, accel, su, FilterConfig(), flow) is None


def _cut(flow: dict, t_last_ns: int) -> dict:
    """The flow pairs and camera tilt events up to ``t_last_ns``."""
    from pipeline.estimation.fuse import _flow_within

    return _flow_within(flow, int(flow["t0_ns"][0]), t_last_ns)


def test_from_rest_to_rest_the_specific_force_integrates_to_gravity_and_gives_the_accelerometer_bias():
    """The same gusty flight, landed: between the still start and the still end the velocity changes
    by nothing, so with the camera's attitude (no gravity in it) the mean of R f is g e_z + Rbar b_a.
    The rotor drag integrates out however long it lasts; the camera's vertical at the still start
    alone is poorer (seeds 2-4: 0.038 / 0.006 / 0.014 m/s^2 against 0.016 / 0.009 / 0.014)."""
    from pipeline.estimation.fuse import accel_bias_from_net_velocity, filter_setup
    from pipeline.so3 import quat_from_matrix

    bias = np.array([0.08, -0.06, 0.03])
    for seed in (2, 3, 4):
        plan, t, t_ns, R_true, gyro, accel, flow, cam = _windy_flight_with_camera(seed, bias)
        su = filter_setup(t_ns, gyro, accel, GyroNoise(2e-4, 1e-5), quat_from_matrix(R_true[0]))
        assert su.segs[-1].stop == t.size  # it ends motionless
        b, P = accel_bias_from_net_velocity(t_ns, gyro, accel, su, FilterConfig(), cam)
        sigma = np.sqrt(np.diag(P))
        print(seed, b - bias, sigma)
        assert np.linalg.norm((b - bias)[:2]) < 0.25 * np.linalg.norm(bias[:2])  # 0.1 m/s^2 across the vertical
        assert abs(b[2] - bias[2]) < 0.01
        assert np.all(np.abs(b - bias) < 3.0 * sigma)
        assert sigma[0] < 0.015 and sigma[1] < 0.015  # the whole flight's attitude, not one instant's
    # Without the camera's vertical the gravity-free attitude has nothing to level it: no estimate.
    assert accel_bias_from_net_velocity(t_ns, gyro, accel, su, FilterConfig(), flow) is None


def test_a_burst_of_gravity_windows_counts_once_per_correlation_time():
    """The figure-eight's horizontal accelerations last seconds and pass every gate: counted as
    independent looks they pull the tilt with the weight of all of them; with the burst correlation
    (FilterConfig.accel_burst_s) each window's variance is multiplied by the windows within it."""
    plan, _, t, t_ns, R_true, gyro, accel = _figure_eight_imu()
    noise = GyroNoise(2e-4, 1e-5)
    P0 = np.diag([np.radians(0.5) ** 2] * 3 + [np.radians(0.05) ** 2] * 3)
    still = t < plan.static_start_s

    def tilt_rmse(out):
        return _tilt_rmse(out.R, R_true, t > plan.static_start_s)

    plain = run_filter(t_ns, gyro, accel, R_true[0], np.zeros(3), P0, noise, FilterConfig(use_flow=False), None, still)
    burst = run_filter(t_ns, gyro, accel, R_true[0], np.zeros(3), P0, noise,
                       FilterConfig(use_flow=False, accel_burst_s=1.0), None, still)
    # The same windows pass the gates (the burst changes their weight, not the gating).
    print(tilt_rmse(plain), tilt_rmse(burst), plain.accel_used, burst.accel_used)
    assert abs(burst.accel_used - plain.accel_used) < 0.1 * plain.accel_used
    assert tilt_rmse(burst) < 0.5 * tilt_rmse(plain)  # measured 0.17 against 0.83 deg
    # At rest nothing changes: the still start's attitude is the same to the bit.
    k = int(np.searchsorted(t, plan.static_start_s - 1.0))
    assert np.array_equal(plain.R[:k], burst.R[:k])


def test_the_suspect_estimate_is_widened_by_its_disagreement():
    from pipeline.estimation.fuse import disagreement_scale

    P = np.eye(3) * 0.04**2
    # One sigma apart along one axis of three (chi^2 = 0.5 with both covariances): no widening.
    assert disagreement_scale((np.array([0.04, 0.0, 0.0]), P), (np.zeros(3), P)) == 1.0
    # 0.12 apart on one axis: chi^2 = 0.12^2 / (2 * 0.04^2) = 4.5, over 3 dof = 1.5.
    assert disagreement_scale((np.array([0.12, 0.0, 0.0]), P), (np.zeros(3), P)) == pytest.approx(1.5)


def test_the_gravity_residual_correlation_of_a_known_process():
    """Horizontal accelerations held for each 0.1-s window and following an AR(1) from window to
    window (coefficient phi): the residual's autocorrelation at 0.5 s (five windows) is phi^5; white
    windows give about 0."""
    from types import SimpleNamespace

    from pipeline.constants import GRAVITY
    from pipeline.estimation.fuse import gravity_residual_correlation

    rate, cells = 200, 3000  # 300 s
    t_ns = np.arange(rate * cells // 10, dtype=np.int64) * (1_000_000_000 // rate)
    per = rate // 10
    updates = np.zeros(t_ns.size, np.int8)
    updates[per - 1::per] = 1  # a gravity update at each window's last sample
    rng = np.random.default_rng(3)
    for phi in (0.0, 0.8, 0.9):
        x = np.zeros((cells, 2))
        e = rng.normal(size=(cells, 2))
        for k in range(1, cells):
            x[k] = phi * x[k - 1] + np.sqrt(1.0 - phi**2) * e[k]
        accel = np.zeros((t_ns.size, 3))
        accel[:, :2] = 0.3 * np.repeat(x, per, axis=0)
        accel[:, 2] = GRAVITY
        res = SimpleNamespace(updates=updates, accel_bias=None, R=np.broadcast_to(np.eye(3), (t_ns.size, 3, 3)))
        rho = gravity_residual_correlation(t_ns, accel, res, np.zeros(t_ns.size, bool))
        assert rho == pytest.approx(phi**5, abs=0.06), (phi, rho)
    # Too few updates: no answer.
    few = SimpleNamespace(updates=np.where(np.arange(t_ns.size) < 40 * per, updates, 0), accel_bias=None, R=res.R)
    assert gravity_residual_correlation(t_ns, accel, few, np.zeros(t_ns.size, bool)) is None


def test_the_heading_prior_is_a_gauge_with_or_without_a_truth():
    """Without a magnetometer the heading starts where it is said to (the truth's, or zero) with 1 deg
    either way: the filter run without a truth is the one run with it, turned about the vertical."""
    from pipeline.estimation.fuse import filter_setup
    from pipeline.so3 import quat_from_matrix

    plan, _, t, t_ns, R_true, gyro, accel = _figure_eight_imu()
    noise = GyroNoise(2e-4, 1e-5)
    with_truth = filter_setup(t_ns, gyro, accel, noise, quat_from_matrix(R_true[0]))
    without = filter_setup(t_ns, gyro, accel, noise, None)
    for su in (with_truth, without):
        P_world = su.init.R0 @ su.P0[0:3, 0:3] @ su.init.R0.T
        assert np.allclose(np.sqrt(np.diag(P_world)), np.radians(1.0))
    cfg = FilterConfig(use_flow=False)
    a = run_filter(t_ns, gyro, accel, with_truth.init.R0, with_truth.init.bias, with_truth.P0, noise, cfg, None,
                   with_truth.still)
    b = run_filter(t_ns, gyro, accel, without.init.R0, without.init.bias, without.P0, noise, cfg, None, without.still)
    # The body's up vector (tilt) is the same from both, to the filter's own arithmetic.
    assert np.degrees(np.arccos(np.clip((a.R[:, 2, :] * b.R[:, 2, :]).sum(axis=1), -1, 1))).max() < 0.01


def _spin(rate_deg_s: float, accel_sd: float, centripetal: float = 0.0, seed: int = 4):
    """A 20-s turn about the vertical at 200 Hz, tilted 1.5 deg, with an accelerometer bias, white
    vibration and held horizontal accelerations (0.5-s steps of accel_sd): specific force, the
    attitude given to the estimator (off by a constant 0.3-deg tilt) and the bias."""
    from scipy.spatial.transform import Rotation

    from pipeline.constants import GRAVITY

    rng = np.random.default_rng(seed)
    n = 4000
    t_ns = np.arange(n, dtype=np.int64) * 5_000_000
    yaw = np.radians(rate_deg_s) * t_ns * 1e-9
    R_true = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_euler("x", 1.5, degrees=True)
    a = np.repeat(rng.normal(0.0, accel_sd, (n // 100, 3)), 100, axis=0) * [1.0, 1.0, 0.0]
    if centripetal:  # a turn in forward flight: the acceleration points at the turn's centre
        a += centripetal * np.column_stack([-np.cos(yaw), -np.sin(yaw), np.zeros(n)])
    b = np.array([0.04, -0.03, 0.05])
    f = R_true.inv().apply(a + [0.0, 0.0, GRAVITY]) + b + rng.normal(0.0, 0.5, (n, 3))
    R_est = (Rotation.from_euler("y", 0.3, degrees=True) * R_true).as_matrix()
    return t_ns, f, R_est, b


def test_a_turn_about_the_vertical_in_a_hover_tells_the_accelerometer_bias_from_tilt():
    from pipeline.estimation.fuse import SPIN_MAX_SD, accel_bias_from_spin

    # The constant tilt error of the attitude (0.3 deg = 0.05 m/s^2) goes into the run's constant,
    # not into the bias: over twenty draws the errors in sigmas have mean ~0 and spread ~1.
    z = []
    for seed in range(20):
        t_ns, f, R, b = _spin(30.0, 0.02, seed=seed)
        est = accel_bias_from_spin(t_ns, f, R, np.zeros(t_ns.size, bool))
        assert est is not None
        b_est, P, blocks = est
        sd = np.sqrt(np.diag(P)[:2])
        assert sd.max() < 0.5 * SPIN_MAX_SD and blocks >= 38
        z.append((b_est[:2] - b[:2]) / sd)
    z = np.array(z)
    assert np.all(np.abs(z.mean(axis=0)) < 0.5) and np.all((z.std(axis=0) > 0.5) & (z.std(axis=0) < 1.5)), z
    # Still: no turn is used (the gyro reads the bias there, the accelerometer cannot).
    assert accel_bias_from_spin(t_ns, f, R, np.ones(t_ns.size, bool)) is None
    # Too slow a turn (5 deg/s, 100 deg in all) is no turn.
    t_ns, f, R, _ = _spin(5.0, 0.02)
    assert accel_bias_from_spin(t_ns, f, R, np.zeros(t_ns.size, bool)) is None
    # A turn in forward flight carries its centripetal acceleration (1 m/s^2), which turns with the
    # body as the bias does: refused.
    t_ns, f, R, _ = _spin(30.0, 0.02, centripetal=1.0)
    assert accel_bias_from_spin(t_ns, f, R, np.zeros(t_ns.size, bool)) is None
    # Gusts (0.25 m/s^2 held for half-seconds) leave it looser than the gate: refused.
    t_ns, f, R, _ = _spin(30.0, 0.25)
    assert accel_bias_from_spin(t_ns, f, R, np.zeros(t_ns.size, bool)) is None


def test_the_flow_pairs_are_re_linearised_about_the_filters_vertical():
    """normal_corrected_flow adds d r / d n (down - n_prior) to each pair that recorded a normal prior,
    down taken from the attitude at the pair's start, and leaves the others (and flows without
    sensitivities) alone."""
    from pipeline.estimation.fuse import normal_corrected_flow
    from pipeline.so3 import quat_from_rotvec, quat_to_matrix

    t = np.arange(0, 1_000_000_000, 5_000_000, dtype=np.int64)
    tilt = np.radians([0.5, -0.3, 20.0])  # a heading as well: only the vertical matters
    R = np.tile(quat_to_matrix(quat_from_rotvec(tilt)), (t.size, 1, 1))
    down = -R[0, 2, :]
    S = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.0025, 0.0015, 0.0]])
    flow = {"t0_ns": np.array([0, 50_000_000, 100_000_000]), "rotvec": np.zeros((3, 3)),
            "normal_prior": np.array([[0.0, 0.0, -1.0], [np.nan] * 3, [0.01, 0.0, -1.0]]),
            "normal_sensitivity": np.stack([S, S, S])}
    out = normal_corrected_flow(flow, t, R)
    assert np.allclose(out["rotvec"][0], S @ (down - [0.0, 0.0, -1.0]))
    assert np.allclose(out["rotvec"][1], 0.0)
    assert np.allclose(out["rotvec"][2], S @ (down - [0.01, 0.0, -1.0]))
    assert abs(out["rotvec"][0, 2]) > 1e-6
    plain = {k: v for k, v in flow.items() if k != "normal_sensitivity"}
    assert normal_corrected_flow(plain, t, R) is plain


def test_the_flow_pairs_inside_a_motionless_span_are_left_to_the_zero_rate_updates():
    """flow_outside_still clears ``ok`` on the pairs whose both ends lie in motionless samples, counts
    the ok ones it cleared, and leaves pairs that start or end in motion (and the flow dict, when none
    lies inside) alone."""
    from pipeline.estimation.fuse import flow_outside_still

    t = np.arange(0, 2_000_000_000, 5_000_000, dtype=np.int64)  # 2 s at 200 Hz
    still = t < 1_000_000_000  # motionless for the first second
    t0 = np.arange(0, 1_950_000_000, 50_000_000, dtype=np.int64)
    flow = {"t0_ns": t0, "t1_ns": t0 + 50_000_000, "ok": np.ones(t0.size, bool)}
    flow["ok"][3] = False  # a pair the flow stage flagged: not counted
    out, left_out = flow_outside_still(flow, t, still)
    inside = (t0 + 50_000_000) < 1_000_000_000
    assert left_out == int(inside.sum()) - 1
    assert not out["ok"][inside].any()
    assert out["ok"][~inside].all()  # the pair straddling the end of the still span, and those after
    assert flow["ok"][0]  # the caller's dict untouched
    moving = {**flow, "ok": flow["ok"].copy()}
    same, none = flow_outside_still(moving, t, np.zeros(t.size, bool))
    assert same is moving and none == 0
