"""Exports of the estimated attitude for other tools: a TUM trajectory (for evo) and an MCAP of
``geometry_msgs/msg/PoseStamped`` per estimator (ROS 2 CDR, opens in Foxglove and ros2 bag tools)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.formats import messages as msgs
from pipeline.tables import atomic_path


def _position_at(truth: pd.DataFrame | None, t_ns: np.ndarray) -> np.ndarray:
    if truth is None or not {"px", "py", "pz"} <= set(truth.columns):
        return np.zeros((t_ns.size, 3))
    tt = truth["t_ns"].to_numpy()
    return np.stack([np.interp(t_ns, tt, truth[c].to_numpy()) for c in ("px", "py", "pz")], axis=1)


def write_tum(att: pd.DataFrame, estimator: str, truth: pd.DataFrame | None, path: Path) -> None:
    """``timestamp tx ty tz qx qy qz qw`` (TUM RGB-D format: seconds, metres, Hamilton x,y,z,w).

    flightfuse estimates attitude only: the position columns are the ground truth's where there is
    one (so that evo's alignment and plots work), zeros otherwise; the header says which."""
    df = att[att["estimator"] == estimator].sort_values("t_ns")
    t = df["t_ns"].to_numpy()
    p = _position_at(truth, t)
    q = df[["qx", "qy", "qz", "qw"]].to_numpy()
    data = np.column_stack([t * 1e-9, p, q])
    src = "ground truth (interpolated)" if truth is not None and "px" in truth else "zeros (no ground truth)"
    with atomic_path(path, suffix=".tum") as tmp:
        np.savetxt(tmp, data, fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4,
                   header=f"flightfuse {estimator} attitude, body FLU -> world ENU; position: {src}\n"
                          "timestamp tx ty tz qx qy qz qw")


def write_attitude_mcap(att: pd.DataFrame, truth: pd.DataFrame | None, path: Path, frame_id: str = "world") -> list[str]:
    """One ``/flightfuse/<estimator>/pose`` topic per estimator (+ ``/truth/pose``); returns the topics."""
    from pipeline.formats.logwriter import McapRos2Writer  # the same MCAP writer the simulator uses

    layout = msgs.fixed_layout(msgs.POSE_STAMPED, frame_id, "cdr")
    topics = []
    with atomic_path(path, suffix=".mcap") as tmp:
        w = McapRos2Writer(tmp)
        try:
            groups = [(f"/flightfuse/{name}/pose", df.sort_values("t_ns")) for name, df in att.groupby("estimator", sort=False)]
            if truth is not None:
                groups.append(("/truth/pose", truth.sort_values("t_ns")))
            for topic, df in groups:
                t = df["t_ns"].to_numpy().astype(np.int64)
                p = _position_at(truth, t)
                rows = msgs.encode_fixed(layout, t, {"px": p[:, 0], "py": p[:, 1], "pz": p[:, 2],
                                                     "qw": df["qw"].to_numpy(), "qx": df["qx"].to_numpy(),
                                                     "qy": df["qy"].to_numpy(), "qz": df["qz"].to_numpy()})
                cid = w.add_topic(topic, msgs.POSE_STAMPED)
                for i in range(t.size):
                    w.write(cid, int(t[i]), rows[i].tobytes())
                topics.append(topic)
        finally:
            w.close()
    return topics
