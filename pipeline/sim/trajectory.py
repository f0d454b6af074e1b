"""Smooth, analytic flight trajectories with exactly consistent attitude and body rates.

Velocity (world ENU) is a sum of smoothed steps: each manoeuvre changes the velocity by ``dv`` with
an error-function profile of width ``sigma`` (a Gaussian acceleration pulse), so position, velocity
and acceleration are closed-form and infinitely smooth. Yaw is built the same way. Sinusoids under a
smooth envelope (zero on the ground) may be added to the position (a figure-eight, a position hold
wandering in gusts). Three attitude dynamics (``DYNAMICS``):

- ``coupled``: differential flatness of a multirotor in coordinated flight: body z is the thrust
  direction ``a + g e_z``, body x the yaw heading projected on the thrust plane. The accelerometer
  then always reads along body z, whatever the acceleration.
- ``independent``: roll and pitch are their own sinusoids (a gimbal, a handheld camera, a vehicle
  that banks for its own reasons), unrelated to the horizontal acceleration: the specific force's
  direction in the body frame then misleads about the vertical by atan(a_h / g).
- ``drag_wind``: a multirotor with rotor drag in a gusty wind: the thrust balances the acceleration,
  gravity and the rotor drag ``-D (I - z z^T) (v - w)`` (linear in the air-relative velocity, in the
  rotor plane), so the vehicle leans into the wind without accelerating, and gusts move it.

Body rates come from a central difference of the attitude with a 0.1 ms step (error ~1e-9 rad/s),
so integrating the true gyro reproduces the true attitude.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

from pipeline.so3 import matrix_to_rotvec, quat_from_matrix

from pipeline.constants import GRAVITY  # re-exported: tests and callers import it from here

DYNAMICS = ("coupled", "independent", "drag_wind")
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


def _waves(t: np.ndarray, amp: np.ndarray, omega: np.ndarray, phase: np.ndarray, order: int) -> np.ndarray:
    """Sum of sinusoids sum_i amp_i sin(omega_i t + phase_i), or its ``order``-th derivative (n, d)."""
    arg = np.asarray(t, dtype=np.float64)[:, None] * omega[None, :] + phase[None, :]
    basis = (np.sin, np.cos, lambda x: -np.sin(x))[order](arg) * omega[None, :] ** order
    return basis @ amp


@dataclass(frozen=True)
class Envelope:
    """A smooth on/off window: 0 before ``on_s``, 1 between, 0 after ``off_s`` (edges of width sigma)."""

    on_s: float
    off_s: float
    sigma_s: float

    def value(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """The envelope (order 0) or its first or second time derivative."""
        t = np.asarray(t, dtype=np.float64)
        s = self.sigma_s
        a, b = t - self.on_s, t - self.off_s
        Sa, Sb = _step(a, s), _step(b, s)
        if order == 0:
            return Sa * (1.0 - Sb)
        Pa, Pb = _pulse(a, s), _pulse(b, s)
        if order == 1:
            return Pa * (1.0 - Sb) - Sa * Pb
        dPa, dPb = -a / s**2 * Pa, -b / s**2 * Pb
        return dPa * (1.0 - Sb) - 2.0 * Pa * Pb - Sa * dPb


def _rz(psi: np.ndarray) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    z, o = np.zeros_like(psi), np.ones_like(psi)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _ry(th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    z, o = np.zeros_like(th), np.ones_like(th)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rx(ph: np.ndarray) -> np.ndarray:
    c, s = np.cos(ph), np.sin(ph)
    z, o = np.zeros_like(ph), np.ones_like(ph)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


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
    dynamics: str = "coupled"  # one of DYNAMICS
    envelope: Envelope | None = None  # where the sinusoids below act (in the air)
    # Position sinusoids [m] (m, 3), angular frequencies [rad/s] and phases [rad], under the envelope.
    wave_amp: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    wave_omega: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wave_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # "independent": roll and pitch sinusoids [rad] (k, 2), under the envelope.
    tilt_amp: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tilt_omega: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tilt_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # "drag_wind": rotor drag coefficient [1/s] and the wind [m/s]: mean plus gust sinusoids (g, 3).
    drag_per_s: float = 0.0
    wind_mean: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gust_amp: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gust_omega: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gust_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))

    # --- translational kinematics -------------------------------------------------------------
    def _wave(self, t: np.ndarray, order: int) -> np.ndarray:
        """The enveloped position sinusoids e(t) s(t), or their first / second derivative."""
        t = np.asarray(t, dtype=np.float64)
        if self.envelope is None or self.wave_omega.size == 0:
            return np.zeros((t.size, 3))
        e = [self.envelope.value(t, k)[:, None] for k in range(order + 1)]
        s = [_waves(t, self.wave_amp, self.wave_omega, self.wave_phase, k) for k in range(order + 1)]
        if order == 0:
            return e[0] * s[0]
        if order == 1:
            return e[1] * s[0] + e[0] * s[1]
        return e[2] * s[0] + 2.0 * e[1] * s[1] + e[0] * s[2]

    def position(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return self.p0[None, :] + _ramp(x, self.step_sigma[None, :]) @ self.step_dv + self._wave(t, 0)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return _step(x, self.step_sigma[None, :]) @ self.step_dv + self._wave(t, 1)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.step_t[None, :]
        return _pulse(x, self.step_sigma[None, :]) @ self.step_dv + self._wave(t, 2)

    def wind(self, t: np.ndarray) -> np.ndarray:
        """Wind velocity [m/s, ENU] (zero on the ground, where it does not move the vehicle)."""
        t = np.asarray(t, dtype=np.float64)
        if self.envelope is None:
            return np.zeros((t.size, 3))
        w = self.wind_mean[None, :] + (_waves(t, self.gust_amp, self.gust_omega, self.gust_phase, 0)
                                       if self.gust_omega.size else 0.0)
        return self.envelope.value(t)[:, None] * w

    def yaw(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, dtype=np.float64)[:, None] - self.yaw_t[None, :]
        return self.yaw0 + _step(x, self.yaw_sigma[None, :]) @ self.yaw_d

    # --- attitude ------------------------------------------------------------------------------
    def rotation(self, t: np.ndarray) -> np.ndarray:
        """Body->world rotation matrices (n, 3, 3) of the trajectory's dynamics."""
        t = np.asarray(t, dtype=np.float64)
        psi = self.yaw(t)
        if self.dynamics == "independent":
            tilt = np.zeros((t.size, 2))
            if self.envelope is not None and self.tilt_omega.size:
                tilt = self.envelope.value(t)[:, None] * _waves(t, self.tilt_amp, self.tilt_omega, self.tilt_phase, 0)
            return _rz(psi) @ _ry(tilt[:, 1]) @ _rx(tilt[:, 0])
        thrust = self.acceleration(t)
        thrust[:, 2] += GRAVITY
        z_b = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
        if self.drag_per_s > 0.0:
            # T z / m = a + g e_z + D (I - z z^T) v_air: solved by fixed-point iteration (the drag term
            # is a fifth of gravity at most, so three rounds converge to ~1e-4 rad; the attitude only
            # has to be smooth and defined, the IMU truth is derived from it exactly).
            v_air = self.velocity(t) - self.wind(t)
            for _ in range(3):
                v_plane = v_air - np.sum(v_air * z_b, axis=1, keepdims=True) * z_b
                z_b = thrust + self.drag_per_s * v_plane
                z_b /= np.linalg.norm(z_b, axis=1, keepdims=True)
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
    steps, yaws, phases, t = _take_off(plan)
    sig, climb_s, vz, margin = _timing(plan)
    takeoff = plan.static_start_s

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

    return _as_trajectory(plan, steps, yaws, phases, motors)


def _timing(plan: SurveyPlan) -> tuple[float, float, float, float]:
    """Manoeuvre width, climb duration, climb rate and the margin that keeps smoothed manoeuvres
    apart from the static parts (5 widths: the pulse is below 4e-6 there)."""
    return plan.turn_sigma_s, (plan.altitude_m - plan.gear_height_m) / plan.climb_rate_m_s, plan.climb_rate_m_s, \
        5.0 * plan.turn_sigma_s


def _take_off(plan: SurveyPlan) -> tuple[list, list, list, float]:
    """Motionless start, climb to the altitude and (optionally) a yaw spin: velocity steps, yaw steps,
    phases, and the time the flight proper may begin."""
    steps: list[tuple[float, np.ndarray, float]] = []
    yaws: list[tuple[float, float, float]] = []
    sig, climb_s, vz, margin = _timing(plan)
    phases = [Phase("static_start", 0.0, plan.static_start_s)]
    t = plan.static_start_s + margin
    steps += [(t, np.array([0.0, 0.0, vz]), sig), (t + climb_s, np.array([0.0, 0.0, -vz]), sig)]
    phases.append(Phase("climb", plan.static_start_s, t + climb_s + margin))
    t += climb_s + margin
    if plan.yaw_spin:
        yaws.append((t + 2.0 * sig, 2.0 * np.pi, 2.0 * sig))
        phases.append(Phase("yaw_spin", t, t + 4.0 * sig + margin))
        t += 4.0 * sig + margin
    return steps, yaws, phases, t


def _cruise_window(plan: SurveyPlan) -> tuple[list, list, list, float, float, float]:
    """The take-off (:func:`_take_off`), then the cruise window up to the descent, which follows, then
    the still end. Returns steps, yaws, phases, cruise start, cruise end and the motors' stop time."""
    steps, yaws, phases, t = _take_off(plan)
    sig, climb_s, vz, margin = _timing(plan)
    tail = climb_s + 2 * margin + plan.static_end_s
    end = plan.duration_s - tail
    if end - t < 30.0:
        raise ValueError(f"duration {plan.duration_s:.0f} s is too short for this flight plan (need at least "
                         f"{t + tail + 30.0:.0f} s)")
    steps += [(end, np.array([0.0, 0.0, -vz]), sig), (end + climb_s, np.array([0.0, 0.0, vz]), sig)]
    phases.append(Phase("descent", end, end + climb_s + 2 * margin))
    phases.append(Phase("static_end", end + climb_s + 2 * margin, plan.duration_s))
    return steps, yaws, phases, t, end, end + climb_s + 2 * margin


def _as_trajectory(plan: SurveyPlan, steps, yaws, phases, motors, **kw) -> Trajectory:
    return Trajectory(
        duration_s=float(plan.duration_s), p0=np.array([0.0, 0.0, plan.gear_height_m]), yaw0=float(plan.yaw0_rad),
        step_t=np.array([s[0] for s in steps]), step_dv=np.array([s[1] for s in steps]).reshape(-1, 3),
        step_sigma=np.array([s[2] for s in steps]), yaw_t=np.array([y[0] for y in yaws]),
        yaw_d=np.array([y[1] for y in yaws]), yaw_sigma=np.array([y[2] for y in yaws]),
        phases=tuple(phases), motors=motors, **kw)


def figure_eight_flight(plan: SurveyPlan, rng: np.random.Generator, tilt_deg: float = 11.0,
                        accel_m_s2: float = 0.45) -> Trajectory:
    """Still start, climb, spin, then a figure-eight at constant height with roll and pitch
    oscillating by about ``tilt_deg`` on their own (``independent`` dynamics), descent, still end.

    The figure-eight's horizontal accelerations peak near ``accel_m_s2`` (x: A w^2, y: (A/4)(2w)^2),
    its period is 30-45 s and its axis random; the tilt is two sinusoids per axis (periods 4-8 s
    and 1.5-3 s), so the attitude has nothing to do with the acceleration.
    """
    steps, yaws, phases, c0, c1, stop = _cruise_window(plan)
    phases.insert(-2, Phase("figure_eight", c0, c1))
    env = Envelope(c0 + 10.0, c1 - 10.0, 4.0)  # edges slow enough to add little acceleration
    w = 2.0 * np.pi / rng.uniform(30.0, 45.0)
    a = accel_m_s2 * rng.uniform(0.85, 1.15)
    A = a / w**2
    psi = rng.uniform(0.0, 2.0 * np.pi)
    ax = np.array([np.cos(psi), np.sin(psi), 0.0])
    ay = np.array([-np.sin(psi), np.cos(psi), 0.0])
    wave_amp = np.stack([A * ax, 0.25 * A * ay])
    wave_omega = np.array([w, 2.0 * w])
    wave_phase = np.array([-w * c0, -2.0 * w * c0])
    tilt = np.radians(tilt_deg)
    tilt_amp = np.array([[tilt * rng.uniform(0.8, 1.0), 0.0], [0.0, tilt * rng.uniform(0.8, 1.0)],
                         [0.25 * tilt, 0.0], [0.0, 0.25 * tilt]])
    tilt_omega = 2.0 * np.pi / np.array([rng.uniform(4.0, 8.0), rng.uniform(4.0, 8.0), rng.uniform(1.5, 3.0),
                                         rng.uniform(1.5, 3.0)])
    tilt_phase = rng.uniform(0.0, 2.0 * np.pi, 4)
    # A few heading changes during the figure-eight (the camera's yaw, a gimbal panning).
    for k, tk in enumerate(np.linspace(c0 + 10.0, c1 - 10.0, 3)):
        yaws.append((tk, (-1.0) ** k * np.radians(rng.uniform(30.0, 90.0)), plan.turn_sigma_s * 2.0))
    return _as_trajectory(plan, steps, yaws, phases, (plan.static_start_s, stop), dynamics="independent",
                          envelope=env, wave_amp=wave_amp, wave_omega=wave_omega, wave_phase=wave_phase,
                          tilt_amp=tilt_amp, tilt_omega=tilt_omega, tilt_phase=tilt_phase)


def windy_survey_flight(plan: SurveyPlan, rng: np.random.Generator, drag_per_s: float = 0.3,
                        wind_m_s: float = 4.0, gust_m_s: float = 1.5, wander_m_s2: float = 0.25) -> Trajectory:
    """The survey flight of a multirotor with rotor drag (``drag_per_s``) in a wind of ``wind_m_s``
    from a random direction with gusts (three sinusoids per horizontal axis, periods 3-20 s, about
    ``gust_m_s`` each), whose position hold wanders by accelerations of about ``wander_m_s2``
    (periods 6-20 s): the ``drag_wind`` dynamics. The wind acts from shortly after take-off to the
    middle of the descent."""
    base = survey_flight(plan)
    on = float(base.step_t[0]) + 4.0  # 4 s into the climb: none of it reaches the still start (10 sigma)
    descent = next(p for p in base.phases if p.name == "descent")
    env = Envelope(on, descent.start_s + 0.5 * (descent.end_s - descent.start_s), 1.0)
    heading = rng.uniform(0.0, 2.0 * np.pi)
    wind_mean = wind_m_s * np.array([np.cos(heading), np.sin(heading), 0.0])
    gust_omega = 2.0 * np.pi / rng.uniform(3.0, 20.0, 6)
    gust_amp = np.zeros((6, 3))
    gust_amp[:3, 0] = gust_m_s * rng.uniform(0.5, 1.0, 3)
    gust_amp[3:, 1] = gust_m_s * rng.uniform(0.5, 1.0, 3)
    wave_omega = 2.0 * np.pi / rng.uniform(6.0, 20.0, 4)
    wave_amp = np.zeros((4, 3))
    wave_amp[:2, 0] = wander_m_s2 * rng.uniform(0.5, 1.0, 2) / wave_omega[:2] ** 2
    wave_amp[2:, 1] = wander_m_s2 * rng.uniform(0.5, 1.0, 2) / wave_omega[2:] ** 2
    return dataclasses.replace(
        base, dynamics="drag_wind", envelope=env, drag_per_s=float(drag_per_s), wind_mean=wind_mean,
        gust_amp=gust_amp, gust_omega=gust_omega, gust_phase=rng.uniform(0.0, 2.0 * np.pi, 6),
        wave_amp=wave_amp, wave_omega=wave_omega, wave_phase=rng.uniform(0.0, 2.0 * np.pi, 4))
