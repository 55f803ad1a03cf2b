"""The one interface every device (simulated or live over LSL) offers to a session."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

#: Progress of a calibration: (phase, fraction of that phase done in [0, 1]). Phases are
#: "rest", "bicep" and "tricep", in that order.
Progress = Callable[[str, float], None]


class DeviceLost(Exception):
    """The device is gone (its LSL stream vanished, its process died): the session must
    put it in standby and log a fault."""


@dataclass(frozen=True)
class CalibrationResult:
    """What a calibration measured: envelope maxima and the intention threshold."""

    env_max_b: float
    env_max_t: float
    theta_i: float
    width_i: float


class Device(ABC):
    """A MyoPro-like device as a session sees it.

    ``read(n)`` is called by the session loop once per chunk (n samples at ``rate_hz``
    are due). A simulated device computes exactly n rows; a live device returns the rows
    that arrived since the last call (possibly none, possibly more than n) without
    blocking. Each row has ``len(channels)`` float64 values named by ``channels``, which
    always include ``t`` (device time, s) and as many of DESIGN.md's numeric telemetry
    fields as the device has (``sim_device.device.FRAME_NUMERIC``), plus ``dominant`` and
    ``moving`` when known. Commands take effect from the next row on."""

    kind: str
    channels: tuple[str, ...]
    rate_hz: float
    #: Full scale (low, high) of the channels that have one: a channel that stays at or
    #: beyond it for the watchdog's ``saturated_s`` puts the session in standby.
    sensor_ranges: Mapping[str, tuple[float, float]] = MappingProxyType({})

    @abstractmethod
    def read(self, n: int) -> np.ndarray:
        """New rows, shape (k, len(channels)); raises DeviceLost when the device is gone."""

    @abstractmethod
    def set_gains(self, gain_bicep: float, gain_tricep: float) -> None: ...

    @abstractmethod
    def set_mode(self, mode: str) -> None: ...

    @abstractmethod
    def set_thresholds(self, bicep: float, tricep: float) -> None: ...

    @abstractmethod
    def set_movement_type(self, movement: str) -> None: ...

    @property
    @abstractmethod
    def mode(self) -> str: ...

    @property
    @abstractmethod
    def movement_type(self) -> str: ...

    @property
    @abstractmethod
    def latched(self) -> str | None:
        """"bicep", "tricep" or None: the muscle that last crossed its threshold."""

    @abstractmethod
    def calibrate(self, progress: Progress | None = None) -> CalibrationResult:
        """Rest, then maximum bicep and tricep contraction, with the device in standby;
        blocks until done (in real time for a live device)."""

    def close(self) -> None:  # noqa: B027 - most devices hold nothing
        """Release what the device holds (streams, threads)."""
