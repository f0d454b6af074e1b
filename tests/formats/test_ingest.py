"""Ingest on simulated logs in every format, checked against the reference readers, plus edge cases."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from rosbags.highlevel import AnyReader

from pipeline.errors import LogFormatError
from pipeline.formats.ingest import ingest
from pipeline.sim.simulate import simulate
from tests.conftest import short_flight
from tests.formats import builders as b

FORMATS = {"mcap": "f.mcap", "ros1": "f.bag", "ros2-sqlite3": "f_sqlite", "ros2-mcap": "f_ros2mcap"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    root = tmp_path_factory.mktemp("ingest_logs")
    cfg = short_flight(60.0, fps=4.0, texture_px=512)
    return {fmt: (root / name, simulate(cfg, root / name, fmt)) for fmt, name in FORMATS.items()}


@pytest.fixture(scope="module")
def ingested(logs, tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    root = tmp_path_factory.mktemp("ingested")
    return {fmt: (root / fmt, ingest(path, root / fmt)) for fmt, (path, _) in logs.items()}


def reference_imu(path: Path) -> np.ndarray:
    """(stamp, gyro x, accel z) of every IMU message, decoded by rosbags (bags) or mcap_ros2 (MCAP)."""
    rows = []
    if path.suffix == ".mcap":
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with open(path, "rb") as f:
            for _, ch, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/imu/data"]):
                rows.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.angular_velocity.x,
                             msg.linear_acceleration.z))
    else:
        with AnyReader([path]) as r:
            conns = [c for c in r.connections if c.topic == "/imu/data"]
            for c, _, raw in r.messages(connections=conns):
                msg = r.deserialize(raw, c.msgtype)
                rows.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.angular_velocity.x,
                             msg.linear_acceleration.z))
    arr = np.array(rows, dtype=object)
    return arr[np.argsort(arr[:, 0].astype(np.int64), kind="stable")]


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_every_format_matches_the_reference_reader(logs, ingested, fmt):
    path, truth = logs[fmt]
    out, meta = ingested[fmt]
    imu = pd.read_parquet(out / "imu.parquet")
    ref = reference_imu(path)
    assert len(imu) == truth["message_counts"]["imu"] == len(ref)
    np.testing.assert_array_equal(imu["t_ns"].to_numpy(), ref[:, 0].astype(np.int64))
    np.testing.assert_array_equal(imu["gyro_x"].to_numpy(), ref[:, 1].astype(float))
    np.testing.assert_array_equal(imu["accel_z"].to_numpy(), ref[:, 2].astype(float))
    assert imu["t_ns"].dtype == np.int64 and imu["t_ns"].is_monotonic_increasing
    frames = pq.read_table(out / "frames.parquet", columns=["t_ns", "width", "height", "encoding"]).to_pandas()
    assert len(frames) == truth["message_counts"]["image"]
    assert set(frames["encoding"]) == {"jpeg"} and set(frames["width"]) == {640}
    assert len(pd.read_parquet(out / "truth.parquet")) == truth["message_counts"]["truth"]
    assert meta["read"]["truncated"] is False and meta["warnings"] == []


def test_units_are_in_field_metadata(ingested):
    out, _ = ingested["mcap"]
    schema = pq.read_schema(out / "imu.parquet")
    assert schema.field("gyro_x").metadata[b"unit"] == b"rad/s"
    assert schema.field("accel_z").metadata[b"unit"] == b"m/s^2"
    assert schema.field("t_ns").metadata[b"unit"] == b"ns"
    assert pq.read_schema(out / "truth.parquet").field("px").metadata[b"unit"] == b"m"


def test_camera_yaml_is_a_kalibr_camchain_with_the_true_extrinsics(logs, ingested):
    _, truth = logs["ros1"]
    out, meta = ingested["ros1"]
    cam = yaml.safe_load((out / "camera.yaml").read_text())["cam0"]
    for key in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution", "T_cam_imu",
                "timeshift_cam_imu", "rostopic"):
        assert key in cam
    assert cam["intrinsics"] == truth["camera"]["intrinsics"]
    assert cam["resolution"] == [640, 480]
    np.testing.assert_allclose(cam["T_cam_imu"], truth["camera"]["mount"]["T_cam_imu"], atol=1e-9)


def test_meta_json_describes_the_source(logs, ingested):
    out, meta = ingested["ros2-sqlite3"]
    doc = json.loads((out / "meta.json").read_text())
    assert doc["format"] == "ros2-sqlite3" and len(doc["source"]["sha256"]) == 64
    topics = {t["topic"]: t for t in doc["topics"]}
    assert topics["/imu/data"]["count"] == topics["/imu/data"]["declared"] == 12000
    assert doc["imu"]["clock"] == "header" and doc["imu"]["rate_hz"] == pytest.approx(200.0)
    assert doc["imu"]["gaps"] == 0 and doc["imu"]["duplicates"] == 0


# --- damaged logs --------------------------------------------------------------------------------
def _imu_prefix_check(out: Path, full: Path) -> int:
    got = pd.read_parquet(out / "imu.parquet")
    ref = pd.read_parquet(full / "imu.parquet")
    n = len(got)
    assert 0 < n < len(ref)
    pd.testing.assert_frame_equal(got, ref.iloc[:n].reset_index(drop=True))
    return n


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_truncated_log_keeps_every_complete_message(logs, ingested, fmt, tmp_path):
    path, _ = logs[fmt]
    cut = tmp_path / path.name
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.55)])
    warnings: list[str] = []
    meta = ingest(cut, tmp_path / "out", warn=warnings.append)
    n = _imu_prefix_check(tmp_path / "out", ingested[fmt][0])
    assert meta["read"]["truncated"] and any("truncated" in w for w in warnings)
    assert meta["read"]["recovered_from_partial_chunk"] > 0
    # Nearly half the flight survives, and no more than a chunk's worth was lost before the cut.
    assert n > 0.4 * 12000


def test_unindexed_ros1_bag_is_read_in_full(logs, ingested, tmp_path):
    path, truth = logs["ros1"]
    stripped = tmp_path / "unindexed.bag"
    b.strip_ros1_index(path, stripped)
    with pytest.raises(Exception):
        with AnyReader([stripped]) as r:  # what rosbags says about such a bag
            list(r.messages())
    meta = ingest(stripped, tmp_path / "out")
    assert meta["imu"]["count"] == truth["message_counts"]["imu"]
    assert meta["read"]["indexed"] is False


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_compressed_ros1_bags(tmp_path, compression):
    n = 30_000  # several chunks: bz2 can only be decoded a whole 900 kB block at a time
    st = b.START + np.arange(n) * 5_000_000
    vals = b.write_imu_log(tmp_path / "c.bag", "ros1", st, compression=compression)
    meta = ingest(tmp_path / "c.bag", tmp_path / "out")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert meta["imu"]["count"] == n
    np.testing.assert_array_equal(imu["gyro_y"], vals[:, 1])
    data = (tmp_path / "c.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) * 2 // 3])
    meta = ingest(tmp_path / "cut.bag", tmp_path / "out2")
    assert meta["read"]["truncated"] and 0.4 * n < meta["imu"]["count"] < n
    np.testing.assert_array_equal(pd.read_parquet(tmp_path / "out2" / "imu.parquet")["gyro_y"],
                                  vals[: meta["imu"]["count"], 1])


def test_corrupt_chunk_is_skipped_not_fatal(tmp_path):
    st = b.START + np.arange(60_000) * 5_000_000
    b.write_imu_log(tmp_path / "c.mcap", "mcap", st)
    data = bytearray((tmp_path / "c.mcap").read_bytes())
    mid = len(data) // 2
    data[mid: mid + 64] = bytes(64)  # zero out bytes inside a compressed chunk
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    warnings: list[str] = []
    meta = ingest(tmp_path / "bad.mcap", tmp_path / "out", warn=warnings.append)
    assert meta["read"]["corrupt_chunks"] == 1
    assert 50_000 < meta["imu"]["count"] < 60_000
    assert any("corrupt chunk" in w for w in warnings) and any("declares" in w for w in warnings)


def test_truncated_db3_is_recovered_or_refused_cleanly(logs, tmp_path):
    path, _ = logs["ros2-sqlite3"]
    bag = tmp_path / "bag"
    shutil.copytree(path, bag)
    db = next(bag.glob("*.db3"))
    data = db.read_bytes()
    db.write_bytes(data[: int(len(data) * 0.6)])
    try:
        meta = ingest(bag, tmp_path / "out")
    except LogFormatError as exc:
        assert "bag" in str(exc)
        assert not (tmp_path / "out").exists()
    else:
        assert meta["read"]["truncated"] and 0 < meta["imu"]["count"] <= 12000


def test_silent_zero_is_never_silent(logs, tmp_path):
    """metadata.yaml declares messages that the storage does not hold: a warning, never a quiet zero."""
    path, _ = logs["ros2-sqlite3"]
    bag = tmp_path / "bag"
    shutil.copytree(path, bag)
    db = next(bag.glob("*.db3"))
    con = sqlite3.connect(db)
    con.execute("DELETE FROM messages WHERE id > 5000")
    con.commit()
    con.close()
    warnings: list[str] = []
    ingest(bag, tmp_path / "out", warn=warnings.append)
    assert any("/imu/data: read" in w and "declares" in w for w in warnings)


# --- odd content -----------------------------------------------------------------------------------
def test_out_of_order_duplicate_and_zero_stamps(tmp_path):
    n = 2000
    st = b.START + np.arange(n, dtype=np.int64) * 5_000_000
    arrival = st.copy()
    st_rec = st.copy()
    st_rec[[100, 101]] = st_rec[[101, 100]]  # one swapped pair
    st_rec[500] = st_rec[499]  # a duplicate
    st_rec[1500] = 0  # a zero stamp
    b.write_imu_log(tmp_path / "o.mcap", "mcap", st_rec, log_times=arrival + 300_000)
    meta = ingest(tmp_path / "o.mcap", tmp_path / "out")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert imu["t_ns"].is_monotonic_increasing and imu["t_ns"].is_unique
    assert meta["imu"]["out_of_order"] >= 1 and meta["imu"]["duplicates"] == 1 and meta["imu"]["zero_stamps"] == 1
    # the zero stamp was placed on the header clock from its log time
    assert imu["t_ns"].iloc[1499] == st[1500]  # (one sample fewer before it: the duplicate)
    assert len(imu) == n - 1


def test_gaps_are_counted(tmp_path):
    st = b.START + np.arange(1000, dtype=np.int64) * 5_000_000
    st = np.delete(st, np.arange(300, 310))
    b.write_imu_log(tmp_path / "g.bag", "ros1", st)
    meta = ingest(tmp_path / "g.bag", tmp_path / "out")
    assert meta["imu"]["gaps"] == 1 and meta["imu"]["dropped"] == 10


def test_sim_time_headers_against_wall_clock_log_time(tmp_path):
    """IMU stamped in sim time (from 0), poses on the wall clock: log time is used for both."""
    n = 3000
    log_t = b.START + np.arange(n, dtype=np.int64) * 5_000_000
    b.write_imu_log(tmp_path / "s.mcap", "mcap", log_t - b.START + 10**9, log_times=log_t, extra_pose=True,
                    pose_stamps=log_t[:10] - 2_000_000)
    meta = ingest(tmp_path / "s.mcap", tmp_path / "out", truth_topic="/pose")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert meta["clocks"]["imu"]["clock"] == "log"
    np.testing.assert_array_equal(imu["t_ns"], log_t)


def test_old_type_names_and_ros1_messages_in_mcap(tmp_path):
    st = b.START + np.arange(500, dtype=np.int64) * 5_000_000
    vals = b.imu_values(500)
    b.write_custom_mcap(tmp_path / "old.mcap", "sensor_msgs/Imu", "cdr", st, vals)
    b.write_custom_mcap(tmp_path / "r1.mcap", "sensor_msgs/Imu", "ros1", st, vals)
    for name in ("old.mcap", "r1.mcap"):
        meta = ingest(tmp_path / name, tmp_path / name.replace(".", "_"))
        imu = pd.read_parquet(tmp_path / name.replace(".", "_") / "imu.parquet")
        assert meta["imu"]["count"] == 500
        np.testing.assert_array_equal(imu["accel_z"], vals[:, 5])


def test_accelerometer_in_g_is_flagged(tmp_path):
    st = b.START + np.arange(1000, dtype=np.int64) * 5_000_000
    b.write_imu_log(tmp_path / "g.mcap", "mcap", st, values=b.imu_values(1000, accel_scale=1 / 9.80665))
    warnings: list[str] = []
    ingest(tmp_path / "g.mcap", tmp_path / "out", warn=warnings.append)
    assert any("in g" in w for w in warnings)


@pytest.mark.parametrize("content,message", [
    (b"", "empty"), (b"just some text\n" * 10, "not a flight log"), (b"#ROSBAG V1.2\n" + bytes(100), "not supported"),
    (b"\x89MCAP0\r\n", "truncated before any message"),
])
def test_bad_files_are_refused_with_a_clear_message(tmp_path, content, message):
    bad = tmp_path / "bad.log"
    bad.write_bytes(content)
    with pytest.raises(LogFormatError, match=message):
        ingest(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.log"]


def test_log_without_imu_names_what_it_found(tmp_path):
    b.write_pose_only_mcap(tmp_path / "p.mcap")
    with pytest.raises(LogFormatError, match=r"no sensor_msgs/Imu topic; found: /pose \(geometry_msgs/msg/PoseStamped\)"):
        ingest(tmp_path / "p.mcap", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_topic_overrides(logs, tmp_path):
    path, _ = logs["mcap"]
    with pytest.raises(LogFormatError, match="no topic '/nope'"):
        ingest(path, tmp_path / "o", imu_topic="/nope")
    meta = ingest(path, tmp_path / "o2", truth_topic="/ground_truth/pose", camera_topic="/camera/image_raw/compressed")
    assert meta["truth"]["topic"] == "/ground_truth/pose"
