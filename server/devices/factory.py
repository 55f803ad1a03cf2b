"""The devices a session start request names, built from the request and the profile."""

from __future__ import annotations

from collections.abc import Callable

from server.devices.base import Device
from server.sessions.schemas import LslDeviceIn, SimDeviceIn
from sim_device.settings import TuningProfile

#: Builds the device a start request names (replaceable in tests, e.g. to inject faults).
DeviceFactory = Callable[[SimDeviceIn | LslDeviceIn, TuningProfile], Device]


def default_device_factory(spec: SimDeviceIn | LslDeviceIn, profile: TuningProfile) -> Device:
    if isinstance(spec, SimDeviceIn):
        from server.devices.sim import SimDevice
        return SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed, profile.device,
                         noise_seed=spec.virtual_patient_seed)
    from server.devices.lsl import LslDevice
    return LslDevice(spec.serial)
