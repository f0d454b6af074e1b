"""Noise models from a Kalibr file, a datasheet, explicit values and the flight's own still parts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.estimation.noise import (CONSERVATIVE_DEFAULT, DATASHEETS, NoiseRequest, from_datasheet, from_document,
                                       from_static_segments, from_values, resolve)

KALIBR = {"accelerometer_noise_density": 2.0e-3, "accelerometer_random_walk": 3.0e-3,
          "gyroscope_noise_density": 1.6968e-4, "gyroscope_random_walk": 1.9393e-5,
          "rostopic": "/imu0", "update_rate": 200.0}  # the EuRoC (ADIS16448) values Kalibr ships


def still_imu(seconds: float, rate: float = 200.0, N: float = 2e-4, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = (np.arange(n) * (1e9 / rate)).astype(np.int64)
    gyro = rng.normal(0.0, N * math.sqrt(rate), (n, 3)) + [1e-3, -2e-3, 5e-4]
    accel = rng.normal(0.0, 2e-3 * math.sqrt(rate), (n, 3)) + [0.0, 0.0, 9.80665]
    return t, gyro, accel


def test_kalibr_flat_and_imu0_forms_give_the_same_model():
    flat = from_document(KALIBR, "imu.yaml", 200.0)
    nested = from_document({"imu0": KALIBR}, "camchain-imucam.yaml", 200.0)
    assert flat.source == nested.source == "kalibr"
    assert flat.gyro == nested.gyro
    assert flat.gyro.white == pytest.approx(1.6968e-4) and flat.gyro.rate_random_walk == pytest.approx(1.9393e-5)
    assert flat.gyro.bias_instability == 0.0  # Kalibr has no B: its random walk covers the bias motion
    assert flat.notes == ()  # same rate: nothing converted


def test_a_kalibr_file_for_another_rate_keeps_densities_and_reports_the_per_sample_conversion():
    m = from_document(dict(KALIBR, update_rate=400.0), "imu.yaml", 200.0)
    assert m.gyro.white == pytest.approx(1.6968e-4)  # continuous-time: rate-independent
    (note,) = m.notes
    assert "400 Hz" in note and "200 Hz" in note
    # sigma_d = N sqrt(rate): 1.6968e-4 * sqrt(400) = 3.39e-3 -> * sqrt(200) = 2.40e-3
    assert "0.00339 -> 0.0024" in note
    d = m.discrete(200.0)
    assert d["gyro_sigma_rad_s"] == pytest.approx(1.6968e-4 * math.sqrt(200.0))
    assert d["gyro_bias_sigma_rad_s"] == pytest.approx(1.9393e-5 / math.sqrt(200.0))


@pytest.mark.parametrize("key,value,hint", [("gyroscope_noise_density", 0.5, "deg instead of rad"),
                                            ("gyroscope_noise_density", 1e-9, "discrete value"),
                                            ("accelerometer_noise_density", 5.0, "deg instead of rad")])
def test_implausible_units_are_refused_with_a_hint(key, value, hint):
    with pytest.raises(ConfigError, match=hint):
        from_document(dict(KALIBR, **{key: value}), "imu.yaml", 200.0)


def test_documents_that_are_neither_format_are_refused():
    with pytest.raises(ConfigError, match="neither"):
        from_document({"something": 1}, "x.yaml")
    with pytest.raises(ConfigError, match="gyroscope_random_walk"):
        from_document({"gyroscope_noise_density": 1e-4}, "x.yaml")


def test_datasheet_presets_convert_units_and_flag_what_the_sheet_lacks():
    m = from_datasheet("ADIS16448")
    # ARW 0.66 deg/sqrt(h) = 0.66 * pi/180 / 60 rad/s/sqrt(Hz); in-run bias 14.5 deg/h
    assert m.gyro.white == pytest.approx(0.66 * math.pi / 180 / 60)
    assert m.gyro.bias_instability == pytest.approx(14.5 * math.pi / 180 / 3600)
    assert m.accel_white == pytest.approx(0.11 / 60)
    assert any("rate random walk" in f for f in m.flags) and not any("instability" in f for f in m.flags)
    bmi = from_datasheet("bmi088")
    assert bmi.gyro.white == pytest.approx(0.014 * math.pi / 180)
    assert bmi.accel_white == pytest.approx(175e-6 * 9.80665)
    assert any("instability" in f for f in bmi.flags)
    for name in DATASHEETS:  # every preset is a plausible model
        assert from_datasheet(name).gyro.white > 0
    with pytest.raises(ConfigError, match="known: adis16448"):
        from_datasheet("nosuchimu")


def test_explicit_values_fill_gaps_from_the_conservative_default():
    m = from_values(2e-4)
    assert m.gyro.rate_random_walk == CONSERVATIVE_DEFAULT["gyro_rate_random_walk"]
    assert len(m.flags) == 2
    assert from_values(2e-4, 3e-6, 4.8e-5).flags == ()


def test_the_flights_own_still_minute_resolves_n_and_flags_b_and_k():
    t, gyro, accel = still_imu(60.0)
    m = from_static_segments(t, gyro, accel)
    assert m.source == "static-segments"
    assert m.gyro.white == pytest.approx(2e-4, rel=0.1)
    assert any("bias_instability" in f for f in m.flags) and any("rate_random_walk" in f for f in m.flags)
    assert m.gyro.bias_instability <= CONSERVATIVE_DEFAULT["gyro_bias_instability"]


def test_resolve_takes_the_first_given_source():
    t, gyro, accel = still_imu(30.0)
    assert resolve(NoiseRequest(document=(KALIBR, "k.yaml"), datasheet="bmi088"), t, gyro, accel).source == "kalibr"
    assert resolve(NoiseRequest(datasheet="bmi088", values={"gyro_noise_density": 1e-4}), t, gyro, accel).source == "datasheet"
    assert resolve(NoiseRequest(values={"gyro_noise_density": 1e-4}), t, gyro, accel).source == "values"
    assert resolve(NoiseRequest(), t, gyro, accel).source == "static-segments"


def test_no_still_part_and_no_model_is_a_clear_error():
    rng = np.random.default_rng(1)
    t = (np.arange(4000) * 5e6).astype(np.int64)
    gyro = rng.normal(0, 0.5, (4000, 3))  # always turning
    accel = rng.normal(0, 3.0, (4000, 3)) + [0, 0, 9.8]
    with pytest.raises(ConfigError, match="--noise FILE or --noise-from-datasheet"):
        from_static_segments(t, gyro, accel)


def test_fuse_names_every_fallback_in_metrics(tmp_path):
    """No flow, no truth, no noise file: the run still completes and metrics.json says what it did."""
    import pyarrow as pa

    from pipeline.tables import write_table
    from stages.fuse import run_fuse

    t, gyro, accel = still_imu(40.0)
    write_table(pa.table({"t_ns": t, **{f"gyro_{a}": gyro[:, i] for i, a in enumerate("xyz")},
                          **{f"accel_{a}": accel[:, i] for i, a in enumerate("xyz")}}), tmp_path / "imu.parquet")
    (tmp_path / "k.yaml").write_text("gyroscope_noise_density: 2.0e-4\ngyroscope_random_walk: 3.0e-6\nupdate_rate: 400.0\n")
    r = run_fuse(tmp_path, tmp_path / "k.yaml")
    whats = {f["what"] for f in r["fallbacks"]}
    assert whats == {"no optical flow", "no ground truth", "noise model for another rate"}
    r = run_fuse(tmp_path)
    assert "no noise model given" in {f["what"] for f in r["fallbacks"]}
