"""Virtual patients: reproducible parameter sets drawn from a seed within documented ranges.

Ranges (uniform unless noted) are assumptions for adults with a weakened arm fitted with a
MyoPro; see docs/simulation.md for their sources and reasoning.
"""

from __future__ import annotations

import numpy as np

from sim_device.params import ModelParams

#: name -> (low, high): the ranges patients are drawn from.
RANGES: dict[str, tuple[float, float]] = {
    "strength": (6.0, 20.0),  # N·m per muscle group (weakened to near-normal)
    "c_0": (0.02, 0.03),  # resting co-contraction (DESIGN.md)
    "rho": (0.05, 0.12),  # co-contraction per unit drive (DESIGN.md)
    "tremor_amp": (0.0, 0.3),  # N·m
    "emg_noise_floor": (0.005, 0.03),  # fraction of MVC
    "arm_mass": (1.2, 1.9),  # kg, forearm + hand; length and inertia scale with it
    "k_c": (2000.0, 4500.0),  # N/m cuff stiffness (strap tightness, soft tissue)
    "f_pre": (2.0, 10.0),  # N FSR preload (DESIGN.md)
    "delay_s": (0.05, 0.08),  # s feedback delay
    "K_0": (6.0, 10.0),  # N·m/rad baseline stiffness
    "gravity_ff": (0.5, 0.9),  # share of arm weight anticipated
}


def virtual_patient(seed: int, base: ModelParams | None = None) -> ModelParams:
    """The patient drawn from ``seed`` (the same seed always gives the same patient)."""
    if seed < 0:
        raise ValueError(f"patient seed must be >= 0, got {seed}")
    base = base if base is not None else ModelParams()
    rng = np.random.default_rng([seed, 0x9A71E])
    draw = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in RANGES.items()}
    scale = draw.pop("arm_mass") / base.m_h
    # Geometric similarity: length ~ mass^(1/3), inertia ~ mass * length^2.
    length = base.l_h * scale ** (1.0 / 3.0)
    inertia = base.J_h * scale * (scale ** (1.0 / 3.0)) ** 2
    return ModelParams.model_validate({**base.model_dump(), **draw, "m_h": base.m_h * scale,
                                       "l_h": length, "J_h": inertia})
