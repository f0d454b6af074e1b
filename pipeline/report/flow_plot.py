"""flow_quality.png: tracks, inliers, residuals, the flow-vs-gyro disagreement and the flags over time,
drawn from flow.parquet alone."""

from __future__ import annotations

import numpy as np


def plot_flow_quality(df, path, title: str = "") -> None:
    """``df``: flow.parquet's columns (a DataFrame or a mapping of column names to arrays)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    df = {c: np.asarray(df[c]) for c in df}
    t = (df["t1_ns"] - df["t0_ns"][0]) * 1e-9
    ok = df["ok"].astype(bool)
    # Fixed margins, as the Allan plot's: the constrained layout was a third of this plot's 2.5 s
    # (a tight bbox of every log axis's tick labels), paid by every `flightfuse flow`.
    fig, ax = plt.subplots(4, 1, figsize=(12, 9), sharex=True)
    fig.subplots_adjust(left=0.07, right=0.99, bottom=0.06, top=0.95, hspace=0.12)
    ax[0].plot(t, df["tracks"], lw=0.8, label="tracks")
    ax[0].plot(t, df["inliers"], lw=0.8, label="inliers")
    ax[0].set_ylabel("count")
    ax[0].legend(fontsize=8)
    ax[1].semilogy(t, df["residual_px"], lw=0.6)
    ax[1].set_ylabel("fit residual [px]")
    sig = np.degrees(np.sqrt(np.maximum.reduce([df["cov_xx"], df["cov_yy"], df["cov_zz"]])))
    ax[2].semilogy(t, sig, lw=0.6, label="1-sigma (largest axis)")
    if "gyro_disagreement_deg" in df:
        ax[2].semilogy(t, df["gyro_disagreement_deg"], lw=0.6, alpha=0.7, label="|flow - gyro|")
    ax[2].set_ylabel("rotation [deg]")
    ax[2].legend(fontsize=8)
    for a in ax[1:3]:
        # Minor ticks on the log axes are a third of the drawing (a tick object each), for no reading.
        a.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    axial = df["axial_ok"].astype(bool) if "axial_ok" in df else np.zeros(ok.size, bool)
    ax[3].fill_between(t, 0, 1, where=~ok & ~axial, color="tab:red", alpha=0.5, step="mid", label="not ok")
    ax[3].fill_between(t, 0, 1, where=ok, color="tab:green", alpha=0.3, step="mid", label="ok")
    if axial.any():
        ax[3].fill_between(t, 0, 1, where=axial, color="tab:blue", alpha=0.4, step="mid",
                           label="zooming: about the optical axis only")
    ax[3].set_yticks([])
    ax[3].set_xlabel("time [s]")
    ax[3].legend(fontsize=8, loc="upper right")
    fig.suptitle(title or f"flow quality: {ok.mean() * 100:.0f} % of {len(ok)} frame pairs ok", fontsize=11)
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
