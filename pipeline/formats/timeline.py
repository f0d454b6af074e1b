"""Which clock to trust per topic, and a clean, sorted time series from what was recorded.

Header stamps (sensor time) are used by default. They are unusable when zero or running backwards;
and header stamps of different topics may sit on different clocks (sim time on one, wall clock on
another, 1.7e12 ms apart). Then log time (when the recorder received the message, a clock shared by
every topic) is used instead, and the choice and its reason are reported.
"""

from __future__ import annotations

import numpy as np

SAME_CLOCK_NS = 1_000_000_000  # header - log offsets further apart than this are different clocks


def _header_health(stamps: np.ndarray, logs: np.ndarray) -> tuple[bool, int, str]:
    n = stamps.size
    if n == 0:
        return False, 0, "no messages"
    zero = stamps == 0
    if zero.mean() >= 0.01:
        return False, 0, f"{int(zero.sum())} of {n} header stamps are zero"
    nz = stamps[~zero]
    backward = np.count_nonzero(np.diff(nz) < 0)
    if nz.size > 1 and backward / (nz.size - 1) >= 0.01:
        return False, 0, f"header stamps go backwards {backward} times in {n} messages"
    offset = int(np.median(nz - logs[~zero]))
    return True, offset, "header stamps"


def choose_clocks(inputs: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, tuple[str, int, str]]:
    """``{topic role: (stamps, log times)}`` -> ``{role: (clock, offset_ns, why)}``.

    ``clock`` is ``"header"`` or ``"log"``; for header clocks ``offset_ns`` (median header - log) fills in
    the odd zero stamp.
    """
    health = {k: _header_health(np.asarray(s), np.asarray(lg)) for k, (s, lg) in inputs.items()}
    usable = {k: h for k, h in health.items() if h[0]}
    if usable and len(usable) == len(health):
        offs = [h[1] for h in usable.values()]
        if max(offs) - min(offs) <= SAME_CLOCK_NS:
            return {k: ("header", h[1], "header stamps, on one clock across topics") for k, h in health.items()}
    out = {}
    for k, h in health.items():
        if h[0] and abs(h[1]) <= SAME_CLOCK_NS:
            out[k] = ("header", h[1], "header stamps, within 1 s of log time")
        elif h[0]:
            out[k] = ("log", 0, f"header stamps are {h[1] * 1e-9:.3g} s from log time and other topics' clocks "
                                "differ: log time, shared by all topics")
        else:
            out[k] = ("log", 0, f"{h[2]}: log time")
    return out


def clean_series(stamps: np.ndarray, logs: np.ndarray, values: np.ndarray,
                 clock: tuple[str, int, str]) -> tuple[np.ndarray, np.ndarray, dict]:
    """Times on the chosen clock, sorted, duplicates removed; with counts of what was wrong."""
    stamps = np.asarray(stamps, dtype=np.int64)
    logs = np.asarray(logs, dtype=np.int64)
    zero = int(np.count_nonzero(stamps == 0))
    if clock[0] == "header":
        t = np.where(stamps == 0, logs + clock[1], stamps)
    else:
        t = logs.copy()
    out_of_order = int(np.count_nonzero(np.diff(t) < 0))
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    dup = np.zeros(t.shape, dtype=bool)
    dup[1:] = t[1:] == t[:-1]
    duplicates = int(dup.sum())
    t, values = t[~dup], values[~dup]
    stats: dict = {"count": int(t.size), "out_of_order": out_of_order, "duplicates": duplicates, "zero_stamps": zero}
    if t.size > 1:
        dt = np.diff(t)
        nominal = float(np.median(dt))
        gap = dt > 1.5 * nominal
        stats.update({
            "rate_hz": 1e9 / nominal,
            "gaps": int(gap.sum()),
            "dropped": int(np.sum(np.round(dt[gap] / nominal) - 1)) if gap.any() else 0,
            "largest_gap_s": float(dt.max() * 1e-9),
            "jitter_std_ns": float(np.std(dt[~gap])) if (~gap).any() else 0.0,
        })
    stats["span_ns"] = [int(t[0]), int(t[-1])] if t.size else None
    return t, values, stats
