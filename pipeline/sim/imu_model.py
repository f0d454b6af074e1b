"""IMU error model: the five IEEE 952 terms per axis plus turn-on bias, thermal drift, scale factor
and vibration, generated as a stream so that hours of 200 Hz data need only one chunk in memory.

Mechanisms (per axis, gyro in rad/s, accelerometer in m/s^2):
- quantization Q: IEEE 952's model of angle (velocity) quantization: a white error of std Q on the
  integrated output, i.e. ``(e[k+1] - e[k]) / dt`` on the rate, giving exactly 3 Q^2 / tau^2. (Rounding
  a real integral behaves so only when the signal dithers it over many steps per sample; a
  modelled white error keeps the term exact whatever the other terms are.)
- white noise N: discrete std ``N / sqrt(dt)``.
- bias instability B: true flicker (1/f) noise over a band of correlation times, realised as a sum
  of first-order Gauss-Markov processes with log-spaced time constants and equal variances
  ``B^2 ln(r) / pi`` (r: ratio between neighbouring time constants). The sum's spectrum approximates
  S(f) = B^2 / (2 pi f), whose Allan deviation plateau is 0.664 B. :func:`flicker_avar` gives the exact
  Allan variance of what is generated.
- rate random walk K: a random walk with increments ``K sqrt(dt)``.
- rate ramp R: a deterministic ramp ``+-R t``.
- turn-on bias, thermal warm-up drift ``A (1 - exp(-t / T_th))``, scale factor error, and motor
  vibration (a sinusoid at ``vibration_hz`` plus broadband noise of the same size) while the motors run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from pipeline.calib.allan_model import gauss_markov_avar
from pipeline.errors import ConfigError

TERMS = ("quantization", "white", "bias_instability", "rate_random_walk", "rate_ramp")

#: Units of each parameter, per sensor.
UNITS = {
    "gyro": {
        "quantization": "rad", "white": "rad/s/sqrt(Hz)", "bias_instability": "rad/s",
        "rate_random_walk": "rad/s^2/sqrt(Hz)", "rate_ramp": "rad/s^2", "turn_on_bias": "rad/s",
        "thermal_drift": "rad/s", "thermal_time_constant_s": "s", "scale_factor": "1", "vibration": "rad/s",
    },
    "accel": {
        "quantization": "m/s", "white": "m/s^2/sqrt(Hz)", "bias_instability": "m/s^2",
        "rate_random_walk": "m/s^3/sqrt(Hz)", "rate_ramp": "m/s^3", "turn_on_bias": "m/s^2",
        "thermal_drift": "m/s^2", "thermal_time_constant_s": "s", "scale_factor": "1", "vibration": "m/s^2",
    },
}


def _vec3(value) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SensorErrors:
    """Error parameters of one triad (gyro or accelerometer); each is a per-axis (3,) array.

    ``turn_on_bias`` and ``scale_factor`` are 1-sigma of a per-run random draw; the others are the
    actual values used.
    """

    quantization: np.ndarray
    white: np.ndarray
    bias_instability: np.ndarray
    rate_random_walk: np.ndarray
    rate_ramp: np.ndarray
    turn_on_bias: np.ndarray
    thermal_drift: np.ndarray
    thermal_time_constant_s: np.ndarray
    scale_factor: np.ndarray
    vibration: np.ndarray

    @staticmethod
    def make(**values) -> "SensorErrors":
        return SensorErrors(**{k: _vec3(v) for k, v in values.items()})

    def replace(self, **values) -> "SensorErrors":
        return dataclasses.replace(self, **{k: _vec3(v) for k, v in values.items()})

    def as_dict(self) -> dict[str, list[float]]:
        return {f.name: getattr(self, f.name).tolist() for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class ImuModel:
    """A complete IMU error model: both triads and the shared band of the flicker noise."""

    name: str
    gyro: SensorErrors
    accel: SensorErrors
    flicker_tau_min_s: float = 0.01
    flicker_tau_max_s: float = 2.0e4
    flicker_poles_per_decade: int = 2
    vibration_hz: float = 73.0

    def flicker_time_constants(self, dt: float) -> np.ndarray:
        """Correlation times of the Gauss-Markov processes that make up the flicker noise."""
        lo = max(self.flicker_tau_min_s, 2.0 * dt)  # an AR(1) needs a couple of samples per time constant
        decades = np.log10(self.flicker_tau_max_s / lo)
        n = max(int(np.ceil(decades * self.flicker_poles_per_decade)) + 1, 2)
        return np.geomspace(lo, self.flicker_tau_max_s, n)

    def with_overrides(self, overrides: dict[str, object]) -> "ImuModel":
        """Apply ``{"gyro.white": 1e-4, "accel.rate_ramp": [0, 0, 1e-6], "vibration_hz": 80}``."""
        model = self
        for key, value in overrides.items():
            sensor, _, term = key.partition(".")
            if sensor in ("gyro", "accel") and term:
                errs = getattr(model, sensor)
                if term not in {f.name for f in dataclasses.fields(SensorErrors)}:
                    raise ConfigError(f"unknown IMU error term {key!r}; terms: {', '.join(UNITS['gyro'])}")
                try:
                    model = dataclasses.replace(model, **{sensor: errs.replace(**{term: value})})
                except ValueError as exc:
                    raise ConfigError(f"{key}: needs a number or three numbers ({exc})") from None
            elif key in ("flicker_tau_min_s", "flicker_tau_max_s", "vibration_hz", "flicker_poles_per_decade"):
                model = dataclasses.replace(model, **{key: type(getattr(model, key))(value)})
            else:
                raise ConfigError(f"unknown IMU parameter {key!r} (use gyro.TERM, accel.TERM, vibration_hz, flicker_tau_min_s, flicker_tau_max_s)")
        return model

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "gyro": self.gyro.as_dict(),
            "accel": self.accel.as_dict(),
            "units": UNITS,
            "flicker_tau_min_s": self.flicker_tau_min_s,
            "flicker_tau_max_s": self.flicker_tau_max_s,
            "flicker_poles_per_decade": self.flicker_poles_per_decade,
            "vibration_hz": self.vibration_hz,
        }


_DEG = np.pi / 180.0
_DEG_H = _DEG / 3600.0

#: Presets. Consumer: an InvenSense ICM-20602 / MPU-6000 class part on a small multirotor
#: (datasheet noise densities 0.004-0.005 deg/s/sqrt(Hz) and 100-400 ug/sqrt(Hz), raised to what
#: such parts measure on a board). Tactical: a Sensonor STIM300 / ADIS16488 class IMU
#: (ARW 0.15 deg/sqrt(h), bias instability 0.5 deg/h; VRW 0.06 m/s/sqrt(h), 0.05 mg).
PRESETS: dict[str, ImuModel] = {
    "consumer": ImuModel(
        name="consumer",
        gyro=SensorErrors.make(
            quantization=1.5e-6, white=2.0e-4, bias_instability=10.0 * _DEG_H,
            rate_random_walk=3.0e-6, rate_ramp=2.0e-8, turn_on_bias=0.5 * _DEG,
            thermal_drift=5.0e-5, thermal_time_constant_s=300.0, scale_factor=5e-3, vibration=0.02,
        ),
        accel=SensorErrors.make(
            quantization=7.0e-6, white=2.0e-3, bias_instability=1.0e-3,
            rate_random_walk=5.0e-5, rate_ramp=1.0e-7, turn_on_bias=0.05,
            thermal_drift=5.0e-4, thermal_time_constant_s=300.0, scale_factor=5e-3, vibration=0.8,
        ),
    ),
    "tactical": ImuModel(
        name="tactical",
        gyro=SensorErrors.make(
            quantization=1.0e-7, white=0.15 * _DEG / 60.0, bias_instability=0.5 * _DEG_H,
            rate_random_walk=5.0e-8, rate_ramp=1.0e-10, turn_on_bias=5.0 * _DEG_H,
            thermal_drift=5.0e-6, thermal_time_constant_s=600.0, scale_factor=5e-4, vibration=0.005,
        ),
        accel=SensorErrors.make(
            quantization=1.0e-6, white=0.06 / 60.0, bias_instability=5.0e-4,
            rate_random_walk=5.0e-6, rate_ramp=1.0e-9, turn_on_bias=5.0e-3,
            thermal_drift=5.0e-5, thermal_time_constant_s=600.0, scale_factor=3e-4, vibration=0.3,
        ),
    ),
}


def preset(name: str) -> ImuModel:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown IMU preset {name!r}; presets: {', '.join(PRESETS)}") from None


def flicker_avar(tau: np.ndarray, B: float, time_constants: np.ndarray) -> np.ndarray:
    """Exact Allan variance of the generated flicker noise (sum of independent GM processes)."""
    ratio = time_constants[1] / time_constants[0]
    sigma = B * np.sqrt(np.log(ratio) / np.pi)
    return sum(gauss_markov_avar(tau, sigma, T) for T in time_constants)


@dataclass
class _TriadState:
    flicker: np.ndarray  # (poles, 3) current GM states
    rrw: np.ndarray  # (3,)
    angle_error: np.ndarray  # (3,) last angle quantization error


@dataclass
class ImuErrorStream:
    """Applies an :class:`ImuModel` to true signals, chunk after chunk, with all state carried over.

    The per-run draws (turn-on bias, scale factor, ramp sign, vibration phase) are in ``draws``.
    """

    model: ImuModel
    rate_hz: float
    rng: np.random.Generator
    draws: dict = field(init=False)
    _state: dict = field(init=False)
    _taus: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        dt = 1.0 / self.rate_hz
        self._taus = self.model.flicker_time_constants(dt)
        ratio = self._taus[1] / self._taus[0]
        self.draws = {}
        self._state = {}
        for name in ("gyro", "accel"):
            errs: SensorErrors = getattr(self.model, name)
            sigma = errs.bias_instability * np.sqrt(np.log(ratio) / np.pi)
            self.draws[name] = {
                "turn_on_bias": (errs.turn_on_bias * self.rng.standard_normal(3)).tolist(),
                "scale_factor": (errs.scale_factor * self.rng.standard_normal(3)).tolist(),
                "rate_ramp_sign": self.rng.choice([-1.0, 1.0], 3).tolist(),
                "thermal_sign": self.rng.choice([-1.0, 1.0], 3).tolist(),
                "vibration_phase": self.rng.uniform(0, 2 * np.pi, 3).tolist(),
            }
            self._state[name] = _TriadState(
                flicker=sigma[None, :] * self.rng.standard_normal((len(self._taus), 3)),  # stationary start
                rrw=np.zeros(3),
                angle_error=errs.quantization * self.rng.standard_normal(3),
            )

    @property
    def flicker_time_constants(self) -> np.ndarray:
        return self._taus

    def apply(self, sensor: str, t_s: np.ndarray, truth: np.ndarray, motors_on: np.ndarray) -> np.ndarray:
        """Measured values for one triad: ``truth`` (n, 3) at sample times ``t_s`` (n,) [s]."""
        errs: SensorErrors = getattr(self.model, sensor)
        draws = self.draws[sensor]
        st: _TriadState = self._state[sensor]
        n = truth.shape[0]
        dt = 1.0 / self.rate_hz
        rng = self.rng
        t = t_s[:, None]

        out = truth * (1.0 + np.asarray(draws["scale_factor"]))[None, :]
        out += np.asarray(draws["turn_on_bias"])[None, :]
        out += (errs.thermal_drift * np.asarray(draws["thermal_sign"]))[None, :] * (
            1.0 - np.exp(-t / errs.thermal_time_constant_s[None, :]))
        out += (errs.rate_ramp * np.asarray(draws["rate_ramp_sign"]))[None, :] * t
        out += (errs.white / np.sqrt(dt))[None, :] * rng.standard_normal((n, 3))

        # Bias instability: sum of Gauss-Markov processes, each an AR(1) filtered in C by lfilter.
        ratio = self._taus[1] / self._taus[0]
        sigma = errs.bias_instability * np.sqrt(np.log(ratio) / np.pi)
        if np.any(sigma > 0):
            for j, T in enumerate(self._taus):
                phi = np.exp(-dt / T)
                w = rng.standard_normal((n, 3)) * (sigma * np.sqrt(1.0 - phi * phi))[None, :]
                x, _ = lfilter([1.0], [1.0, -phi], w, axis=0, zi=(phi * st.flicker[j])[None, :])
                out += x
                st.flicker[j] = x[-1]

        # Rate random walk.
        if np.any(errs.rate_random_walk > 0):
            walk = st.rrw[None, :] + np.cumsum(
                rng.standard_normal((n, 3)) * (errs.rate_random_walk * np.sqrt(dt))[None, :], axis=0)
            out += walk
            st.rrw = walk[-1].copy()

        # Vibration while the motors run: a tone plus broadband noise of the same rms.
        if np.any(motors_on) and np.any(errs.vibration > 0):
            tone = np.sin(2 * np.pi * self.model.vibration_hz * t + np.asarray(draws["vibration_phase"])[None, :])
            vib = errs.vibration[None, :] * (np.sqrt(2.0) * tone + rng.standard_normal((n, 3))) / np.sqrt(2.0)
            out += vib * motors_on[:, None]

        # Quantization (IEEE 952 model): differenced white angle error.
        if np.any(errs.quantization > 0):
            e = rng.standard_normal((n, 3)) * errs.quantization[None, :]
            out += np.diff(np.vstack([st.angle_error[None, :], e]), axis=0) / dt
            st.angle_error = e[-1].copy()
        return out
