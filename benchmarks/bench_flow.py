"""Flow speed on one core, decode included: flightfuse's flow chain against the plain OpenCV loop
(goodFeaturesToTrack + calcOpticalFlowPyrLK every frame), on the same 640x480 JPEG frames.

    python benchmarks/bench_flow.py [FLIGHT_DIR]     (default: data/flights/flight, from make demo)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import yaml

cv2.setNumThreads(1)

from pipeline.vision.decode import to_gray  # noqa: E402
from pipeline.vision.flow import CameraModel, compute_flow  # noqa: E402
from pipeline.vision.gyro_prior import GyroAttitude, TiltPrior, initial_tilt, static_bias  # noqa: E402


def main() -> None:
    flight = Path(sys.argv[1] if len(sys.argv) > 1 else "data/flights/flight")
    table = pq.read_table(flight / "frames.parquet")
    rows = table.to_pydict()
    n = len(rows["t_ns"])
    frames = [(rows["t_ns"][i], rows["encoding"][i], rows["data"][i], rows["width"][i], rows["height"][i],
               rows["step"][i]) for i in range(n)]

    t0 = time.perf_counter()
    prev = None
    for _, enc, data, w, h, step in frames:
        img = to_gray(enc, data, w, h, step)
        if prev is not None:
            p0 = cv2.goodFeaturesToTrack(prev, 200, 0.01, 10)
            if p0 is not None:
                cv2.calcOpticalFlowPyrLK(prev, img, p0, None)
        prev = img
    base = n / (time.perf_counter() - t0)

    imu = pq.read_table(flight / "imu.parquet").to_pandas()
    t = imu["t_ns"].to_numpy()
    g = imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = imu[["accel_x", "accel_y", "accel_z"]].to_numpy()
    cam = yaml.safe_load((flight / "camera.yaml").read_text())["cam0"]
    model = CameraModel.from_camchain(cam)
    t0 = time.perf_counter()
    gyro = GyroAttitude.from_imu(t, g, static_bias(t, g))
    R0 = initial_tilt(t, a)
    tilt = TiltPrior(gyro, R0, model.R_body_cam) if R0 is not None else None
    res = compute_flow(((ts, to_gray(e, d, w, h, s)) for ts, e, d, w, h, s in frames), model, gyro, tilt=tilt)
    ours = n / (time.perf_counter() - t0)
    print(f"{n} frames {frames[0][3]}x{frames[0][4]} {frames[0][1]}, one OpenCV thread, decode included")
    print(f"  plain OpenCV loop (GFTT 200 + LK every frame): {base:7.1f} fps")
    print(f"  flightfuse flow (tracks, FB check, homography, refinement, covariance, flags, offset): {ours:7.1f} fps")
    print(f"  ratio: {ours / base:.2f}x   ok pairs: {int(res.ok.sum())} of {res.ok.size}")


if __name__ == "__main__":
    main()
