"""allan.png: log-log Allan deviation per sensor with its confidence band, the fitted five-term model
and each term's asymptote with its slope, in proper units. Drawn from allan.parquet + imu_noise.yaml
values only, so it can be redrawn from saved results."""

from __future__ import annotations

import numpy as np

from pipeline.calib.allan_model import (bias_instability_avar, quantization_avar, rate_ramp_avar, rate_random_walk_avar,
                                        white_avar)

COLORS = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}
ASYMPTOTES = {
    "quantization": (quantization_avar, "Q, slope -1"),
    "white": (white_avar, "N, slope -1/2"),
    "bias_instability": (bias_instability_avar, "B, slope 0"),
    "rate_random_walk": (rate_random_walk_avar, "K, slope +1/2"),
    "rate_ramp": (rate_ramp_avar, "R, slope +1"),
}
YLABEL = {"gyro": "Allan deviation [rad/s]", "accel": "Allan deviation [m/s²]"}


def plot_allan(table, noise: dict, path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = table.to_pandas() if hasattr(table, "to_pandas") else table
    # Fixed margins: the constrained layout cost 1 s a plot (a tight bbox of every log tick label).
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.1, top=0.88 if title else 0.93, wspace=0.18)
    for ax, sensor in zip(axes, ("gyro", "accel")):
        sub = df[df["sensor"] == sensor]
        for axis, color in COLORS.items():
            d = sub[sub["axis"] == axis]
            if d.empty:
                continue
            tau = d["tau_s"].to_numpy()
            ax.fill_between(tau, d["adev_lo"], d["adev_hi"], color=color, alpha=0.18, lw=0)
            ax.loglog(tau, d["adev"], color=color, lw=1.4, label=f"{axis}")
            terms = noise[sensor]["axes"][axis]
            total = np.zeros_like(tau)
            for name, (fn, label) in ASYMPTOTES.items():
                fit = terms[name]["fit"] or 0.0
                if fit <= 0:
                    continue
                var = fn(tau, fit)
                total += var
                if axis == "x":
                    ax.loglog(tau, np.sqrt(var), color="0.45", lw=0.8, ls=":")
                    i = int(np.argmin(np.abs(np.log(tau / np.sqrt(tau[0] * tau[-1])))))
                    ax.annotate(label, (tau[i], np.sqrt(var[i])), fontsize=7, color="0.35")
            ax.loglog(tau, np.sqrt(total), color=color, lw=0.9, ls="--")
        ax.set_xlabel("averaging time τ [s]")
        ax.set_ylabel(YLABEL[sensor])
        f = noise[sensor]["filter"]
        unit_n = "rad/s/√Hz" if sensor == "gyro" else "m/s²/√Hz"
        ax.set_title(f"{sensor}: N={f['white']:.3g} {unit_n}, B={f['bias_instability']:.3g}"
                     f"{'' if f['bias_instability_resolved'] else ' (bound)'}", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(title="axis (band: 68 % CI, dashed: fit, dotted: terms)", fontsize=8, title_fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
