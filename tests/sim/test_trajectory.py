"""The true trajectory is self-consistent: integrating the true gyro gives the true attitude."""

from __future__ import annotations

import numpy as np

import pytest

from pipeline.sim.trajectory import (GRAVITY, SurveyPlan, figure_eight_flight, static_trajectory, survey_flight,
                                     windy_survey_flight)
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


@pytest.mark.parametrize("build", [figure_eight_flight, windy_survey_flight])
def test_other_dynamics_are_self_consistent_with_a_still_start(build):
    plan = SurveyPlan(duration_s=180.0, altitude_m=25.0)
    traj = build(plan, np.random.default_rng(3))
    t = np.arange(0.0, plan.duration_s, 1.0 / 200.0)
    q_true = traj.quaternion(t)
    q_int = integrate_gyro(q_true[0], np.round(t * 1e9).astype(np.int64), traj.angular_velocity(t))
    assert np.degrees(quat_angle_between(q_int, q_true)).max() < 1e-3
    still = t < plan.static_start_s
    assert np.abs(traj.angular_velocity(t[still])).max() < 1e-6
    np.testing.assert_allclose(traj.specific_force(t[still]), [[0.0, 0.0, GRAVITY]] * int(still.sum()), atol=1e-5)
    np.testing.assert_allclose(traj.velocity(t[-1:]), 0.0, atol=1e-6)  # back at rest on the ground
    assert abs(traj.position(t[-1:])[0, 2] - plan.gear_height_m) < 1e-6


def _accelerometer_vertical_error_deg(traj, t):
    """Angle between the specific force and the true body up: what gravity-only tilt gets wrong."""
    f = traj.specific_force(t)
    up = np.einsum("nji,j->ni", traj.rotation(t), [0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.sum(up * f, 1) / np.linalg.norm(f, axis=1), -1.0, 1.0)))


def test_independent_attitude_misleads_the_accelerometer_and_coupled_does_not():
    plan = SurveyPlan(duration_s=180.0, altitude_m=25.0)
    t = np.arange(0.0, plan.duration_s, 0.05)
    fig8 = figure_eight_flight(plan, np.random.default_rng(5))
    eul = np.degrees(quat_to_euler_zyx(fig8.quaternion(t)))
    assert 8.0 < np.abs(eul[:, 0]).max() < 16.0 and 8.0 < np.abs(eul[:, 1]).max() < 16.0  # about +-11 deg
    a_h = np.linalg.norm(fig8.acceleration(t)[:, :2], axis=1)
    assert 0.3 < np.quantile(a_h, 0.9) < 1.0  # the figure-eight's 0.3-0.6 m/s^2
    assert np.quantile(_accelerometer_vertical_error_deg(fig8, t), 0.9) > 1.5
    # In coordinated flight the specific force is along body z: its direction says "level" always.
    survey = survey_flight(plan)
    f = survey.specific_force(t)
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-9)


def test_rotor_drag_leans_the_multirotor_into_the_wind_without_accelerating():
    plan = SurveyPlan(duration_s=240.0, altitude_m=25.0)
    traj = windy_survey_flight(plan, np.random.default_rng(2), gust_m_s=0.0, wander_m_s2=0.0)
    t = np.linspace(traj.envelope.on_s + 5.0, traj.envelope.off_s - 5.0, 4000)
    hovering = (np.linalg.norm(traj.acceleration(t), axis=1) < 0.02) & (np.linalg.norm(traj.velocity(t), axis=1) < 0.1)
    t = t[hovering]
    assert t.size > 100
    up = traj.rotation(t)[:, :, 2]  # body z in the world
    lean = np.degrees(np.arccos(up[:, 2]))  # body z from the vertical
    assert np.all(lean > 5.0)  # 4 m/s wind x 0.3 /s drag: atan(1.2 / 9.8) = 7 deg
    # ... towards the wind's direction of travel (the drag pushes downwind, the thrust leans upwind).
    assert np.all(np.sum(up[:, :2] * traj.wind(t)[:, :2], axis=1) < 0)
    # The accelerometer still reads gravity there (no acceleration), but not along body z.
    f = traj.specific_force(t)
    assert np.abs(f[:, :2]).max() > 0.5
