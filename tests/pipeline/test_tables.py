"""pipeline.tables.column_values and arrow_table: the same arrays as pyarrow's to_numpy and pa.table,
without importing pandas."""

import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.tables import arrow_array, arrow_table, column_values


def test_column_values_equal_to_numpy_over_chunks_slices_and_types(tmp_path):
    rng = np.random.default_rng(3)
    cols = {"t_ns": rng.integers(0, 2**62, 1000), "f64": rng.normal(size=1000), "f32": rng.normal(size=1000).astype(np.float32),
            "u8": rng.integers(0, 255, 1000).astype(np.uint8), "i32": rng.integers(-5, 5, 1000).astype(np.int32),
            "ok": rng.random(1000) > 0.3}
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table(cols), path)
    whole = pq.ParquetFile(path).read()
    table = pa.concat_tables([whole.slice(k, 137) for k in range(0, 1000, 137)])  # several chunks
    assert table.column("f64").num_chunks > 1
    sliced = table.slice(55, 700)  # chunk offsets that are not byte-aligned for the booleans
    for t in (whole, table, sliced):
        for name in cols:
            got = column_values(t, name)
            want = t.column(name).to_numpy()
            assert got.dtype == want.dtype, name
            np.testing.assert_array_equal(got, want, err_msg=name)


def test_column_values_with_nulls_falls_back_to_pyarrow():
    t = pa.table({"x": pa.array([1.0, None, 3.0])})
    got = column_values(t, "x")
    assert got[0] == 1.0 and np.isnan(got[1]) and got[2] == 3.0


def test_column_values_does_not_import_pandas(tmp_path):
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"t_ns": np.arange(10), "ok": np.arange(10) > 4}), path)
    code = ("import sys; import pyarrow.parquet as pq; from pipeline.tables import arrow_array, arrow_table, column_values; "
            f"t = pq.ParquetFile({str(path)!r}).read(); column_values(t, 't_ns'); column_values(t, 'ok'); "
            "sys.exit(1 if 'pandas' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_arrow_table_equals_pa_table_for_every_column_kind():
    rng = np.random.default_rng(5)
    m = rng.normal(size=(101, 3))
    cols = {"t_ns": rng.integers(0, 2**62, 101), "f64": m[:, 1], "f32": rng.normal(size=101).astype(np.float32),
            "nan": np.where(rng.random(101) > 0.5, np.nan, 1.0), "i32": rng.integers(-5, 5, 101).astype(np.int32),
            "u8": rng.integers(0, 255, 101).astype(np.uint8), "ok": rng.random(101) > 0.3,
            "ok_strided": (m[:, 2] > 0)[::1], "reason": [["", "too few tracks (3)", "résidu élevé"][k % 3] for k in range(101)],
            "method": np.array(["homography", "none", "essential"] * 33 + ["none", "none"])}
    got, want = arrow_table(cols), pa.table(cols)
    assert got.schema.equals(want.schema)
    for name in cols:
        a, b = got.column(name), want.column(name)
        assert a.null_count == b.null_count == 0, name
        assert a.to_pylist() == b.to_pylist() or name == "nan", name
    np.testing.assert_array_equal(got.column("nan").to_numpy(), cols["nan"])
    # A strided view (a column of a 2-D array) and an empty column.
    assert arrow_array(m[:, 0]).to_pylist() == m[:, 0].tolist()
    assert arrow_array(np.zeros(0, bool)).to_pylist() == [] and arrow_array([]).type == pa.string()
    # What it cannot build from buffers goes to pyarrow.
    assert arrow_array(["a", None]).to_pylist() == ["a", None]


def test_writing_a_table_does_not_import_pandas(tmp_path):
    code = ("import sys; import numpy as np; from pipeline.tables import arrow_table, write_table; "
            "t = arrow_table({'t_ns': np.arange(10), 'ok': np.arange(10) > 4, 'reason': ['x'] * 10}); "
            f"write_table(t, {str(tmp_path / 't.parquet')!r}, {{'t_ns': 'ns'}}, metadata={{'a': 1}}); "
            "sys.exit(1 if 'pandas' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
