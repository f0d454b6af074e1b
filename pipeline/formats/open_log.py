"""Open any supported log by its content and get one scanner interface back."""

from __future__ import annotations

from pathlib import Path

from pipeline.formats.mcap_scan import McapScanner
from pipeline.formats.rosbag1_scan import Rosbag1Scanner
from pipeline.formats.rosbag2_scan import Rosbag2Scanner
from pipeline.formats.summary import detect_format


def open_log(path: str | Path):
    """A scanner (``.batches()``, ``.connections``, ``.report``) for an MCAP file, a ROS 1 bag, a ROS 2
    bag directory or a bare ``.db3``; the format is recognised from the content, not the name."""
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "mcap":
        return McapScanner(path)
    if fmt == "ros1":
        return Rosbag1Scanner(path)
    return Rosbag2Scanner(path)
