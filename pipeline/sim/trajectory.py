"""Smooth, analytic multirotor trajectories with exactly consistent attitude and body rates.

Velocity (world ENU) is a sum of smoothed steps: each manoeuvre changes the velocity by ``dv`` with
an error-function profile of width ``sigma`` (a Gaussian acceleration pulse), so position, velocity
and acceleration are closed-form and infinitely smooth. Yaw is built the same way. Attitude follows
from differential flatness (coordinated flight): the body z axis is the thrust direction
``a + g e_z`` and the body x axis points along the yaw heading projected on the thrust plane. Body
rates come from a central difference of the attitude with a 0.1 ms step (error ~1e-9 rad/s), so
integrating the true gyro reproduces the true attitude.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

from pipeline.so3 import matrix_to_rotvec, quat_from_matrix

from pipeline.constants import GRAVITY  # re-exported: tests and callers import it from here
_SQRT2 = np.sqrt(2.0)
_SQRT2PI = np.sqrt(2.0 * np.pi)


def _step(x: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Smoothed unit step, 0 -> 1 (Gaussian CDF)."""
    return 0.5 * (1.0 + erf(x / (_SQRT2 * sigma)))


def _ramp(x: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Integral of the smoothed step: tends to 0 before and to x after."""
    return 0.5 * (x * (1.0 + erf(x / (_SQRT2 * sigma)))) + sigma / _SQRT2PI * np.exp(-0.5 * (x / sigma) ** 2)


def _pulse(x: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Derivative of the smoothed step (Gaussian density)."""
    return np.exp(-0.5 * (x / sigma) ** 2) / (_SQRT2PI * sigma)


@dataclass(frozen=True)
class Phase:
    """A named interval of the flight plan, in seconds from the start of the log."""

    name: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Trajectory:
    """A body trajectory: position p(t) [m, ENU], attitude R(t) body->world, t in seconds from start."""

    duration_s: float
    p0: np.ndarray
    yaw0: float
    step_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_dv: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    step_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_d: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phases: tuple[Phase, ...] = ()
    motors: tuple[float, float] | None = None  # motors running between these times [s]

    # --- translational kinematics -------------------------------------------------------------
    def position(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return self.p0[None, :] + _ramp(x, self.step_sigma[None, :]) @ self.step_dv

    def velocity(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return _step(x, self.step_sigma[None, :]) @ self.step_dv

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return _pulse(x, self.step_sigma[None, :]) @ self.step_dv

    def yaw(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.yaw_t[None, :]
        return self.yaw0 + _step(x, self.yaw_sigma[None, :]) @ self.yaw_d

    # --- attitude ------------------------------------------------------------------------------
    def rotation(self, t: np.ndarray) -> np.ndarray:
        """Body->world rotation matrices (n, 3, 3) from thrust direction and yaw (flatness)."""
        thrust = self.acceleration(t)
        thrust[:, 2] += GRAVITY
        z_b = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
        psi = self.yaw(t)
        x_c = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
        x_b = np.cross(y_b, z_b)
        return np.stack([x_b, y_b, z_b], axis=2)

    def quaternion(self, t: np.ndarray) -> np.ndarray:
        return quat_from_matrix(self.rotation(t))

    def angular_velocity(self, t: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """Body rates [rad/s] at ``t``: vee(log(R(t-h)^T R(t+h))) / 2h."""
        t = np.asarray(t, dtype=np.float64)
        Ra = self.rotation(t - h)
        Rb = self.rotation(t + h)
        rel = np.einsum("nji,njk->nik", Ra, Rb)
        return matrix_to_rotvec(rel) / (2.0 * h)

    def specific_force(self, t: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """Accelerometer truth [m/s^2] in the body frame: R^T (a - g_world)."""
        f_w = self.acceleration(t)
        f_w[:, 2] += GRAVITY
        if R is None:
            R = self.rotation(t)
        return np.einsum("nji,nj->ni", R, f_w)

    def motors_on(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        if self.motors is None:
            return np.zeros(t.shape, dtype=bool)
        return (t >= self.motors[0]) & (t <= self.motors[1])


def static_trajectory(duration_s: float, height_m: float = 0.0, yaw_rad: float = 0.0) -> Trajectory:
    """A motionless, level body (a calibration log on a table)."""
    return Trajectory(
        duration_s=float(duration_s),
        p0=np.array([0.0, 0.0, height_m]),
        yaw0=float(yaw_rad),
        phases=(Phase("static", 0.0, float(duration_s)),),
    )


@dataclass(frozen=True)
class SurveyPlan:
    """Parameters of a multirotor survey flight (all SI)."""

    duration_s: float = 180.0
    static_start_s: float = 20.0
    static_end_s: float = 10.0
    altitude_m: float = 30.0
    gear_height_m: float = 0.3  # camera height above the ground while landed
    climb_rate_m_s: float = 2.5
    speed_m_s: float = 5.0
    leg_length_m: float = 80.0
    leg_spacing_m: float = 20.0
    turn_sigma_s: float = 1.2
    yaw_spin: bool = True  # a full turn in place before the survey
    yaw0_rad: float = 0.3


def survey_flight(plan: SurveyPlan) -> Trajectory:
    """Motionless start, climb, a yaw spin, a lawnmower survey with coordinated turns, descent, landing.

    The number of survey legs is chosen to fill ``plan.duration_s``; the remainder is spent hovering.
    """
    steps: list[tuple[float, np.ndarray, float]] = []
    yaws: list[tuple[float, float, float]] = []
    phases: list[Phase] = []
    sig = plan.turn_sigma_s
    climb_s = (plan.altitude_m - plan.gear_height_m) / plan.climb_rate_m_s
    vz = plan.climb_rate_m_s
    margin = 5.0 * sig  # keeps smoothed manoeuvres apart from the static parts (pulse < 4e-6 there)

    t = plan.static_start_s + margin
    phases.append(Phase("static_start", 0.0, plan.static_start_s))
    takeoff = plan.static_start_s
    steps.append((t, np.array([0.0, 0.0, vz]), sig))
    steps.append((t + climb_s, np.array([0.0, 0.0, -vz]), sig))
    phases.append(Phase("climb", takeoff, t + climb_s + margin))
    t += climb_s + margin

    if plan.yaw_spin:
        yaws.append((t + 2.0 * sig, 2.0 * np.pi, 2.0 * sig))
        phases.append(Phase("yaw_spin", t, t + 4.0 * sig + margin))
        t += 4.0 * sig + margin

    # Fixed cost of what follows the survey's stop: descent, landing margin, static end.
    tail = climb_s + 2 * margin + plan.static_end_s
    leg_s = plan.leg_length_m / plan.speed_m_s
    cross_s = plan.leg_spacing_m / plan.speed_m_s
    available = plan.duration_s - t - tail - margin
    if available < 2 * margin:
        raise ValueError(
            f"duration {plan.duration_s:.0f} s is too short for this flight plan (need at least "
            f"{t + tail + 3 * margin:.0f} s)"
        )
    n_legs = int((available - margin + cross_s) // (leg_s + cross_s))
    if n_legs < 1:
        n_legs, leg_s = 1, max(available - 2 * margin, sig)
    survey_start = t
    v = plan.speed_m_s
    # Turn to the first leg's heading (east: yaw 0, legs alternate east / west), then accelerate.
    yaws.append((t, -plan.yaw0_rad, sig))
    t += margin
    direction = np.array([1.0, 0.0, 0.0])
    steps.append((t, v * direction, sig))
    for leg in range(n_legs):
        t += leg_s
        if leg == n_legs - 1:
            break
        turn = 1.0 if leg % 2 == 0 else -1.0  # left turns, then right turns: yaw stays bounded
        north = np.array([0.0, 1.0, 0.0])
        steps.append((t, v * north - v * direction, sig))
        yaws.append((t, turn * np.pi / 2, sig))
        t += cross_s
        direction = -direction
        steps.append((t, v * direction - v * north, sig))
        yaws.append((t, turn * np.pi / 2, sig))
    steps.append((t, -v * direction, sig))
    phases.append(Phase("survey", survey_start, t + margin))
    t += margin
    hover = plan.duration_s - tail - t
    if hover > 0:
        phases.append(Phase("hover", t, t + hover))
        t += hover
    descent_start = t
    steps.append((t, np.array([0.0, 0.0, -vz]), sig))
    steps.append((t + climb_s, np.array([0.0, 0.0, vz]), sig))
    t += climb_s + 2 * margin
    phases.append(Phase("descent", descent_start, t))
    phases.append(Phase("static_end", t, plan.duration_s))
    motors = (takeoff, t)

    return Trajectory(
        duration_s=float(plan.duration_s),
        p0=np.array([0.0, 0.0, plan.gear_height_m]),
        yaw0=float(plan.yaw0_rad),
        step_t=np.array([s[0] for s in steps]),
        step_dv=np.array([s[1] for s in steps]).reshape(-1, 3),
        step_sigma=np.array([s[2] for s in steps]),
        yaw_t=np.array([y[0] for y in yaws]),
        yaw_d=np.array([y[1] for y in yaws]),
        yaw_sigma=np.array([y[2] for y in yaws]),
        phases=tuple(phases),
        motors=motors,
    )
