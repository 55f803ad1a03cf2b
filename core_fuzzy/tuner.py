"""The gain tuner: applies f_Ed and f_Eo every tuning period to the bicep and tricep gains.

Each period (DESIGN.md, "The tuner"): the dominant muscle d is the one whose effort last
crossed its threshold (latched: the direction the device moves or last moved), o the other;
``ΔE = E_d − E_o``; ``G_d += f_Ed(I_h, G_d)`` and ``G_o += f_Eo(I_h, ΔE)``, both computed from
the gains before the step, each change limited to ``max_change`` when set, each gain clamped
to the tuner's band (default: the device range [0.2, 20]). A step with a non-finite input
leaves the gains unchanged and says so in its result.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from core_fuzzy.engine import Controller, compile_spec
from core_fuzzy.presets import f_Ed, f_Eo

Muscle = Literal["bicep", "tricep"]
MUSCLES: tuple[Muscle, Muscle] = ("bicep", "tricep")

#: The MyoPro 2's gain range (MyConfig allows 0.2 to 20; 10 is the device default).
GAIN_MIN = 0.2
GAIN_MAX = 20.0
GAIN_DEFAULT = 10.0


class TunerSettings(BaseModel):
    """Per-profile tuner settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: Annotated[bool, Strict()] = True
    period_s: Annotated[float, Strict(), Field(gt=0.0, le=10.0, allow_inf_nan=False)] = 0.1
    max_change: Annotated[float, Strict(), Field(gt=0.0, le=GAIN_MAX - GAIN_MIN,
                                                 allow_inf_nan=False)] | None = None
    # The band the tuner may move a gain in, inside the device range. With the paper's
    # Table II the opposing gain falls at every rest (still + co-contraction -> decrease);
    # a floor above 0.2 keeps the antagonist able to reach its threshold afterwards.
    gain_floor: Annotated[float, Strict(), Field(ge=GAIN_MIN, le=GAIN_MAX,
                                                 allow_inf_nan=False)] = GAIN_MIN
    gain_ceiling: Annotated[float, Strict(), Field(ge=GAIN_MIN, le=GAIN_MAX,
                                                   allow_inf_nan=False)] = GAIN_MAX

    @model_validator(mode="after")
    def _band(self) -> TunerSettings:
        if self.gain_floor >= self.gain_ceiling:
            raise ValueError(f"gain_floor ({self.gain_floor}) must be below gain_ceiling "
                             f"({self.gain_ceiling})")
        return self


@dataclass(frozen=True)
class TunerStep:
    """What one tuning period did."""

    gain_bicep: float
    gain_tricep: float
    dominant: Muscle
    delta_e: float  # E_d - E_o in % (nan when the inputs were not finite)
    change_dominant: float  # applied change of the dominant gain
    change_opposing: float  # applied change of the opposing gain
    applied: bool  # False when the step was skipped (disabled or bad input)
    fault: str | None = None


def clamp_gain(g: float) -> float:
    """A gain forced into the device range (non-finite values are refused, not clamped)."""
    if not math.isfinite(g):
        raise ValueError(f"gain must be a finite number, got {g!r}")
    return min(max(g, GAIN_MIN), GAIN_MAX)


class GainTuner:
    """Real-time bicep/tricep gain tuning with the paper's two controllers."""

    def __init__(self, f_ed: Controller | None = None, f_eo: Controller | None = None,
                 settings: TunerSettings | None = None, *, gain_bicep: float = GAIN_DEFAULT,
                 gain_tricep: float = GAIN_DEFAULT) -> None:
        self.f_ed = f_ed if f_ed is not None else compile_spec(f_Ed())
        self.f_eo = f_eo if f_eo is not None else compile_spec(f_Eo())
        for c, what in ((self.f_ed, "f_Ed"), (self.f_eo, "f_Eo")):
            if len(c.input_names) != 2:
                raise ValueError(f"{what} must take two inputs, {c.name!r} takes "
                                 f"{len(c.input_names)} ({', '.join(c.input_names)})")
        self.settings = settings if settings is not None else TunerSettings()
        self._gains: dict[Muscle, float] = {"bicep": clamp_gain(gain_bicep),
                                            "tricep": clamp_gain(gain_tricep)}
        self._latched: Muscle | None = None
        self.faults = 0

    @property
    def gains(self) -> tuple[float, float]:
        """(bicep, tricep)."""
        return self._gains["bicep"], self._gains["tricep"]

    @property
    def dominant(self) -> Muscle | None:
        """The latched dominant muscle, None before the first threshold crossing."""
        return self._latched

    def set_gains(self, gain_bicep: float, gain_tricep: float) -> None:
        """Set both gains (clamped to the device range), e.g. a clinician's manual change."""
        self._gains = {"bicep": clamp_gain(gain_bicep), "tricep": clamp_gain(gain_tricep)}

    def _limit(self, change: float) -> float:
        m = self.settings.max_change
        return change if m is None else min(max(change, -m), m)

    def _tuned(self, gain: float, change: float) -> float:
        """gain + change, kept in the tuner's band; a gain already outside the band (set by
        hand) is only ever moved toward it."""
        lo, hi = self.settings.gain_floor, self.settings.gain_ceiling
        new = gain + self._limit(change)
        new = max(new, min(lo, max(gain, new)))
        new = min(new, max(hi, min(gain, new)))
        return clamp_gain(new)

    def step(self, i_h: float, effort_bicep: float, effort_tricep: float,
             active: Muscle | None = None) -> TunerStep:
        """One tuning period.

        ``active`` is the muscle whose effort crossed its threshold now (the device is moving
        in its direction), or None; the tuner latches it. Before any crossing, the muscle
        with the larger effort is taken as dominant (not latched).
        """
        if active is not None and active not in MUSCLES:
            raise ValueError(f"active must be 'bicep', 'tricep' or None, got {active!r}")
        if active is not None:
            self._latched = active
        efforts = {"bicep": effort_bicep, "tricep": effort_tricep}
        bad = [name for name, v in (("I_h", i_h), ("effort_bicep", effort_bicep),
                                    ("effort_tricep", effort_tricep))
               if not isinstance(v, numbers.Real) or not math.isfinite(v)]
        d: Muscle = self._latched or ("tricep" if _gt(effort_tricep, effort_bicep) else "bicep")
        o: Muscle = "tricep" if d == "bicep" else "bicep"
        if bad:
            self.faults += 1
            return TunerStep(*self.gains, dominant=d, delta_e=math.nan, change_dominant=0.0,
                             change_opposing=0.0, applied=False,
                             fault="non-finite input: " + ", ".join(
                                 f"{n}={v!r}" for n, v in (("I_h", i_h),
                                                           ("effort_bicep", effort_bicep),
                                                           ("effort_tricep", effort_tricep))
                                 if n in bad) + "; gains unchanged")
        delta_e = min(max(float(efforts[d]) - float(efforts[o]), -100.0), 100.0)
        if not self.settings.enabled:
            return TunerStep(*self.gains, dominant=d, delta_e=delta_e, change_dominant=0.0,
                             change_opposing=0.0, applied=False)
        g_d, g_o = self._gains[d], self._gains[o]
        new_d = self._tuned(g_d, self.f_ed.evaluate(float(i_h), g_d))
        new_o = self._tuned(g_o, self.f_eo.evaluate(float(i_h), delta_e))
        self._gains[d], self._gains[o] = new_d, new_o
        return TunerStep(*self.gains, dominant=d, delta_e=delta_e, change_dominant=new_d - g_d,
                         change_opposing=new_o - g_o, applied=True)


def _gt(a: float, b: float) -> bool:
    try:
        return a > b
    except TypeError:
        return False
