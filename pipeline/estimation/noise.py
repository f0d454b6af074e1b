"""The IMU noise model the filter runs with, from wherever the user has one.

Sources, in the order ``resolve`` tries them when several are given (the CLI and the stages pick
one; each result says which it is):

1. ``calibration``: flightfuse's ``imu_noise.yaml`` (Allan five-term fit of a static log).
2. ``kalibr``: a Kalibr ``imu.yaml`` (flat, or nested under ``imu0:`` as in camchain-imucam files).
3. ``datasheet``: a named preset below, values as printed in the manufacturer's datasheet.
4. ``values``: explicit numbers (command line or params.yaml).
5. ``static-segments``: the flight's own motionless parts (ADEV over what they allow: N resolves in a
   minute, B and K do not and come from :data:`CONSERVATIVE_DEFAULT`, capped by the upper bound the
   data put on them).

All values are continuous-time, SI: N [rad/s/sqrt(Hz)], K [rad/s^2/sqrt(Hz)], B [rad/s]; accelerometer
N [m/s^2/sqrt(Hz)], K [m/s^3/sqrt(Hz)]. Continuous-time densities do not depend on the sampling rate;
the per-sample standard deviations a filter uses do (sigma_d = N sqrt(rate), sigma_bd = K / sqrt(rate)),
and are recomputed at the flight's rate, which is what "converting a file made for another rate" means
(Kalibr wiki, "IMU Noise Model"). Pure: dicts in, dataclasses out; reading files is the caller's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.errors import ConfigError
from pipeline.estimation.datasheets import DATASHEETS
from pipeline.estimation.eskf import GyroNoise

_DEG = math.pi / 180.0
_G = 9.80665

# Plausible ranges of continuous-time densities of MEMS to navigation-grade IMUs, SI. Outside them the
# file almost surely holds another unit (deg instead of rad, mg instead of m/s^2) or a discrete value.
GYRO_N_RANGE = (1e-6, 2e-2)  # rad/s/sqrt(Hz): 0.2 deg/h/sqrt(Hz) .. 1.1 deg/s/sqrt(Hz)
ACCEL_N_RANGE = (1e-6, 0.2)  # m/s^2/sqrt(Hz): 0.1 ug .. 20 mg per sqrt(Hz)


@dataclass(frozen=True)
class NoiseModel:
    """What the filter needs, and where every number came from."""

    gyro: GyroNoise
    accel_white: float | None  # N [m/s^2/sqrt(Hz)]
    accel_random_walk: float | None  # K [m/s^3/sqrt(Hz)]
    source: str  # calibration | kalibr | datasheet | values | static-segments
    description: str
    rate_hz: float | None = None  # the rate the model was made for, where known
    notes: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()  # values that were not measured for this IMU (defaults, guesses)

    def discrete(self, rate_hz: float) -> dict:
        """Per-sample standard deviations at ``rate_hz`` (what a discrete filter would use)."""
        out = {"gyro_sigma_rad_s": self.gyro.white * math.sqrt(rate_hz),
               "gyro_bias_sigma_rad_s": self.gyro.rate_random_walk / math.sqrt(rate_hz)}
        if self.accel_white is not None:
            out["accel_sigma_m_s2"] = self.accel_white * math.sqrt(rate_hz)
        if self.accel_random_walk is not None:
            out["accel_bias_sigma_m_s2"] = self.accel_random_walk / math.sqrt(rate_hz)
        return out

    def summary(self, flight_rate_hz: float | None = None) -> dict:
        doc = {"source": self.source, "description": self.description, "rate_hz": self.rate_hz,
               "gyro": {"white": self.gyro.white, "rate_random_walk": self.gyro.rate_random_walk,
                        "bias_instability": self.gyro.bias_instability,
                        "correlation_time_s": self.gyro.correlation_time_s},
               "accel": {"white": self.accel_white, "rate_random_walk": self.accel_random_walk},
               "units": {"white": "rad/s/sqrt(Hz) | m/s^2/sqrt(Hz)", "rate_random_walk": "rad/s^2/sqrt(Hz) | m/s^3/sqrt(Hz)",
                         "bias_instability": "rad/s", "correlation_time_s": "s"},
               "notes": list(self.notes), "flags": list(self.flags)}
        if flight_rate_hz:
            doc["per_sample_at_flight_rate"] = {"rate_hz": flight_rate_hz, **self.discrete(flight_rate_hz)}
        return doc


#: What a term no measurement and no datasheet gives is set to: on the pessimistic side of consumer
#: MEMS (bias instability 20 deg/h, rate random walk 1e-5 rad/s^2/sqrt(Hz) ~ 2 deg/h/sqrt(s)), so the
#: filter lets the bias move rather than lock onto a wrong one. The simulator's consumer preset has
#: 10 deg/h and 3e-6.
CONSERVATIVE_DEFAULT = {"gyro_bias_instability": 20.0 * _DEG / 3600.0, "gyro_rate_random_walk": 1e-5,
                        "correlation_time_s": 100.0, "accel_white": 2e-3, "accel_rate_random_walk": 1e-4}


def _check_range(value: float, rng: tuple[float, float], what: str, where: str) -> None:
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{where}: {what} = {value!r} is not a positive number")
    if not rng[0] <= value <= rng[1]:
        hint = "deg instead of rad?" if value > rng[1] else "a discrete value, or the wrong unit?"
        raise ConfigError(f"{where}: {what} = {value:g} is outside the plausible range {rng[0]:g}..{rng[1]:g} "
                          f"(SI, continuous-time; {hint})")


def _rate_note(file_rate: float | None, flight_rate_hz: float | None, model: NoiseModel) -> tuple[str, ...]:
    if not file_rate or not flight_rate_hz or abs(file_rate / flight_rate_hz - 1.0) <= 0.05:
        return ()
    a, b = model.discrete(file_rate), model.discrete(flight_rate_hz)
    return (f"made for {file_rate:g} Hz, flight at {flight_rate_hz:.4g} Hz: the continuous-time densities are kept; "
            f"per-sample gyro sigma {a['gyro_sigma_rad_s']:.3g} -> {b['gyro_sigma_rad_s']:.3g} rad/s, bias step "
            f"sigma {a['gyro_bias_sigma_rad_s']:.3g} -> {b['gyro_bias_sigma_rad_s']:.3g} rad/s",)


def from_flightfuse(doc: dict, where: str, flight_rate_hz: float | None = None) -> NoiseModel:
    """flightfuse's own imu_noise.yaml (``gyro.filter`` holds the filter's values)."""
    try:
        g, a = doc["gyro"]["filter"], doc.get("accel", {}).get("filter", {})
        gyro = GyroNoise(float(g["white"]), float(g["rate_random_walk"]), float(g["bias_instability"]),
                         float(g["correlation_time_s"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: flightfuse imu_noise.yaml without a valid gyro.filter ({exc})") from None
    _check_range(gyro.white, GYRO_N_RANGE, "gyro.filter.white", where)
    flags = tuple(f"gyro {k} unresolved by the calibration log: its 95 % upper bound is used"
                  for k in ("bias_instability", "rate_random_walk") if g.get(f"{k}_resolved") is False)
    m = NoiseModel(gyro, a.get("white"), a.get("rate_random_walk"), "calibration", f"flightfuse imu_noise.yaml ({where})",
                   rate_hz=doc.get("rate_hz"), flags=flags)
    return replace(m, notes=_rate_note(doc.get("rate_hz"), flight_rate_hz, m))


def from_kalibr(doc: dict, where: str, flight_rate_hz: float | None = None) -> NoiseModel:
    """Kalibr's imu.yaml: ``gyroscope_noise_density`` [rad/s/sqrt(Hz)], ``gyroscope_random_walk``
    [rad/s^2/sqrt(Hz)], ``accelerometer_noise_density`` [m/s^2/sqrt(Hz)], ``accelerometer_random_walk``
    [m/s^3/sqrt(Hz)], ``update_rate`` [Hz]; flat, or under ``imu0:`` (camchain-imucam files).

    Kalibr has no bias-instability term: its random walk stands for all bias motion, so B = 0 here."""
    cal = doc.get("imu0", doc)
    keys = ("gyroscope_noise_density", "gyroscope_random_walk")
    missing = [k for k in keys if k not in cal]
    if missing:
        raise ConfigError(f"{where}: Kalibr imu.yaml without {', '.join(missing)}")
    try:
        n, k = float(cal["gyroscope_noise_density"]), float(cal["gyroscope_random_walk"])
        an = float(cal["accelerometer_noise_density"]) if "accelerometer_noise_density" in cal else None
        ak = float(cal["accelerometer_random_walk"]) if "accelerometer_random_walk" in cal else None
        rate = float(cal["update_rate"]) if "update_rate" in cal else None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: Kalibr imu.yaml with a non-numeric value ({exc})") from None
    _check_range(n, GYRO_N_RANGE, "gyroscope_noise_density", where)
    if an is not None:
        _check_range(an, ACCEL_N_RANGE, "accelerometer_noise_density", where)
    if k < 0 or not np.isfinite(k):
        raise ConfigError(f"{where}: gyroscope_random_walk = {k!r} is not a non-negative number")
    notes: tuple[str, ...] = ()
    if rate is None:
        notes = ("no update_rate in the file: taken to match the flight",)
    m = NoiseModel(GyroNoise(n, k, 0.0, CONSERVATIVE_DEFAULT["correlation_time_s"]), an, ak, "kalibr",
                   f"Kalibr imu.yaml ({where})", rate_hz=rate)
    return replace(m, notes=notes + _rate_note(rate, flight_rate_hz, m))


def from_datasheet(name: str, flight_rate_hz: float | None = None) -> NoiseModel:
    """A named preset from :data:`DATASHEETS`; terms the datasheet lacks from the conservative default."""
    key = name.lower().replace("-", "").replace("_", "")
    if key not in DATASHEETS:
        raise ConfigError(f"unknown datasheet preset {name!r}; known: {', '.join(sorted(DATASHEETS))}")
    d = DATASHEETS[key]
    flags = []
    if d.gyro_bias_instability_deg_h is not None:
        b = d.gyro_bias_instability_deg_h * _DEG / 3600.0
    else:
        b = CONSERVATIVE_DEFAULT["gyro_bias_instability"]
        flags.append(f"gyro bias instability not on the {d.name} datasheet: conservative default {b:.3g} rad/s")
    k = CONSERVATIVE_DEFAULT["gyro_rate_random_walk"]
    flags.append(f"gyro rate random walk not on the {d.name} datasheet: conservative default {k:.3g} rad/s^2/sqrt(Hz)")
    aw = d.accel_white()
    return NoiseModel(GyroNoise(d.gyro_white(), k, b, CONSERVATIVE_DEFAULT["correlation_time_s"]), aw,
                      CONSERVATIVE_DEFAULT["accel_rate_random_walk"], "datasheet", f"datasheet {d.name}: {d.reference}",
                      flags=tuple(flags))


def from_values(gyro_noise_density: float, gyro_random_walk: float | None = None,
                gyro_bias_instability: float | None = None, correlation_time_s: float | None = None,
                accel_noise_density: float | None = None, accel_random_walk: float | None = None) -> NoiseModel:
    """Explicit SI values; what is left out comes from the conservative default (flagged)."""
    _check_range(gyro_noise_density, GYRO_N_RANGE, "gyro noise density", "explicit values")
    flags = []
    if gyro_random_walk is None:
        gyro_random_walk = CONSERVATIVE_DEFAULT["gyro_rate_random_walk"]
        flags.append(f"gyro rate random walk not given: conservative default {gyro_random_walk:.3g}")
    if gyro_bias_instability is None:
        gyro_bias_instability = CONSERVATIVE_DEFAULT["gyro_bias_instability"]
        flags.append(f"gyro bias instability not given: conservative default {gyro_bias_instability:.3g} rad/s")
    T = correlation_time_s or CONSERVATIVE_DEFAULT["correlation_time_s"]
    return NoiseModel(GyroNoise(gyro_noise_density, gyro_random_walk, gyro_bias_instability, T),
                      accel_noise_density, accel_random_walk, "values", "explicit values", flags=tuple(flags))


def from_static_segments(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                         min_static_s: float = 5.0) -> NoiseModel:
    """ADEV over the flight's own motionless parts: the terms the data resolve are used, the others
    come from the conservative default, capped by the 95 % upper bound the data put on them."""
    from pipeline.calib.calibrate import CalibrationError, calibrate
    from pipeline.calib.outputs import filter_values

    try:
        res = calibrate(t_ns, gyro, accel, taus_count=40, min_segment_s=min_static_s, min_static_s=min_static_s)
    except CalibrationError as exc:
        raise ConfigError(f"no noise model given and the flight's own static segments do not allow one ({exc}); "
                          "pass --noise FILE or --noise-from-datasheet NAME") from None
    g, a = filter_values(res, "gyro"), filter_values(res, "accel")
    flags, notes = [], [f"{res.static_s:.0f} s motionless in {len(res.segments)} segment(s) of the flight"]
    values = {}
    for key, default_key in (("white", None), ("bias_instability", "gyro_bias_instability"),
                             ("rate_random_walk", "gyro_rate_random_walk")):
        if g[f"{key}_resolved"]:
            values[key] = g[key]
        elif default_key is None:
            values[key] = g[key]
            flags.append(f"gyro white noise unresolved in {res.static_s:.0f} s: its 95 % upper bound is used")
        else:
            values[key] = min(CONSERVATIVE_DEFAULT[default_key], g[key])
            flags.append(f"gyro {key} not resolvable from {res.static_s:.0f} s motionless: "
                         f"{values[key]:.3g} (conservative default, capped by the data's 95 % upper bound {g[key]:.3g})")
    _check_range(values["white"], GYRO_N_RANGE, "gyro white noise", "the flight's static segments")
    T = g["correlation_time_s"] if g["bias_instability_resolved"] else CONSERVATIVE_DEFAULT["correlation_time_s"]
    a_k = a["rate_random_walk"] if a["rate_random_walk_resolved"] else min(CONSERVATIVE_DEFAULT["accel_rate_random_walk"],
                                                                            a["rate_random_walk"])
    return NoiseModel(GyroNoise(values["white"], values["rate_random_walk"], values["bias_instability"], T),
                      a["white"], a_k, "static-segments", "the flight's own static segments (Allan deviation)",
                      rate_hz=res.rate_hz, notes=tuple(notes), flags=tuple(flags))


def from_document(doc: object, where: str, flight_rate_hz: float | None = None) -> NoiseModel:
    """A loaded YAML document: flightfuse's imu_noise.yaml or a Kalibr imu.yaml."""
    if isinstance(doc, dict) and isinstance(doc.get("gyro"), dict) and "filter" in doc["gyro"]:
        return from_flightfuse(doc, where, flight_rate_hz)
    cal = doc.get("imu0", doc) if isinstance(doc, dict) else None
    if isinstance(cal, dict) and "gyroscope_noise_density" in cal:
        return from_kalibr(doc, where, flight_rate_hz)
    raise ConfigError(f"{where}: neither a flightfuse imu_noise.yaml nor a Kalibr imu.yaml")


@dataclass
class NoiseRequest:
    """What the user asked for; ``resolve`` turns it into a model (first given source wins)."""

    document: tuple[object, str] | None = None  # (loaded YAML, file name)
    datasheet: str | None = None
    values: dict = field(default_factory=dict)  # keyword arguments of from_values


def resolve(request: NoiseRequest, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> NoiseModel:
    rate = 1e9 / float(np.median(np.diff(t_ns)))
    if request.document is not None:
        return from_document(request.document[0], request.document[1], rate)
    if request.datasheet:
        return from_datasheet(request.datasheet, rate)
    if request.values:
        return from_values(**request.values)
    return from_static_segments(t_ns, gyro, accel)
