"""The simulated device: sim_device's MyoPro 2 and virtual patient behind the Device interface."""

from __future__ import annotations

import math
import time

import numpy as np

from server.devices.base import CalibrationResult, Device, Progress
from sim_device.device import SimulatedDevice
from sim_device.model import CHANNELS, DT
from sim_device.params import ModelParams
from sim_device.patients import virtual_patient
from sim_device.settings import DeviceSettings
from sim_device.tasks import SCENARIOS, task

RATE_HZ = 1.0 / DT
#: The channels the simulated DAQ digitises, whose full scale is its input range.
DAQ_CHANNELS = ("pressure_b_v", "pressure_t_v")


def sim_sensor_ranges(params: ModelParams) -> dict[str, tuple[float, float]]:
    """The simulated device's full scales (V): the pads' DAQ input range."""
    r = float(params.daq_range_v)
    return dict.fromkeys(DAQ_CHANNELS, (-r, r))


def scenario_threshold(scenario: str) -> float:
    """The threshold (%) of one of the paper's scenarios (sim_device.tasks.SCENARIOS)."""
    try:
        return SCENARIOS[scenario]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {scenario!r}; scenarios are "
                         f"{', '.join(SCENARIOS)}") from None


class SimDevice(Device):
    """A virtual patient wearing the simulated MyoPro 2, one task repeated for ever.

    ``scenario`` sets both thresholds (it overrides the thresholds of ``settings``; pass
    ``scenario=None`` to keep them). ``virtual_patient_seed=None`` is the nominal patient of
    DESIGN.md's parameter table. ``noise_seed`` seeds the sEMG noise, so two devices built
    with the same arguments produce the same rows."""

    kind = "sim"
    channels = CHANNELS
    rate_hz = RATE_HZ

    def __init__(self, task_name: str = "vertical", scenario: str | None = "normal",
                 virtual_patient_seed: int | None = 0,
                 settings: DeviceSettings | None = None, *, noise_seed: int = 0,
                 realtime_calibration: bool = True) -> None:
        the_task = task(task_name)
        settings = settings if settings is not None else DeviceSettings()
        if not isinstance(settings, DeviceSettings):
            raise TypeError(f"settings must be a sim_device.settings.DeviceSettings, got "
                            f"{type(settings).__name__}")
        if scenario is not None:
            threshold = scenario_threshold(scenario)
            settings = settings.model_copy(update={"threshold_bicep": threshold,
                                                   "threshold_tricep": threshold})
        if virtual_patient_seed is None:
            params = ModelParams()
        elif isinstance(virtual_patient_seed, bool) or not isinstance(virtual_patient_seed,
                                                                      int):
            raise ValueError(f"virtual patient seed must be an integer >= 0 or None, got "
                             f"{virtual_patient_seed!r}")
        else:
            params = virtual_patient(virtual_patient_seed)
        self.task_name = the_task.name
        self.scenario = scenario
        self.virtual_patient_seed = virtual_patient_seed
        self.realtime_calibration = realtime_calibration
        self.sim = SimulatedDevice(the_task, params=params, settings=settings, seed=noise_seed)
        #: full scales the sensor watchdog calls saturation (server.sessions.watchdog)
        self.sensor_ranges = sim_sensor_ranges(params)

    def read(self, n: int) -> np.ndarray:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise TypeError(f"n must be an integer number of samples, got {n!r}")
        return self.sim.advance(int(n))

    def set_gains(self, gain_bicep: float, gain_tricep: float) -> None:
        self.sim.set_gains(gain_bicep, gain_tricep)

    def set_mode(self, mode: str) -> None:
        self.sim.set_mode(mode)

    def set_thresholds(self, bicep: float, tricep: float) -> None:
        self.sim.set_thresholds(bicep, tricep)

    def set_movement_type(self, movement: str) -> None:
        self.sim.set_movement_type(movement)

    def set_kp(self, k_p: float) -> None:
        """The speed factor of proportional and exponential movement, (deg/s) per %."""
        self.sim.set_kp(k_p)

    @property
    def gains(self) -> tuple[float, float]:
        return self.sim.gains

    @property
    def mode(self) -> str:
        return self.sim.mode

    @property
    def movement_type(self) -> str:
        return self.sim.movement_type

    @property
    def latched(self) -> str | None:
        return self.sim.latched

    @property
    def time_s(self) -> float:
        """Device time of the next row, s."""
        return self.sim.time_s

    def calibrate(self, progress: Progress | None = None, *, rest_s: float = 3.0,
                  mvc_s: float = 3.0) -> CalibrationResult:
        """The device's auto-calibration (rest, bicep MVC, tricep MVC, in standby).

        With ``realtime_calibration`` it takes as long as a person doing it: every 100 steps
        it waits until 0.1 s of wall-clock time has passed per 100 steps, so a session's
        progress bar and a clinician's instructions keep pace with the phases."""
        for name, v in (("rest_s", rest_s), ("mvc_s", mvc_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"calibration {name} must be a number of seconds, got {v!r}")
        steps = {"rest": int(rest_s * RATE_HZ), "bicep": int(mvc_s * RATE_HZ),
                 "tricep": int(mvc_s * RATE_HZ)}
        done_before = {"rest": 0, "bicep": steps["rest"], "tricep": steps["rest"] +
                       steps["bicep"]}
        start = time.monotonic()

        def paced(phase: str, fraction: float) -> None:
            if self.realtime_calibration:
                done = done_before[phase] + round(fraction * steps[phase])
                delay = start + done * DT - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if progress is not None:
                progress(phase, fraction)

        cal = self.sim.calibrate(rest_s=rest_s, mvc_s=mvc_s, progress=paced)
        return CalibrationResult(cal.env_max_b, cal.env_max_t, cal.theta_i, cal.width_i)
