"""The streamed IMU path equals the in-memory one: the series cleaner block by block, and the
calibration column by column from imu.parquet."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from pipeline.calib.allan import allan_deviation
from pipeline.calib.calibrate import calibrate, calibrate_columns, uniform_pieces
from pipeline.formats.timeline import StreamingCleaner, clean_series
from pipeline.sim.imu_model import ImuErrorStream, preset
from stages.allan import ParquetColumns


def _streamed(stamps, logs, values, clock, block):
    cleaner = StreamingCleaner(clock)
    parts = [(stamps[i:i + block], logs[i:i + block], values[i:i + block]) for i in range(0, stamps.size, block)]
    for s, lg, _ in parts:
        cleaner.scan(s, lg)
    out = list(cleaner.clean(iter(parts)))
    t = np.concatenate([o[0] for o in out]) if out else np.zeros(0, np.int64)
    v = np.concatenate([o[1] for o in out]) if out else np.zeros((0, values.shape[1]))
    return t, v, cleaner.stats()


@settings(max_examples=40, deadline=None, derandomize=True)
@given(n=st.integers(2, 3000), block=st.integers(1, 700), late=st.floats(0.0, 0.2), dup=st.floats(0.0, 0.1),
       zero=st.floats(0.0, 0.05), shift=st.integers(0, 400), header=st.booleans())
def test_the_streaming_cleaner_equals_clean_series(n, block, late, dup, zero, shift, header):
    rng = np.random.default_rng(n * 7919 + block)
    t = np.arange(n, dtype=np.int64) * 2_500_000 + 10**18
    stamps = t.copy()
    # Late messages (recorded some samples after their time), duplicates and zero stamps.
    k = rng.random(n) < late
    order = np.argsort(np.arange(n) + np.where(k, rng.integers(1, shift + 2, n), 0), kind="stable")
    stamps = stamps[order]
    d = rng.random(n) < dup
    stamps[1:][d[1:]] = stamps[:-1][d[1:]]
    stamps[rng.random(n) < zero] = 0
    logs = stamps + 300_000
    values = rng.standard_normal((n, 6))
    clock = ("header", -300_000, "") if header else ("log", 0, "")
    t_ref, v_ref, s_ref = clean_series(stamps, logs, values, clock)
    t_st, v_st, s_st = _streamed(stamps, logs, values, clock, block)
    np.testing.assert_array_equal(t_st, t_ref)
    np.testing.assert_array_equal(v_st, v_ref)
    for key in ("count", "out_of_order", "duplicates", "zero_stamps", "span_ns"):
        assert s_st[key] == s_ref[key], key
    if s_ref.get("gaps") is not None and block >= 200:  # the nominal interval is a median of block medians
        assert s_st["rate_hz"] == pytest.approx(s_ref["rate_hz"])
        assert s_st["gaps"] == s_ref["gaps"] and s_st["dropped"] == s_ref["dropped"]


def test_calibration_from_parquet_columns_equals_the_in_memory_one(tmp_path):
    rate, seconds = 200.0, 1800.0
    n = int(rate * seconds)
    stream = ImuErrorStream(preset("consumer"), rate, np.random.default_rng(3))
    t = np.arange(n) / rate
    f = np.zeros((n, 3))
    f[:, 2] = 9.80665
    on = np.zeros(n, bool)
    g = stream.apply("gyro", t, np.zeros((n, 3)), on)
    a = stream.apply("accel", t, f, on)
    t_ns = np.round(t * 1e9).astype(np.int64) + 10**18
    # Damage: a gap that splits, short gaps that are filled, NaN samples.
    keep = np.ones(n, bool)
    keep[100_000:100_010] = False  # 50 ms: longer than a fill, shorter than a segment break
    keep[200_000:200_003] = False
    keep[250_000] = False
    g[300_000] = np.nan
    t_ns, g, a = t_ns[keep], g[keep], a[keep]
    table = pa.table({"t_ns": t_ns, **{f"gyro_{c}": g[:, i] for i, c in enumerate("xyz")},
                      **{f"accel_{c}": a[:, i] for i, c in enumerate("xyz")}})
    pq.write_table(table, tmp_path / "imu.parquet", row_group_size=50_000)
    ref = calibrate(t_ns, g, a)
    got = calibrate_columns(ParquetColumns(tmp_path / "imu.parquet"))
    assert [(s.start, s.stop) for s in got.segments] == [(s.start, s.stop) for s in ref.segments]
    assert got.notes == ref.notes and any("filled" in x for x in got.notes) and any("split" in x for x in got.notes)
    # ... and both equal the all-columns-at-once computation: uniform_pieces and allan_deviation.
    both = np.concatenate([np.where(np.isfinite(g).all(1)[:, None], g, np.nan), a], axis=1)
    pieces = [p for seg in ref.segments for p in uniform_pieces(t_ns, both, seg, 5e6)[0]]
    for k, sensor in enumerate(("gyro", "accel")):
        old = allan_deviation([p[:, 3 * k: 3 * k + 3] for p in pieces], rate, m=ref.allan[sensor].m)
        np.testing.assert_allclose(ref.allan[sensor].adev, old.adev, rtol=1e-9)
        np.testing.assert_array_equal(got.allan[sensor].m, ref.allan[sensor].m)
        np.testing.assert_allclose(got.allan[sensor].adev, ref.allan[sensor].adev, rtol=1e-9)
        for fa, fb in zip(got.fits[sensor], ref.fits[sensor]):
            for term in ("white", "bias_instability"):
                assert fa.value(term) == pytest.approx(fb.value(term), rel=1e-9, nan_ok=True)
