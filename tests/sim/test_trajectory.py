"""The true trajectory is self-consistent: integrating the true gyro gives the true attitude."""

from __future__ import annotations

import numpy as np

from pipeline.sim.trajectory import GRAVITY, SurveyPlan, static_trajectory, survey_flight
from pipeline.so3 import integrate_gyro, quat_angle_between, quat_to_euler_zyx


def test_noiseless_gyro_integration_reproduces_attitude_after_120_s():
    traj = survey_flight(SurveyPlan(duration_s=180.0))
    t = np.arange(0.0, 120.0 + 1e-9, 1.0 / 200.0)
    q_true = traj.quaternion(t)
    q_int = integrate_gyro(q_true[0], np.round(t * 1e9).astype(np.int64), traj.angular_velocity(t))
    err_deg = np.degrees(quat_angle_between(q_int, q_true))
    assert err_deg[-1] < 1e-3
    assert err_deg.max() < 1e-3
    # ... and the flight really moved: the attitude changed by tens of degrees on the way.
    assert np.degrees(quat_angle_between(q_true, q_true[:1]).max()) > 30


def test_flight_has_static_start_coordinated_turns_and_returns_to_rest():
    plan = SurveyPlan(duration_s=240.0)
    traj = survey_flight(plan)
    names = [p.name for p in traj.phases]
    assert names[0] == "static_start" and names[-1] == "static_end"
    assert {"climb", "yaw_spin", "survey", "descent"} <= set(names)
    t_static = np.linspace(0.0, plan.static_start_s, 200)
    assert np.abs(traj.angular_velocity(t_static)).max() < 1e-6
    np.testing.assert_allclose(traj.specific_force(t_static), [[0.0, 0.0, GRAVITY]] * 200, atol=1e-5)
    t = np.linspace(0.0, plan.duration_s, 20000)
    p = traj.position(t)
    assert p[:, 2].max() > 0.95 * plan.altitude_m
    eul = np.degrees(quat_to_euler_zyx(traj.quaternion(t)))
    assert 5.0 < np.abs(eul[:, 0]).max() < 35.0  # banked turns
    assert 3.0 < np.abs(eul[:, 1]).max() < 35.0  # pitch to accelerate and brake
    # Coordinated flight: no lateral specific force in the body frame (thrust along body z).
    f = traj.specific_force(t)
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(traj.velocity(t[-1:]), 0.0, atol=1e-9)


def test_static_trajectory_is_level_and_motionless():
    traj = static_trajectory(3600.0)
    t = np.linspace(0, 3600, 50)
    np.testing.assert_allclose(traj.quaternion(t), [[1, 0, 0, 0]] * 50, atol=1e-12)
    np.testing.assert_allclose(traj.specific_force(t), [[0, 0, GRAVITY]] * 50, atol=1e-12)
