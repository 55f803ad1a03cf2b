"""Session request and response schemas (strict: no coercion, no unknown fields)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from server.core.schemas import BodyId, Out, StrictIn, text, trimmed
from server.sessions.models import STATUSES
from sim_device.settings import Gain, Mode, Movement, Threshold

Task = Literal["vertical", "horizontal", "push"]
Scenario = Literal["sensitive", "normal", "resistant"]
Seed = Annotated[int, Field(ge=0, le=2_147_483_647)]
Serial = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+$")]
Status = Literal[STATUSES]  # type: ignore[valid-type]


class SimDeviceIn(StrictIn):
    """A virtual patient wearing the simulated MyoPro 2, repeating one of the paper's tasks.
    The scenario sets both thresholds (sensitive 10 %, normal 20 %, resistant 40 %); without
    one the profile's thresholds apply."""

    kind: Literal["sim"]
    task: Task = "vertical"
    scenario: Scenario | None = None
    virtual_patient_seed: Seed = 0


class LslDeviceIn(StrictIn):
    """A live device publishing itself over Lab Streaming Layer on this machine."""

    kind: Literal["lsl"]
    serial: Serial


DeviceIn = Annotated[SimDeviceIn | LslDeviceIn, Field(discriminator="kind")]


class SessionStart(StrictIn):
    """Start a session for a patient on one of their profile versions (default: the active
    one) with a device; ``tuner`` turns the fuzzy gain tuner on from the start."""

    patient_id: BodyId
    profile_version: Annotated[int, Field(ge=1, le=2_147_483_647)] | None = None
    device: DeviceIn
    tuner: bool = True

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"patient_id": 1, "device": {"kind": "sim", "task": "vertical", "scenario": "normal",
                                     "virtual_patient_seed": 7}, "tuner": True},
        {"patient_id": 1, "profile_version": 2, "device": {"kind": "lsl", "serial": "MP2-0042"},
         "tuner": False}]}}


class SettingsPatch(StrictIn):
    """Change settings of a running session; each change is validated, applied within one
    device chunk (10 ms) and audited."""

    mode: Mode | None = None
    movement_type: Movement | None = None
    threshold_bicep: Threshold | None = None
    threshold_tricep: Threshold | None = None
    gain_bicep: Gain | None = None
    gain_tricep: Gain | None = None
    tuner: bool | None = None
    reason: text(500) = ""  # type: ignore[valid-type]

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"gain_bicep": 12.5, "reason": "bicep felt sluggish"}, {"tuner": False},
        {"mode": "standby"}]}}

    @model_validator(mode="after")
    def _something(self) -> SettingsPatch:
        if not self.changes():
            raise ValueError("name at least one setting to change")
        return self

    def changes(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump(exclude={"reason"}).items() if v is not None}


class MarkerIn(StrictIn):
    """A marker on the recording (shown on the plots, an annotation in the EDF+ export)."""

    label: trimmed(1, 80)  # type: ignore[valid-type]
    note: text(1000) = ""  # type: ignore[valid-type]

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"label": "cup lifted"}]}}


class LiveOut(Out):
    """The state of a running session's device loop."""

    mode: str
    movement_type: str
    gain_bicep: float
    gain_tricep: float
    threshold_bicep: float
    threshold_tricep: float
    tuner_enabled: bool
    tuner_available: bool
    standby_reason: str | None = Field(description="estop, fault or settings; null when "
                                                   "running")
    faults: list[str]
    calibration: dict[str, Any] | None
    t: float = Field(description="device time of the latest sample, s")
    timing: dict[str, Any] = Field(
        description="realtime (the loop runs under SCHED_RR), chunks, late (> 5 ms after "
                    "their deadline), resyncs, max_late_ms (since the start), loop_busy_s, "
                    "recording_cpu_s, recent_late ([monotonic s, ms] of the last 256 late "
                    "chunks), lateness_hist (chunks per lateness bucket, upper edges in "
                    "lateness_edges_ms)")
    recording_error: str | None = Field(description="set when the recording lost data or "
                                                    "cannot be written; the session runs on")
    frame: dict[str, Any] | None = Field(description="the latest telemetry frame")


class SessionOut(Out):
    id: int
    patient_id: int
    profile_version: int
    device_kind: str
    device: dict[str, Any]
    tuner: bool = Field(description="the tuner was requested at start")
    status: str = Field(description="running, standby, stopped, interrupted or failed")
    channels: list[str]
    rate_hz: float
    started_at: datetime
    ended_at: datetime | None
    end_reason: str
    live: LiveOut | None = None


class MarkerOut(Out):
    t: float = Field(description="device time of the marker, s")
    label: str


class DeviceInfoOut(Out):
    serial: str
    name: str
    channels: list[str]
    rate_hz: float
    hostname: str
