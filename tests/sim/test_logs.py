"""Simulated logs open with the reference readers (rosbags AnyReader, mcap) with the expected content."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from pipeline.sim.simulate import TOPICS, simulate, truth_path_for
from tests.conftest import short_flight

FORMATS = {"mcap": "flight.mcap", "ros1": "flight.bag", "ros2-sqlite3": "flight_sqlite", "ros2-mcap": "flight_ros2mcap"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    root = tmp_path_factory.mktemp("logs")
    cfg = short_flight(60.0, fps=5.0)
    return {fmt: (root / name, simulate(cfg, root / name, fmt)) for fmt, name in FORMATS.items()}


EXPECTED_TOPICS = {TOPICS["imu"], TOPICS["compressed"], TOPICS["camera_info"], TOPICS["tf_static"], TOPICS["truth"]}


def test_expected_counts(logs):
    _, truth = logs["mcap"]
    counts = truth["message_counts"]
    assert counts["imu"] == 60 * 200
    assert counts["image"] == counts["camera_info"] == 60 * 5
    assert counts["truth"] == 60 * 100
    assert counts["tf_static"] == 1


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bags_open_with_rosbags_anyreader(logs, fmt):
    path, truth = logs[fmt]
    with AnyReader([path]) as reader:
        found = {c.topic: c.msgcount for c in reader.connections}
        assert set(found) == EXPECTED_TOPICS
        assert found[TOPICS["imu"]] == truth["message_counts"]["imu"]
        assert found[TOPICS["compressed"]] == truth["message_counts"]["image"]
        conns = [c for c in reader.connections if c.topic == TOPICS["imu"]]
        first = next(reader.messages(connections=conns))
        msg = reader.deserialize(first[2], first[0].msgtype)
        assert msg.header.frame_id == "base_link"
        assert abs(msg.linear_acceleration.z - 9.80665) < 0.5  # level on the ground


def test_mcap_opens_with_the_mcap_reader_and_decodes_with_mcap_ros2(logs):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, truth = logs["mcap"]
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == sum(truth["message_counts"].values())
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == TOPICS["compressed"] and counts[channel.topic] == 1:
                import cv2

                img = cv2.imdecode(np.frombuffer(bytes(decoded.data), np.uint8), cv2.IMREAD_UNCHANGED)
                assert img.shape == (480, 640)
            if channel.topic == TOPICS["tf_static"]:
                tf = decoded.transforms[0]
                assert tf.header.frame_id == "base_link" and tf.child_frame_id == "camera_optical"
    assert set(counts) == EXPECTED_TOPICS
    assert counts[TOPICS["imu"]] == truth["message_counts"]["imu"]


def test_same_data_in_every_format(logs):
    """The format changes the container, not the data: the IMU stream decodes identically."""
    series = {}
    for fmt in ("ros1", "ros2-sqlite3"):
        path, _ = logs[fmt]
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic == TOPICS["imu"]]
            vals = []
            for i, (conn, t, raw) in enumerate(reader.messages(connections=conns)):
                m = reader.deserialize(raw, conn.msgtype)
                vals.append((m.header.stamp.sec, m.header.stamp.nanosec, m.angular_velocity.x, m.linear_acceleration.z))
                if i == 500:
                    break
        series[fmt] = vals
    assert series["ros1"] == series["ros2-sqlite3"]


def test_truth_file_documents_everything(logs):
    path, truth = logs["mcap"]
    doc = json.loads(truth_path_for(path).read_text())
    assert doc == json.loads(json.dumps(truth))
    for sensor in ("gyro", "accel"):
        for term in ("quantization", "white", "bias_instability", "rate_random_walk", "rate_ramp"):
            assert len(doc["imu"]["model"][sensor][term]) == 3
        assert len(doc["imu"]["draws"][sensor]["turn_on_bias"]) == 3
    cam = doc["camera"]
    assert len(cam["intrinsics"]) == 4 and len(cam["mount"]["T_cam_imu"]) == 4
    assert cam["timeshift_cam_imu_s"] == pytest.approx(0.012)
    assert doc["conventions"]["quaternion"] == "w,x,y,z body->world"


def test_same_seed_same_bytes(tmp_path):
    cfg = short_flight(60.0, fps=2.0, texture_px=256)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    simulate(cfg, a)
    simulate(cfg, b)
    assert a.read_bytes() == b.read_bytes()
    c = tmp_path / "c.mcap"
    import dataclasses

    simulate(dataclasses.replace(cfg, seed=cfg.seed + 1), c)
    assert c.read_bytes() != a.read_bytes()


def test_static_log_without_camera(tmp_path):
    from pipeline.sim.simulate import SimConfig

    path = tmp_path / "static.bag"
    truth = simulate(SimConfig(kind="static", duration_s=30.0, camera=False, truth=False), path, compression="lz4")
    assert truth["message_counts"] == {"imu": 6000}
    with AnyReader([path]) as reader:
        assert [c.topic for c in reader.connections] == [TOPICS["imu"]]
