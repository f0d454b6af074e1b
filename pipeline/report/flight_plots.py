"""The per-flight comparison plots, every one drawn from saved results (attitude.parquet, truth.parquet,
metrics.json), so that any plot can be redrawn without rerunning the estimators.

Inputs are pandas DataFrames as the stages read them; outputs are PNG files at the given paths.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.estimation.fuse import attitude_errors
from pipeline.so3 import interpolate_quaternions

COLORS = {"truth": "black", "imu_only": "tab:red", "ahrs": "tab:blue", "ahrs_smoothed": "tab:cyan",
          "fused": "tab:green", "fused_smoothed": "tab:olive", "vqf": "tab:purple", "vqf_offline": "tab:pink",
          "imufusion": "tab:brown", "px4_ekf2": "tab:gray"}
MAX_POINTS = 4000  # per curve: enough for the eye, keeps the PNGs and the HTML small


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, path, title: str, axes=None, xlabel: str | None = None) -> None:
    """Legend on the top row and x label on the bottom row of stacked axes, title, PNG, close.
    ``format`` is explicit: the caller writes through a temporary name (``*.png.part``)."""
    if axes is not None:
        axes[0].legend(loc="upper right", ncol=4, fontsize=8)
        axes[-1].set_xlabel(xlabel)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def _decimate(n: int) -> slice:
    return slice(None, None, max(1, n // MAX_POINTS))


def estimators(att: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """attitude.parquet split by estimator, each decimated and sorted by time."""
    out = {}
    for name, df in att.groupby("estimator", sort=False):
        df = df.sort_values("t_ns")
        out[str(name)] = df.iloc[_decimate(len(df))]
    return out


def _seconds(t_ns, t0):
    return (np.asarray(t_ns, dtype=np.int64) - t0) * 1e-9


def _continuous(angle: np.ndarray, col: str) -> np.ndarray:
    # Yaw wraps at +-180 deg: unwrapped, a turn through south is a curve, not a wall of vertical lines.
    return np.unwrap(angle) if col == "yaw" else angle


def plot_attitude(att: pd.DataFrame, truth: pd.DataFrame | None, path, title: str = "") -> None:
    """Roll, pitch, yaw [deg] of every estimator, and of the truth where there is one."""
    plt = _plt()
    est = estimators(att)
    t0 = int(att["t_ns"].min())
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for ax, col in zip(axes, ("roll", "pitch", "yaw")):
        if truth is not None:
            tr = truth.iloc[_decimate(len(truth))]
            from scipy.spatial.transform import Rotation

            eul = Rotation.from_quat(tr[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True).as_euler("ZYX")[:, ::-1]
            k = ("roll", "pitch", "yaw").index(col)
            ax.plot(_seconds(tr["t_ns"], t0), np.degrees(_continuous(eul[:, k], col)), color=COLORS["truth"], lw=1.6,
                    label="truth")
        for name, df in est.items():
            ax.plot(_seconds(df["t_ns"], t0), np.degrees(_continuous(df[col].to_numpy(), col)), color=COLORS.get(name),
                    lw=0.9, label=name)
        ax.set_ylabel(f"{col} [deg]")
        ax.grid(alpha=0.3)
    _finish(plt, fig, path, title or "Attitude (body FLU -> world ENU, ZYX Euler)", axes, "time since the first IMU sample [s]")


def error_series(att: pd.DataFrame, truth: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Body-frame attitude error log(R_true^T R_est) [rad] per estimator, with its 1-sigma where the
    estimator has one; on the estimator's (decimated) samples inside the truth's span."""
    out = {}
    tq = truth[["qw", "qx", "qy", "qz"]].to_numpy()
    for name, df in estimators(att).items():
        mask, q_true = interpolate_quaternions(truth["t_ns"].to_numpy(), tq, df["t_ns"].to_numpy())
        d = df[mask]
        e = attitude_errors(d[["qw", "qx", "qy", "qz"]].to_numpy(), q_true)
        out[name] = pd.DataFrame({"t_ns": d["t_ns"].to_numpy(), "ex": e[:, 0], "ey": e[:, 1], "ez": e[:, 2],
                                  "sx": d["sigma_roll"].to_numpy(), "sy": d["sigma_pitch"].to_numpy(),
                                  "sz": d["sigma_yaw"].to_numpy()})
    return out


def plot_errors(att: pd.DataFrame, truth: pd.DataFrame, path, title: str = "") -> None:
    """Error about each body axis [deg] over time, with the filters' +-3 sigma bounds."""
    plt = _plt()
    series = error_series(att, truth)
    t0 = int(att["t_ns"].min())
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for ax, axis in zip(axes, "xyz"):
        for name, df in series.items():
            t = _seconds(df["t_ns"], t0)
            c = COLORS.get(name)
            ax.plot(t, np.degrees(df[f"e{axis}"]), color=c, lw=0.9, label=name)
            s = df[f"s{axis}"].to_numpy()
            if np.isfinite(s).any():
                ax.fill_between(t, -3 * np.degrees(s), 3 * np.degrees(s), color=c, alpha=0.12, lw=0)
        ax.set_ylabel(f"error about body {axis} [deg]")
        ax.grid(alpha=0.3)
    _finish(plt, fig, path, title or "Attitude error against truth", axes, "time [s]  (shaded: the filter's own +-3 sigma)")


def plot_bias(att: pd.DataFrame, path, title: str = "") -> None:
    """Gyro bias estimates [deg/s] of every estimator that has one."""
    plt = _plt()
    t0 = int(att["t_ns"].min())
    fig, axes = plt.subplots(3, 1, figsize=(10, 6.5), sharex=True)
    for ax, axis in zip(axes, "xyz"):
        for name, df in estimators(att).items():
            ax.plot(_seconds(df["t_ns"], t0), np.degrees(df[f"bias_{axis}"]), color=COLORS.get(name), lw=0.9, label=name)
        ax.set_ylabel(f"bias {axis} [deg/s]")
        ax.grid(alpha=0.3)
    _finish(plt, fig, path, title or "Gyro bias estimates", axes, "time [s]")


def plot_batch_rmse(summary: pd.DataFrame, path, title: str = "") -> None:
    """Total-angle RMSE [deg] of each estimator, one group of bars per flight."""
    plt = _plt()
    cols = [c for c in summary.columns if c.startswith("rmse_total_")]
    names = [c.removeprefix("rmse_total_") for c in cols]
    flights = summary["flight"].tolist()
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(flights) * max(len(cols), 1)), 4))
    width = 0.8 / max(len(cols), 1)
    x = np.arange(len(flights))
    for i, (c, n) in enumerate(zip(cols, names)):
        ax.bar(x + i * width, summary[c].to_numpy(dtype=float), width, label=n, color=COLORS.get(n))
    ax.set_xticks(x + width * (len(cols) - 1) / 2, flights, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("total-angle RMSE [deg]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    _finish(plt, fig, path, title or "Attitude error by flight and estimator")


def plot_tilt_updates(updates: pd.DataFrame, path, title: str = "") -> None:
    """Where the fused filter's tilt came from: updates per second from the camera (the ground's
    normal) and from the accelerometer (gravity), and the flow pairs and zero-rate updates beside."""
    plt = _plt()
    t0 = int(updates["t_ns"].min()) if len(updates) else 0
    t = _seconds(updates["t_ns"], t0)
    edges = np.arange(0.0, (float(t.max()) if len(t) else 0.0) + 1.0, 1.0)
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for ax, cols in zip(axes, (("camera_tilt", "accelerometer_tilt"), ("flow", "zero_rate"))):
        for col, color in zip(cols, ("tab:red", "tab:blue")):
            counts, _ = np.histogram(t[updates[col].to_numpy()], bins=edges) if len(edges) > 1 else (np.zeros(0), None)
            ax.step(edges[:-1], counts, where="post", color=color, lw=1.0,
                    label=f"{col.replace('_', ' ')} ({int(updates[col].sum())})")
        ax.set_ylabel("updates per second")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    _finish(plt, fig, path, title or "Sources of the fused filter's updates")
