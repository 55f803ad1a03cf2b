"""Telemetry frames (DESIGN.md's fields) from device rows, for any device's channel set."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim_device.device import FRAME_NUMERIC, frame_status


class FrameBuilder:
    """Turns one row of a device's channels into a JSON-ready telemetry frame.

    Fields the device does not have are None; so are non-finite values (JSON has no NaN),
    which the watchdog reports as faults."""

    def __init__(self, channels: Sequence[str]) -> None:
        index = {name: i for i, name in enumerate(channels)}
        self._numeric = [(name, index.get(name)) for name in FRAME_NUMERIC]
        self._dominant = index.get("dominant")
        self._moving = index.get("moving")

    def __call__(self, row: np.ndarray, *, mode: str, movement_type: str,
                 faults: Sequence[str] = (), calibrating: bool = False) -> dict[str, object]:
        frame: dict[str, object] = {}
        for name, c in self._numeric:
            v = None if c is None else float(row[c])
            frame[name] = v if v is not None and math.isfinite(v) else None
        dom = float(row[self._dominant]) if self._dominant is not None else 0.0
        frame["dominant"] = "bicep" if dom > 0 else "tricep" if dom < 0 else None
        moving = float(row[self._moving]) if self._moving is not None else 0.0
        frame["mode"] = mode
        frame["movement_type"] = movement_type
        frame["status"] = frame_status(mode, moving, faults, calibrating)
        frame["faults"] = list(faults)
        return frame
