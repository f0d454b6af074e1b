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


class StreamingCleaner:
    """:func:`clean_series` over a series too long for memory, block by block, with the same result.

    Pass 1 (:meth:`scan`, every block in recorded order) counts what :func:`clean_series` counts and
    keeps per block the smallest time; pass 2 (:meth:`clean`, the blocks again) sorts each block with
    the rows carried over from the previous ones and emits every row earlier than the smallest time
    of all later blocks, so a row is emitted only when nothing still to come can precede it. With a
    log recorded in order the carry is a few rows; messages that arrive late (a recorder's buffer)
    stay in it only until the block they belong to has passed. Duplicates (equal times) are dropped
    across block boundaries too. The nominal interval is the median of the per-block medians (the
    exact global median would need every interval at once); gaps, dropped samples and the jitter are
    counted against it in pass 2.
    """

    def __init__(self, clock: tuple[str, int, str]) -> None:
        self.clock = clock
        self.block_min: list[int] = []
        self.block_dt_median: list[float] = []
        self.zero = 0
        self.out_of_order = 0
        self.count_in = 0
        self._last_in: int | None = None
        self._sufmin: np.ndarray | None = None

    def times(self, stamps: np.ndarray, logs: np.ndarray) -> np.ndarray:
        stamps = np.asarray(stamps, dtype=np.int64)
        logs = np.asarray(logs, dtype=np.int64)
        if self.clock[0] == "header":
            return np.where(stamps == 0, logs + self.clock[1], stamps)
        return logs.copy()

    def scan(self, stamps: np.ndarray, logs: np.ndarray) -> None:
        t = self.times(stamps, logs)
        if t.size == 0:
            self.block_min.append(np.iinfo(np.int64).max)
            return
        self.zero += int(np.count_nonzero(np.asarray(stamps) == 0))
        self.out_of_order += int(np.count_nonzero(np.diff(t) < 0))
        with_prev = t if self._last_in is None else np.concatenate([[self._last_in], t])
        if self._last_in is not None and t[0] < self._last_in:
            self.out_of_order += 1
        self._last_in = int(t[-1])
        self.count_in += t.size
        self.block_min.append(int(t.min()))
        if with_prev.size > 1:
            self.block_dt_median.append(float(np.median(np.diff(np.sort(with_prev)))))

    def clean(self, blocks):
        """Yield (t, values) in time order, duplicates removed; ``blocks`` in the order scanned."""
        mins = np.asarray(self.block_min, dtype=np.int64)
        # Smallest time of every later block (int64 max after the last).
        suf = np.full(mins.size, np.iinfo(np.int64).max, dtype=np.int64)
        if mins.size > 1:
            suf[:-1] = np.minimum.accumulate(mins[::-1])[::-1][1:]
        self.nominal = float(np.median(self.block_dt_median)) if self.block_dt_median else 0.0
        self.duplicates = 0
        self.count = 0
        self.gaps = 0
        self.dropped = 0
        self.largest_gap = 0
        jit_n, jit_s, jit_s2 = 0, 0.0, 0.0
        self.first_t = self.last_t = None
        carry_t = np.zeros(0, np.int64)
        carry_v = None
        for k, (stamps, logs, values) in enumerate(blocks):
            t = self.times(stamps, logs)
            v = np.asarray(values)
            if carry_v is not None and carry_t.size:
                t = np.concatenate([carry_t, t])
                v = np.concatenate([carry_v, v])
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
            emit = t < suf[k]
            carry_t, carry_v = t[~emit], v[~emit]
            t, v = t[emit], v[emit]
            if t.size == 0:
                continue
            dup = np.zeros(t.size, dtype=bool)
            dup[1:] = t[1:] == t[:-1]
            if self.last_t is not None:
                dup[0] = t[0] == self.last_t
            self.duplicates += int(dup.sum())
            t, v = t[~dup], v[~dup]
            if t.size == 0:
                continue
            dt = np.diff(t) if self.last_t is None else np.diff(np.concatenate([[self.last_t], t]))
            if dt.size and self.nominal > 0:
                gap = dt > 1.5 * self.nominal
                self.gaps += int(gap.sum())
                self.dropped += int(np.sum(np.round(dt[gap] / self.nominal) - 1)) if gap.any() else 0
                self.largest_gap = max(self.largest_gap, int(dt.max()))
                ok = dt[~gap].astype(np.float64)
                jit_n, jit_s, jit_s2 = jit_n + ok.size, jit_s + ok.sum(), jit_s2 + (ok * ok).sum()
            self.first_t = int(t[0]) if self.first_t is None else self.first_t
            self.last_t = int(t[-1])
            self.count += t.size
            yield t, v
        self.jitter = float(np.sqrt(max(jit_s2 / jit_n - (jit_s / jit_n) ** 2, 0.0))) if jit_n else 0.0

    def stats(self) -> dict:
        """The same fields as :func:`clean_series`'s (after :meth:`clean` has been consumed)."""
        stats: dict = {"count": self.count, "out_of_order": self.out_of_order, "duplicates": self.duplicates,
                       "zero_stamps": self.zero}
        if self.count > 1 and self.nominal > 0:
            stats.update({"rate_hz": 1e9 / self.nominal, "gaps": self.gaps, "dropped": self.dropped,
                          "largest_gap_s": float(self.largest_gap * 1e-9), "jitter_std_ns": self.jitter})
        stats["span_ns"] = [self.first_t, self.last_t] if self.count else None
        return stats
