"""Simulate a static calibration log or a multirotor flight and write it as a ROS log with truth.

The simulation runs in chunks of a few seconds: trajectory, IMU errors, rendered frames and truth
poses are produced for one chunk, serialised, merged in log-time order and written, so memory stays
bounded however long the log. Everything is drawn from one ``numpy`` generator seeded by ``seed``:
the same configuration and seed give the same log, byte for byte.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import ConfigError
from pipeline.formats import messages as msgs
from pipeline.sim.camera import (GROUNDS, CameraMount, ExposureModel, FrameRenderer, PinholeCamera, make_ground_texture,
                                 misaligned_mount)
from pipeline.sim.imu_model import ImuErrorStream, ImuModel, preset
from pipeline.formats.logwriter import LogWriter, infer_format, open_log_writer
from pipeline.constants import GRAVITY
from pipeline.sim.trajectory import (DYNAMICS, SurveyPlan, Trajectory, figure_eight_flight, static_trajectory,
                                     survey_flight, windy_survey_flight)
from pipeline.so3 import quat_from_matrix
from pipeline.tables import write_json

KINDS = ("static", "flight")
DEFAULT_START_NS = 1_781_000_000_000_000_000  # 2026-06-09T10:13:20Z: a plausible wall-clock epoch

TOPICS = {
    "imu": "/imu/data",
    "image": "/camera/image_raw",
    "compressed": "/camera/image_raw/compressed",
    "camera_info": "/camera/camera_info",
    "tf_static": "/tf_static",
    "truth": "/ground_truth/pose",
}
FRAMES = {"world": "world", "body": "base_link", "camera": "camera_optical"}


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated log (SI units)."""

    kind: str = "flight"
    # Flight dynamics (pipeline.sim.trajectory): "coupled" (a multirotor survey, attitude from the
    # thrust), "independent" (a figure-eight with roll and pitch of their own), "drag_wind" (the
    # survey with rotor drag and a gusty wind).
    dynamics: str = "coupled"
    duration_s: float = 180.0
    seed: int = 0
    imu_rate_hz: float = 200.0
    imu_preset: str = "consumer"
    imu_overrides: dict = field(default_factory=dict)
    imu_drop_rate: float = 0.0  # probability that a sample is missing from the log
    camera: bool = True
    fps: float = 20.0
    image_format: str = "jpeg"  # "jpeg" (CompressedImage) or "raw" (mono8 Image)
    jpeg_quality: int = 85
    width: int = 640
    height: int = 480
    focal_px: float = 420.0
    distortion: tuple[float, float, float, float, float] = (-0.12, 0.05, 1.0e-4, -2.0e-4, 0.0)
    misalignment_deg: float = 1.5
    lever_arm_m: tuple[float, float, float] = (0.05, -0.02, -0.08)
    time_offset_s: float = 0.012  # Kalibr timeshift_cam_imu: t_imu = t_cam + offset
    noise_std_dn: float = 2.0
    exposure_changes: bool = True
    texture_px: int = 2048
    texel_m: float = 0.06
    ground: str = "natural"  # or "grass": low-contrast lawn, paths, trees' crowns and shadows
    truth: bool = True
    truth_rate_hz: float = 100.0
    start_time_ns: int = DEFAULT_START_NS
    plan: SurveyPlan = field(default_factory=SurveyPlan)
    chunk_s: float = 5.0

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        if not self.duration_s > 0:
            raise ConfigError("duration must be positive")
        if not self.imu_rate_hz > 0 or not self.fps > 0 or not self.truth_rate_hz > 0:
            raise ConfigError("rates must be positive")
        if self.image_format not in ("jpeg", "raw"):
            raise ConfigError(f"unknown image format {self.image_format!r}; choose jpeg or raw")
        if self.ground not in GROUNDS:
            raise ConfigError(f"unknown ground {self.ground!r}; choose one of {', '.join(GROUNDS)}")
        if self.dynamics not in DYNAMICS:
            raise ConfigError(f"unknown dynamics {self.dynamics!r}; choose one of {', '.join(DYNAMICS)}")
        if not 0.0 <= self.imu_drop_rate < 1.0:
            raise ConfigError("imu drop rate must be in [0, 1)")


def truth_path_for(log_path: str | Path) -> Path:
    """Where the truth file of a log lives: ``flight.mcap`` -> ``flight.mcap.truth.json`` beside it
    (the full name, so ``flight.mcap`` and ``flight.bag`` in one folder keep separate truths)."""
    p = Path(log_path)
    return p.with_name(p.name + ".truth.json")


def build_trajectory(cfg: SimConfig) -> Trajectory:
    if cfg.kind == "static":
        return static_trajectory(cfg.duration_s, height_m=0.0, yaw_rad=0.0)
    plan = dataclasses.replace(cfg.plan, duration_s=cfg.duration_s)
    # The trajectory's own random draws (wind, tilt, figure-eight) come from a generator of their
    # own, so the coupled flights' logs stay what they were for a given seed.
    rng = np.random.default_rng([cfg.seed, 14])
    try:
        if cfg.dynamics == "independent":
            return figure_eight_flight(plan, rng)
        if cfg.dynamics == "drag_wind":
            return windy_survey_flight(plan, rng)
        return survey_flight(plan)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


# --- message construction (low-rate messages go through rosbags' serialisers) -----------------
def _header(T, ros_version: int, t_ns: int, frame: str, seq: int = 0):
    stamp = T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
    if ros_version == 1:
        return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def _serialize(ros_version: int, msg, msgtype: str) -> bytes:
    store = msgs.typestore(ros_version)
    data = store.serialize_cdr(msg, msgtype) if ros_version == 2 else store.serialize_ros1(msg, msgtype)
    return bytes(data)


def camera_info_msg(ros_version: int, t_ns: int, cam: PinholeCamera, seq: int = 0) -> bytes:
    T = msgs.typestore(ros_version).types
    K = cam.K.ravel()
    P = np.hstack([cam.K, np.zeros((3, 1))]).ravel()
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    lower = ros_version == 2
    kw = {
        "header": _header(T, ros_version, t_ns, FRAMES["camera"], seq),
        "height": cam.height, "width": cam.width, "distortion_model": "plumb_bob",
        ("d" if lower else "D"): np.asarray(cam.distortion, dtype=np.float64),
        ("k" if lower else "K"): K, ("r" if lower else "R"): np.eye(3).ravel(), ("p" if lower else "P"): P,
        "binning_x": 0, "binning_y": 0, "roi": roi,
    }
    return _serialize(ros_version, T[msgs.CAMERA_INFO](**kw), msgs.CAMERA_INFO)


def image_msg(ros_version: int, t_ns: int, img: np.ndarray, seq: int = 0) -> bytes:
    T = msgs.typestore(ros_version).types
    msg = T[msgs.IMAGE](header=_header(T, ros_version, t_ns, FRAMES["camera"], seq), height=img.shape[0],
                        width=img.shape[1], encoding="mono8", is_bigendian=0, step=img.shape[1],
                        data=np.ascontiguousarray(img).ravel())
    return _serialize(ros_version, msg, msgs.IMAGE)


def compressed_msg(ros_version: int, t_ns: int, jpeg: np.ndarray, seq: int = 0) -> bytes:
    T = msgs.typestore(ros_version).types
    msg = T[msgs.COMPRESSED_IMAGE](header=_header(T, ros_version, t_ns, FRAMES["camera"], seq),
                                   format="mono8; jpeg compressed mono8", data=jpeg.ravel())
    return _serialize(ros_version, msg, msgs.COMPRESSED_IMAGE)


def tf_static_msg(ros_version: int, t_ns: int, mount: CameraMount) -> bytes:
    T = msgs.typestore(ros_version).types
    q = quat_from_matrix(mount.R_body_cam)
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=float(mount.lever_arm_m[0]), y=float(mount.lever_arm_m[1]),
                                                   z=float(mount.lever_arm_m[2])),
        rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
    ts = T["geometry_msgs/msg/TransformStamped"](header=_header(T, ros_version, t_ns, FRAMES["body"]),
                                                 child_frame_id=FRAMES["camera"], transform=tr)
    return _serialize(ros_version, T[msgs.TF_MESSAGE](transforms=[ts]), msgs.TF_MESSAGE)


class _MergedOutput:
    """Buffers serialised messages and writes them in log-time order, holding back the tail of
    each chunk so that messages with a later latency are not written out of order."""

    def __init__(self, writer: LogWriter) -> None:
        self.writer = writer
        self.heap: list[tuple[int, int, int, bytes]] = []
        self.counter = 0
        self.counts: dict[int, int] = {}

    def push(self, topic_id: int, log_ns: int, data: bytes) -> None:
        heapq.heappush(self.heap, (int(log_ns), self.counter, topic_id, data))
        self.counter += 1

    def flush(self, upto_ns: int | None = None) -> None:
        while self.heap and (upto_ns is None or self.heap[0][0] <= upto_ns):
            log_ns, _, tid, data = heapq.heappop(self.heap)
            self.writer.write(tid, log_ns, data)
            self.counts[tid] = self.counts.get(tid, 0) + 1


def simulate(cfg: SimConfig, out_path: str | Path, fmt: str | None = None, compression: str = "none",
             progress: Callable[[float], None] | None = None) -> dict:
    """Write the simulated log to ``out_path`` and its truth to ``truth_path_for(out_path)``.

    Returns the truth dictionary (also written as JSON).
    """
    cfg.validate()
    out_path = Path(out_path)
    fmt = infer_format(out_path, fmt)
    rng = np.random.default_rng(cfg.seed)
    model: ImuModel = preset(cfg.imu_preset).with_overrides(cfg.imu_overrides)
    traj = build_trajectory(cfg)
    imu_err = ImuErrorStream(model, cfg.imu_rate_hz, np.random.default_rng(rng.integers(2**63)))
    cam_rng = np.random.default_rng(rng.integers(2**63))
    lat_rng = np.random.default_rng(rng.integers(2**63))
    drop_rng = np.random.default_rng(rng.integers(2**63))
    camera = PinholeCamera(width=cfg.width, height=cfg.height, fx=cfg.focal_px, fy=cfg.focal_px,
                           cx=(cfg.width - 1) / 2.0, cy=(cfg.height - 1) / 2.0, distortion=tuple(cfg.distortion))
    mount = misaligned_mount(cfg.misalignment_deg, cfg.lever_arm_m, cfg.time_offset_s,
                             np.random.default_rng(rng.integers(2**63)))
    renderer = None
    exposure = ExposureModel(seed=int(rng.integers(2**31)),
                             amplitude=0.12 if cfg.exposure_changes else 0.0,
                             step_rate_hz=1.0 / 30.0 if cfg.exposure_changes else 0.0)
    if cfg.camera:
        texture = make_ground_texture(cfg.texture_px, cfg.texel_m, seed=int(rng.integers(2**31)), style=cfg.ground)
        renderer = FrameRenderer(camera, mount, texture, noise_std=cfg.noise_std_dn)

    start = int(cfg.start_time_ns)
    dt = 1.0 / cfg.imu_rate_hz
    n_imu = int(np.floor(cfg.duration_s * cfg.imu_rate_hz + 1e-9))
    n_frames = int(np.ceil(cfg.duration_s * cfg.fps - 1e-9)) if cfg.camera else 0
    n_truth = int(np.floor(cfg.duration_s * cfg.truth_rate_hz + 1e-9)) if cfg.truth else 0
    chunk = max(int(cfg.chunk_s * cfg.imu_rate_hz), 1)
    imu_frame = FRAMES["body"]

    with open_log_writer(out_path, fmt, compression) as writer:
        rv = writer.ros_version
        enc = "cdr" if rv == 2 else "ros1"
        imu_layout = msgs.fixed_layout(msgs.IMU, imu_frame, enc)
        pose_layout = msgs.fixed_layout(msgs.POSE_STAMPED, FRAMES["world"], enc)
        tid_imu = writer.add_topic(TOPICS["imu"], msgs.IMU)
        tid_img = tid_info = tid_tf = tid_truth = None
        if cfg.camera:
            img_type = msgs.COMPRESSED_IMAGE if cfg.image_format == "jpeg" else msgs.IMAGE
            tid_img = writer.add_topic(TOPICS["compressed" if cfg.image_format == "jpeg" else "image"], img_type)
            tid_info = writer.add_topic(TOPICS["camera_info"], msgs.CAMERA_INFO)
            tid_tf = writer.add_topic(TOPICS["tf_static"], msgs.TF_MESSAGE, latched=True)
        if cfg.truth:
            tid_truth = writer.add_topic(TOPICS["truth"], msgs.POSE_STAMPED)
        out = _MergedOutput(writer)
        if tid_tf is not None:
            out.push(tid_tf, start, tf_static_msg(rv, start, mount))

        imu_written = 0
        frame_idx = 0
        truth_idx = 0
        for c0 in range(0, n_imu, chunk):
            idx = np.arange(c0, min(c0 + chunk, n_imu))
            t = idx * dt
            R = traj.rotation(t)
            gyro_true = traj.angular_velocity(t) if traj.step_t.size or traj.yaw_t.size else np.zeros((idx.size, 3))
            accel_true = traj.specific_force(t, R)
            on = traj.motors_on(t)
            gyro = imu_err.apply("gyro", t, gyro_true, on)
            accel = imu_err.apply("accel", t, accel_true, on)
            keep = drop_rng.random(idx.size) >= cfg.imu_drop_rate if cfg.imu_drop_rate > 0 else slice(None)
            stamps = start + np.round(t * 1e9).astype(np.int64)
            stamps, gyro, accel = stamps[keep], gyro[keep], accel[keep]
            rows = msgs.encode_fixed(imu_layout, stamps, {
                "orientation_cov_0": np.full(stamps.size, -1.0),  # REP-145: no orientation estimate
                "gyro_x": gyro[:, 0], "gyro_y": gyro[:, 1], "gyro_z": gyro[:, 2],
                "accel_x": accel[:, 0], "accel_y": accel[:, 1], "accel_z": accel[:, 2],
            }, seq_start=imu_written)
            latency = 300_000 + np.abs(lat_rng.normal(0, 100_000, stamps.size)).astype(np.int64)
            for i in range(stamps.size):
                out.push(tid_imu, stamps[i] + latency[i], rows[i].tobytes())
            imu_written += stamps.size
            t_end = (idx[-1] + 1) * dt

            if cfg.truth:
                tt_idx = np.arange(truth_idx, n_truth)
                tt_idx = tt_idx[tt_idx / cfg.truth_rate_hz < t_end]
                if tt_idx.size:
                    tt = tt_idx / cfg.truth_rate_hz
                    q = traj.quaternion(tt)
                    p = traj.position(tt)
                    ts_ns = start + np.round(tt * 1e9).astype(np.int64)
                    prow = msgs.encode_fixed(pose_layout, ts_ns, {
                        "px": p[:, 0], "py": p[:, 1], "pz": p[:, 2],
                        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]}, seq_start=truth_idx)
                    for i in range(ts_ns.size):
                        out.push(tid_truth, ts_ns[i] + 2_000_000, prow[i].tobytes())
                    truth_idx = int(tt_idx[-1]) + 1

            while renderer is not None and frame_idx < n_frames and frame_idx / cfg.fps < t_end:
                t_true = frame_idx / cfg.fps  # exposure time on the IMU clock
                Rf = traj.rotation(np.array([t_true]))[0]
                pf = traj.position(np.array([t_true]))[0]
                img = renderer.render(Rf, pf, exposure.gain(t_true), cam_rng)
                t_cam = start + int(round((t_true - cfg.time_offset_s) * 1e9))
                log_ns = start + int(round(t_true * 1e9)) + 25_000_000 + int(abs(lat_rng.normal(0, 3e6)))
                if cfg.image_format == "jpeg":
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
                    out.push(tid_img, log_ns, compressed_msg(rv, t_cam, buf, frame_idx))
                else:
                    out.push(tid_img, log_ns, image_msg(rv, t_cam, img, frame_idx))
                out.push(tid_info, log_ns, camera_info_msg(rv, t_cam, camera, frame_idx))
                frame_idx += 1
            out.flush(start + int(round(t_end * 1e9)) - 100_000_000)
            if progress:
                progress(min(t_end / cfg.duration_s, 1.0))
        out.flush()
        counts = {name: out.counts.get(tid, 0) for name, tid in
                  (("imu", tid_imu), ("image", tid_img), ("camera_info", tid_info), ("tf_static", tid_tf),
                   ("truth", tid_truth)) if tid is not None}

    truth = {
        "flightfuse_truth_version": 1,
        "log": out_path.name,
        "format": fmt,
        "kind": cfg.kind,
        "seed": cfg.seed,
        "start_time_ns": start,
        "duration_s": cfg.duration_s,
        "conventions": {"units": "SI", "timestamps": "int64 ns", "world": "ENU", "body": "FLU (REP-103)",
                        "quaternion": "w,x,y,z body->world", "gravity_m_s2": GRAVITY, "earth_rotation": False},
        "topics": {k: v for k, v in TOPICS.items()
                   if (k == "imu") or (k == "truth" and cfg.truth) or
                   (cfg.camera and k in ("camera_info", "tf_static")) or
                   (cfg.camera and k == ("compressed" if cfg.image_format == "jpeg" else "image"))},
        "frames": FRAMES,
        "message_counts": counts,
        "imu": {
            "rate_hz": cfg.imu_rate_hz,
            "drop_rate": cfg.imu_drop_rate,
            "model": model.as_dict(),
            "draws": imu_err.draws,
            "flicker_time_constants_s": imu_err.flicker_time_constants.tolist(),
            "notes": "gyro = (1+scale)*omega + turn_on + thermal*(1-exp(-t/T)) + ramp*t + white + flicker + rrw "
                     "+ vibration(motors on), then quantised as increments of the integrated output",
        },
        "camera": None if not cfg.camera else {
            **camera.as_dict(),
            "fps": cfg.fps,
            "image_format": cfg.image_format,
            "noise_std_dn": cfg.noise_std_dn,
            "exposure_changes": cfg.exposure_changes,
            "mount": mount.as_dict(),
            "timeshift_cam_imu_s": cfg.time_offset_s,
            "frame_time": "stamp = exposure time on the IMU clock - timeshift_cam_imu",
        },
        "trajectory": {
            "dynamics": traj.dynamics,
            "phases": [dataclasses.asdict(p) for p in traj.phases],
            "motors_on_s": list(traj.motors) if traj.motors else None,
            "plan": dataclasses.asdict(cfg.plan) if cfg.kind == "flight" else None,
        },
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
    }
    write_json(truth, truth_path_for(out_path))
    return truth
