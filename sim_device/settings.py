"""Device settings a clinician sets in MyConfig, and the tuning profile that bundles them
with the two controllers and the tuner settings (what a profile version stores)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from core_fuzzy.presets import f_Ed, f_Eo
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.tuner import GAIN_DEFAULT, GAIN_MAX, GAIN_MIN, TunerSettings

Mode = Literal["standby", "bicep", "tricep", "dual"]
Movement = Literal["constant", "proportional", "exponential"]
Gain = Annotated[float, Strict(), Field(ge=GAIN_MIN, le=GAIN_MAX, allow_inf_nan=False)]
Threshold = Annotated[float, Strict(), Field(ge=1.0, le=100.0, allow_inf_nan=False)]
KpSetting = Annotated[float, Strict(), Field(gt=0.0, le=10.0, allow_inf_nan=False)]


class DeviceSettings(BaseModel):
    """MyoPro 2 settings: mode, movement type, thresholds (% effort), gains, k_p."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Mode = "dual"
    movement_type: Movement = "proportional"
    threshold_bicep: Threshold = 20.0
    threshold_tricep: Threshold = 20.0
    gain_bicep: Gain = GAIN_DEFAULT
    gain_tricep: Gain = GAIN_DEFAULT
    k_p: KpSetting = 1.5


class Controllers(BaseModel):
    """The two tuners: f_Ed(I_h, G_d) and f_Eo(I_h, ΔE), each with two inputs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    f_Ed: ControllerSpec = Field(default_factory=f_Ed)
    f_Eo: ControllerSpec = Field(default_factory=f_Eo)

    @model_validator(mode="after")
    def _two_inputs(self) -> Controllers:
        for name in ("f_Ed", "f_Eo"):
            spec: ControllerSpec = getattr(self, name)
            if len(spec.inputs) != 2:
                raise ValueError(f"{name} must have two inputs (I_h and "
                                 f"{'G_d' if name == 'f_Ed' else 'ΔE'}), it has "
                                 f"{len(spec.inputs)}")
        return self


class TuningProfile(BaseModel):
    """Everything that decides how the device behaves for one patient."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    controllers: Controllers = Field(default_factory=Controllers)
    device: DeviceSettings = Field(default_factory=DeviceSettings)
    tuner: TunerSettings = Field(default_factory=TunerSettings)
