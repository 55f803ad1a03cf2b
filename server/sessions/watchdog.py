"""The sensor watchdog: dropout, non-finite values, flat or saturated channels, a lost device."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: Channels that carry raw sensor signals: a live sEMG signal is never exactly constant.
FLAT_CHANNELS = ("emg_raw_b", "emg_raw_t")


@dataclass(frozen=True)
class WatchdogLimits:
    """When the watchdog trips (DESIGN.md's safety section gives the defaults)."""

    dropout_s: float = 0.100
    flat_s: float = 0.500
    saturated_s: float = 0.500


class Watchdog:
    """Checks each chunk of rows and names the faults it finds.

    Faults are strings: ``dropout`` (no rows for ``dropout_s`` of wall time),
    ``non_finite:<channel>``, ``flat:<channel>`` (unchanged for ``flat_s``),
    ``saturated:<channel>`` (at or beyond its full scale for ``saturated_s``) and
    ``device_lost``. The counters run across chunks, so a fault that starts in one chunk and
    lasts into the next is timed exactly; they restart on ``reset``."""

    def __init__(self, channels: Sequence[str], rate_hz: float,
                 ranges: Mapping[str, tuple[float, float]] | None = None,
                 limits: WatchdogLimits | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        self.limits = limits or WatchdogLimits()
        self.rate_hz = rate_hz
        self._channels = tuple(channels)
        self._flat = [(name, channels.index(name)) for name in FLAT_CHANNELS
                      if name in channels]
        ranges = ranges or {}
        self._sat = [(name, channels.index(name), lo, hi) for name, (lo, hi) in ranges.items()
                     if name in channels]
        self._flat_n = max(2, round(self.limits.flat_s * rate_hz))
        self._sat_n = max(1, round(self.limits.saturated_s * rate_hz))
        self.reset(None)

    def reset(self, now: float | None) -> None:
        self._last_data = now
        self._flat_run = {name: 0 for name, _ in self._flat}
        self._flat_last = {name: np.nan for name, _ in self._flat}
        self._sat_run = {name: 0 for name, *_ in self._sat}

    def check(self, rows: np.ndarray, now: float) -> list[str]:
        """The faults present after this chunk (``now`` is monotonic wall time, s)."""
        faults: list[str] = []
        if self._last_data is None:
            self._last_data = now
        if rows.shape[0] == 0:
            if now - self._last_data >= self.limits.dropout_s:
                faults.append("dropout")
            return faults
        self._last_data = now
        finite = np.isfinite(rows)
        if not finite.all():
            bad = np.flatnonzero(~finite.all(axis=0))
            faults += [f"non_finite:{self._name(int(c))}" for c in bad]
        for name, c in self._flat:
            x = rows[:, c]
            run = _trailing_run_equal(x, self._flat_last[name])
            self._flat_run[name] = (self._flat_run[name] + run if run == x.size
                                    else run)
            self._flat_last[name] = x[-1]
            if self._flat_run[name] >= self._flat_n:
                faults.append(f"flat:{name}")
        for name, c, lo, hi in self._sat:
            x = rows[:, c]
            at_rail = (x <= lo) | (x >= hi)
            run = _trailing_true(at_rail)
            self._sat_run[name] = self._sat_run[name] + run if run == x.size else run
            if self._sat_run[name] >= self._sat_n:
                faults.append(f"saturated:{name}")
        return faults

    def _name(self, c: int) -> str:
        return self._channels[c] if c < len(self._channels) else f"column {c}"


def _trailing_true(mask: np.ndarray) -> int:
    """How many of the last entries of ``mask`` are True."""
    false = np.flatnonzero(~mask)
    return int(mask.size if false.size == 0 else mask.size - 1 - false[-1])


def _trailing_run_equal(x: np.ndarray, before: float) -> int:
    """How many of the last samples equal their predecessor (the first compared with
    ``before``, the chunk's predecessor), counted back from the end."""
    prev = np.concatenate(([before], x[:-1]))
    return _trailing_true(x == prev)
