"""Frames as recorded (``frames.parquet`` rows) to 8-bit grey images, for every encoding ingest keeps."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.errors import FlightfuseError

_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerRG2GRAY, "bayer_bggr8": cv2.COLOR_BayerBG2GRAY,
    "bayer_gbrg8": cv2.COLOR_BayerGB2GRAY, "bayer_grbg8": cv2.COLOR_BayerGR2GRAY,
    "bayer_rggb16": cv2.COLOR_BayerRG2GRAY, "bayer_bggr16": cv2.COLOR_BayerBG2GRAY,
    "bayer_gbrg16": cv2.COLOR_BayerGB2GRAY, "bayer_grbg16": cv2.COLOR_BayerGR2GRAY,
}
_COLOR = {
    "rgb8": (3, cv2.COLOR_RGB2GRAY), "bgr8": (3, cv2.COLOR_BGR2GRAY),
    "rgba8": (4, cv2.COLOR_RGBA2GRAY), "bgra8": (4, cv2.COLOR_BGRA2GRAY),
}


def _rows(data: bytes, height: int, step: int, width_bytes: int, dtype=np.uint8) -> np.ndarray:
    buf = np.frombuffer(data, dtype=np.uint8)
    step = step or width_bytes
    if buf.size < step * height:
        raise FlightfuseError(f"raw frame holds {buf.size} bytes, {step * height} expected")
    return buf[: step * height].reshape(height, step)[:, :width_bytes]


def to_gray(encoding: str, data: bytes, width: int, height: int, step: int = 0, big_endian: bool = False) -> np.ndarray:
    """An 8-bit grey image from a compressed (jpeg/png) or raw ROS image."""
    enc = encoding.lower()
    if enc in ("jpeg", "png", "jpg"):
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FlightfuseError(f"undecodable {enc} frame")
        return img
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(_rows(data, height, step, width))
    if enc in ("mono16", "16uc1") or (enc in _BAYER and enc.endswith("16")):
        raw = _rows(data, height, step, 2 * width).copy().view(">u2" if big_endian else "<u2").astype(np.uint16)
        if enc in _BAYER:
            raw = cv2.cvtColor(raw, _BAYER[enc])
        # Scale by the frame's own range: 10/12-bit sensors rarely fill 16 bits.
        hi = max(int(np.percentile(raw, 99.9)), 1)
        return np.clip(raw.astype(np.float32) * (255.0 / hi), 0, 255).astype(np.uint8)
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(_rows(data, height, step, width)), _BAYER[enc])
    if enc in _COLOR:
        ch, code = _COLOR[enc]
        img = _rows(data, height, step, ch * width).reshape(height, width, ch)
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if enc in ("yuv422", "uyvy", "yuv422_yuy2", "yuyv"):
        img = np.ascontiguousarray(_rows(data, height, step, 2 * width).reshape(height, width, 2))
        code = cv2.COLOR_YUV2GRAY_UYVY if enc in ("yuv422", "uyvy") else cv2.COLOR_YUV2GRAY_YUY2
        return cv2.cvtColor(img, code)
    raise FlightfuseError(f"unsupported image encoding {encoding!r}")
