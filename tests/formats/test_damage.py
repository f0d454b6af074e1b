"""Damage anywhere in a log costs only the damaged chunk: logs written by the reference writers
(mcap's, rosbags'), damaged the way disks and interrupted copies damage them (zeroed blocks, flipped
bytes, stray fragments inserted, cuts), read back through `flightfuse ingest`.

What can be told apart and what cannot: an MCAP chunk carries a CRC of its records and a bz2 block a
CRC of its own, so a flipped byte there is found and the chunk dropped; an uncompressed or lz4 ROS 1
chunk has no checksum, so a flipped byte inside a message's payload is read as it is (no reader can
know) and the value checks below leave flips out for those. A ROS 2 sqlite3 bag is read as far as
the sqlite3 library can; a page it cannot read is refused with one line, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.formats.builders import START, write_imu_log

N = 100_000  # 500 s at 200 Hz: 30-40 chunks per log (one lost chunk is under 3.5 %)
FORMATS = {"mcap-zstd": ("mcap", "zstd", ".mcap"), "mcap-lz4": ("mcap", "lz4", ".mcap"),
           "ros1-none": ("ros1", "none", ".bag"), "ros1-bz2": ("ros1", "bz2", ".bag"),
           "ros1-lz4": ("ros1", "lz4", ".bag")}
CHECKSUMMED = {"mcap-zstd", "mcap-lz4", "ros1-bz2"}


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).with_name("flightfuse")), *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    root = tmp_path_factory.mktemp("intact")
    out = {}
    for name, (fmt, comp, ext) in FORMATS.items():
        log = root / f"{name}{ext}"
        write_imu_log(log, fmt, START + np.arange(N, dtype=np.int64) * 5_000_000, compression=comp)
        r = cli("ingest", str(log), "-o", str(root / name), "-q")
        assert r.returncode == 0, r.stderr
        imu = pq.read_table(root / name / "imu.parquet").to_pandas().set_index("t_ns")
        out[name] = (log.read_bytes(), imu)
    return out


def damage(data: bytes, kind: str, where: float, size: int) -> bytes:
    b = bytearray(data)
    at = int(where * len(b))
    if kind == "zero":
        b[at:at + size] = bytes(min(size, len(b) - at))
    elif kind == "flip":
        b[at] ^= 0xFF
    elif kind == "insert":
        b[at:at] = bytes((i * 37) & 0xFF for i in range(size))
    elif kind == "cut":
        del b[at:]
    return bytes(b)


def check(intact, tmp_path, name: str, kind: str, where: float, size: int) -> float:
    """Ingest a damaged copy; returns the share of the IMU messages recovered. Asserts: one line and
    a non-zero exit, or a complete output; values equal the intact log's at the same stamps."""
    data, ref = intact[name]
    ext = FORMATS[name][2]
    log = tmp_path / f"{name}_{kind}_{where:.3f}_{size}{ext}"
    log.write_bytes(damage(data, kind, where, size))
    out = tmp_path / f"out_{log.stem}"
    t0 = time.perf_counter()
    r = cli("ingest", str(log), "-o", str(out), "-q")
    assert time.perf_counter() - t0 < 60.0
    if r.returncode != 0:
        assert r.stderr.startswith("error:") and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not out.exists() or not any(out.iterdir())  # never a half-written output
        return 0.0
    assert {"imu.parquet", "meta.json"} <= {p.name for p in out.iterdir()}
    got = pq.read_table(out / "imu.parquet").to_pandas().set_index("t_ns")
    assert got.index.isin(ref.index).all()  # nothing invented
    if kind != "flip" or name in CHECKSUMMED:
        np.testing.assert_array_equal(got.to_numpy(), ref.loc[got.index].to_numpy())
    return len(got) / len(ref)


@pytest.mark.parametrize("name", sorted(FORMATS))
def test_each_single_damage_costs_only_the_chunks_it_touches(intact, tmp_path, name):
    """The issue's cases: 4 KB zeroed at 80 %, a byte flipped at 70 %, 100 bytes inserted at 30 %,
    4 KB zeroed at the start (where the definitions are): >= 95 % recovered each; a cut at 60 %
    keeps everything before it."""
    for kind, where, size in (("zero", 0.8, 4096), ("flip", 0.7, 1), ("insert", 0.3, 100), ("zero", 0.0, 4096)):
        if where == 0.0:
            where = 16 / len(intact[name][0])  # just past the magic / version line
        share = check(intact, tmp_path, name, kind, where, size)
        assert share >= 0.95, (name, kind, where, share)
    share = check(intact, tmp_path, name, "cut", 0.6, 0)
    assert 0.55 <= share <= 0.61, share


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(FORMATS)), kind=st.sampled_from(["zero", "flip", "insert", "cut"]),
       where=st.floats(0.0, 0.999), size=st.integers(1024, 65536))
def test_random_damage_never_tracebacks_and_invents_nothing(intact, tmp_path, name, kind, where, size):
    check(intact, tmp_path, name, kind, where, size)


def test_a_damaged_ros2_sqlite_bag_is_read_as_far_as_sqlite_can(tmp_path):
    log = tmp_path / "bag"
    write_imu_log(log, "ros2-sqlite3", START + np.arange(5000, dtype=np.int64) * 5_000_000)
    db = next(log.glob("*.db3"))
    data = db.read_bytes()
    for i, (kind, where, size) in enumerate((("zero", 0.5, 4096), ("cut", 0.7, 0), ("insert", 0.4, 100))):
        db.write_bytes(damage(data, kind, where, size))
        r = cli("ingest", str(log), "-o", str(tmp_path / f"o{i}"), "-q")
        if r.returncode != 0:
            assert r.stderr.startswith("error:") and "Traceback" not in r.stderr and \
                len(r.stderr.strip().splitlines()) == 1, r.stderr
        else:
            assert (tmp_path / f"o{i}" / "imu.parquet").exists()
