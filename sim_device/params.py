"""Model parameters of the simulated MyoPro 2, wearer and sensors, with DESIGN.md defaults.

One pydantic model holds every number the compiled model reads; ``pack`` turns it into a
NumPy record whose fields carry the same names, so the equations in ``model.py`` read
``p.k_c`` and there is no second list of parameters to keep in step.
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

Pos = Annotated[float, Strict(), Field(gt=0.0, allow_inf_nan=False)]
NonNeg = Annotated[float, Strict(), Field(ge=0.0, allow_inf_nan=False)]
Fraction01 = Annotated[float, Strict(), Field(ge=0.0, le=1.0, allow_inf_nan=False)]
Real = Annotated[float, Strict(), Field(allow_inf_nan=False)]


class ModelParams(BaseModel):
    """Every parameter of the model. Units: SI, angles in degrees where the name says so."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # forearm + hand (Winter, Biomechanics and Motor Control of Human Movement, 4th ed.:
    # forearm+hand 2.2 % of body mass, COM ~0.68 of its length from the elbow)
    m_h: Pos = 1.53
    l_h: Pos = 0.18
    J_h: Pos = 0.071
    b_h: NonNeg = 0.5
    # orthosis shell (forearm brace + motor side)
    m_o: Pos = 0.8
    l_o: Pos = 0.12
    J_o: Pos = 0.10
    # cuff coupling the shell to the forearm
    k_c: Pos = 3000.0
    b_c: NonNeg = 30.0
    r_c: Pos = 0.15
    # elbow range and the end stops that enforce it
    theta_min_deg: Real = 0.0
    theta_max_deg: Real = 130.0
    k_stop: Pos = 400.0
    b_stop: NonNeg = 4.0
    # motor and velocity servo (PI with anti-windup)
    tau_max: Pos = 8.0
    omega_max_dps: Pos = 90.0
    K_pv: Pos = 5.0
    K_iv: NonNeg = 200.0
    # device decision: proportional gain k_p in (deg/s) per % of ΔE, constant speed S_c
    k_p: Pos = 1.5
    speed_const_dps: Pos = 45.0
    # human motor control
    K_0: Pos = 8.0
    K_tau: NonNeg = 2.0  # stiffness added per N·m of background torque (per rad)
    B_h: NonNeg = 0.7
    delay_s: Annotated[float, Strict(), Field(ge=0.0, le=0.25, allow_inf_nan=False)] = 0.06
    K_i: NonNeg = 10.0
    tau_z: Pos = 0.8
    tau_act_up: Pos = 0.010
    tau_act_down: Pos = 0.040
    strength: Pos = 12.0  # maximal isometric elbow torque per muscle group, N·m
    c_0: Fraction01 = 0.025  # resting co-contraction (activation)
    rho: Fraction01 = 0.08  # co-contraction per unit of normalized drive
    tremor_amp: NonNeg = 0.0  # N·m, 8-12 Hz physiological/pathological tremor
    tremor_hz: Pos = 9.0
    gravity_ff: Fraction01 = 0.7  # share of the arm's own weight the person anticipates
    # sEMG and envelope
    emg_noise_floor: Fraction01 = 0.01  # fraction of MVC amplitude
    emg_crosstalk: Fraction01 = 0.1
    emg_band_lo_hz: Pos = 20.0
    emg_band_hi_hz: Pos = 450.0
    envelope_hz: Pos = 3.0
    # FSR pads (Interlink-style power law, MD30-60 class sensor) read through a divider
    f_pre: NonNeg = 5.0
    fsr_k: Pos = 150.0  # kΩ at 1 N
    fsr_alpha: Pos = 0.9  # R = fsr_k * F^-alpha
    fsr_r_open: Pos = 10_000.0  # kΩ with no load
    fsr_f_sat: Pos = 300.0  # N beyond which the sensor no longer responds
    fsr_tau_s: Pos = 0.005
    divider_r_kohm: Pos = 10.0
    supply_v: Pos = 3.0  # two AA cells
    daq_range_v: Pos = 10.0
    daq_bits: Annotated[int, Strict(), Field(ge=8, le=24)] = 11
    # encoder
    encoder_counts: Annotated[int, Strict(), Field(ge=64, le=1 << 20)] = 4096
    # gravity and task geometry
    g: Pos = 9.81

    @model_validator(mode="after")
    def _consistent(self) -> ModelParams:
        if not self.theta_min_deg < self.theta_max_deg:
            raise ValueError(f"theta_min_deg ({self.theta_min_deg}) must be below "
                             f"theta_max_deg ({self.theta_max_deg})")
        if not self.emg_band_lo_hz < self.emg_band_hi_hz < 500.0:
            raise ValueError("need emg_band_lo_hz < emg_band_hi_hz < 500 Hz (the Nyquist "
                             f"frequency at 1 kHz), got {self.emg_band_lo_hz}, "
                             f"{self.emg_band_hi_hz}")
        if self.envelope_hz >= 50.0:
            raise ValueError(f"envelope_hz {self.envelope_hz} is not a low-pass envelope "
                             "(use < 50 Hz)")
        # Semi-implicit Euler at 1 ms is stable while dt * ω_n stays well below 2; keep a
        # margin for the stiffest coupling (cuff, end stops) on the lightest body.
        j_min = min(self.J_h, self.J_o)
        for what, stiffness in (("cuff k_c r_c^2", self.k_c * self.r_c ** 2),
                                ("end stop k_stop", self.k_stop)):
            omega_n = math.sqrt(stiffness / j_min)
            if omega_n * 1e-3 > 0.5:
                raise ValueError(
                    f"{what} = {stiffness:.4g} N·m/rad on an inertia of {j_min:.4g} kg·m² "
                    f"oscillates at {omega_n:.4g} rad/s: too fast for the 1 kHz integration "
                    "(needs < 500 rad/s); lower the stiffness or raise the inertia")
        return self


def record_dtype() -> np.dtype:
    """The record layout the compiled model reads (float64 for every field)."""
    return np.dtype([(name, np.float64) for name in ModelParams.model_fields])


def pack(params: ModelParams) -> np.ndarray:
    """A one-element record array of ``params`` (index [0] for the record)."""
    rec = np.zeros(1, dtype=record_dtype())
    for name in ModelParams.model_fields:
        rec[name] = float(getattr(params, name))
    return rec
