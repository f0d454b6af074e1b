"""Calibration results as tables and documents: allan.parquet rows, imu_noise.yaml, Kalibr imu.yaml.

Pure functions returning tables and dictionaries; the stage and the CLI write them.
"""

from __future__ import annotations

import math

import pyarrow as pa

from pipeline.calib.calibrate import AXES, SENSORS, CalibrationResult
from pipeline.calib.noise_fit import SYMBOLS, TERMS
from pipeline.sim.imu_model import UNITS

ALLAN_UNITS = {"tau_s": "s", "adev": "sensor unit (rad/s or m/s^2)", "adev_lo": "sensor unit", "adev_hi": "sensor unit"}


def allan_table(res: CalibrationResult) -> pa.Table:
    cols: dict[str, list] = {k: [] for k in ("sensor", "axis", "tau_s", "adev", "adev_lo", "adev_hi", "n", "edf")}
    for sensor in SENSORS:
        a = res.allan[sensor]
        for c, axis in enumerate(AXES):
            cols["sensor"] += [sensor] * a.tau.size
            cols["axis"] += [axis] * a.tau.size
            cols["tau_s"] += a.tau.tolist()
            cols["adev"] += a.adev[:, c].tolist()
            cols["adev_lo"] += a.adev_lo[:, c].tolist()
            cols["adev_hi"] += a.adev_hi[:, c].tolist()
            cols["n"] += a.n.tolist()
            cols["edf"] += a.edf[:, c].tolist()
    return pa.table({"sensor": pa.array(cols["sensor"]), "axis": pa.array(cols["axis"]),
                     "tau_s": pa.array(cols["tau_s"], pa.float64()), "adev": pa.array(cols["adev"], pa.float64()),
                     "adev_lo": pa.array(cols["adev_lo"], pa.float64()), "adev_hi": pa.array(cols["adev_hi"], pa.float64()),
                     "n": pa.array(cols["n"], pa.int64()), "edf": pa.array(cols["edf"], pa.float64())})


def _num(x: float) -> float | None:
    return None if (x is None or not math.isfinite(x)) else float(x)


def filter_values(res: CalibrationResult, sensor: str) -> dict:
    """One value per term for the filter: the largest over the axes (conservative), the upper bound
    where a term is unresolved on any axis, and the Gauss-Markov correlation time at the minimum."""
    out = {}
    fits = res.fits[sensor]
    for name in ("white", "bias_instability", "rate_random_walk"):
        vals = [f.terms[name] for f in fits]
        resolved = all(v.resolved for v in vals)
        out[name] = float(max(v.value if v.resolved else v.upper_bound for v in vals))
        out[f"{name}_resolved"] = resolved
    out["correlation_time_s"] = float(max(f.classical["correlation_time_s"] for f in fits))
    return out


def imu_noise_doc(res: CalibrationResult, source: dict) -> dict:
    doc: dict = {"flightfuse_imu_noise_version": 1, "source": source, "rate_hz": float(res.rate_hz),
                 "static_seconds": float(res.static_s), "segments": len(res.segments), "notes": res.notes,
                 "model": "IEEE Std 952: AVAR = 3Q^2/tau^2 + N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3 + R^2 tau^2/2",
                 "intervals": "95 %; an unresolved term has value null and its 95 % upper bound"}
    for sensor in SENSORS:
        units = UNITS[sensor]
        axes = {}
        for axis, fit in zip(AXES, res.fits[sensor]):
            entry = {}
            for name, sym in zip(TERMS, SYMBOLS):
                t = fit.terms[name]
                entry[name] = {"symbol": sym, "value": _num(t.value), "ci95": [_num(t.lo), _num(t.hi)],
                               "resolved": t.resolved, "upper_bound": _num(t.upper_bound), "fit": _num(t.fit),
                               "unit": units[name]}
            entry["classical"] = {k: _num(v) for k, v in fit.classical.items()}
            entry["fit_tau_range_s"] = list(fit.tau_range)
            axes[axis] = entry
        doc[sensor] = {"axes": axes, "filter": filter_values(res, sensor),
                       "units": {k: units[k] for k in ("white", "bias_instability", "rate_random_walk")}}
    return doc


def kalibr_doc(res: CalibrationResult, rostopic: str) -> dict:
    """Kalibr's imu.yaml. Axis combination: the largest axis value (Kalibr takes one number per sensor;
    the largest keeps the filter conservative on every axis). Random walk is K; where K is unresolved,
    its 95 % upper bound."""
    g = filter_values(res, "gyro")
    a = filter_values(res, "accel")
    return {
        "accelerometer_noise_density": a["white"],
        "accelerometer_random_walk": a["rate_random_walk"],
        "gyroscope_noise_density": g["white"],
        "gyroscope_random_walk": g["rate_random_walk"],
        "rostopic": rostopic,
        "update_rate": float(round(res.rate_hz, 6)),
    }
