"""The paper's three tasks as minimum-jerk motor plans (Flash & Hogan 1985).

Each repetition is: rest, move (start -> end), hold, return (end -> start). The plan is
periodic, so a streaming device can ask for any span of samples; the paper's trials are the
first 30 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_device.model import DT, P_COSPHI, P_INTENT, P_OVB, P_OVT, P_REF, P_TEXT, P_WREF, PLAN

TRIAL_S = 30.0


@dataclass(frozen=True)
class Task:
    """A repeated elbow movement. Angles in degrees, phases as fractions of a repetition."""

    name: str
    reps: int  # repetitions in a 30 s trial
    phi_deg: float  # plane: 0 = vertical (gravity acts fully), 90 = horizontal
    start_deg: float
    end_deg: float
    load_nm: float  # external torque while moving out and holding (+ resists extension)
    rest: float = 0.15
    move: float = 0.35
    hold: float = 0.15
    back: float = 0.35

    @property
    def period_s(self) -> float:
        return TRIAL_S / self.reps


#: Vertical curl (5), horizontal can relocation on a table (6), push against a load (9).
TASKS: dict[str, Task] = {
    "vertical": Task("vertical", 5, 0.0, 20.0, 110.0, 0.0),
    "horizontal": Task("horizontal", 6, 90.0, 40.0, 100.0, 0.0),
    "push": Task("push", 9, 90.0, 110.0, 50.0, 2.0, rest=0.2, move=0.3, hold=0.2, back=0.3),
}

#: Threshold scenarios of the paper (%): both muscles' thresholds set to the same value.
SCENARIOS: dict[str, float] = {"sensitive": 10.0, "normal": 20.0, "resistant": 40.0}


def task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; tasks are {', '.join(TASKS)}") from None


def _min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * (1.0 - 2.0 * tau + tau * tau)
    return s, ds


def plan_rows(t: Task, k0: int, n: int) -> np.ndarray:
    """Plan rows (see model.PLAN) for absolute samples k0 .. k0 + n - 1."""
    out = np.zeros((n, len(PLAN)))
    time = (k0 + np.arange(n)) * DT
    period = t.period_s
    phase = np.mod(time, period) / period
    a, b = math.radians(t.start_deg), math.radians(t.end_deg)
    bounds = np.cumsum([t.rest, t.move, t.hold, t.back])
    ref = np.full(n, a)
    wref = np.zeros(n)
    intent = np.zeros(n)
    load = np.zeros(n)
    moving_out = (phase >= bounds[0]) & (phase < bounds[1])
    holding = (phase >= bounds[1]) & (phase < bounds[2])
    back = phase >= bounds[2]
    for mask, lo, frac, frm, to in ((moving_out, bounds[0], t.move, a, b),
                                    (back, bounds[2], t.back, b, a)):
        tau = np.clip((phase[mask] - lo) / frac, 0.0, 1.0)
        s, ds = _min_jerk(tau)
        ref[mask] = frm + (to - frm) * s
        wref[mask] = (to - frm) * ds / (frac * period)
        intent[mask] = 1.0
    ref[holding] = b
    load[moving_out | holding] = t.load_nm
    out[:, P_REF] = ref
    out[:, P_WREF] = wref
    out[:, P_TEXT] = load
    out[:, P_COSPHI] = math.cos(math.radians(t.phi_deg))
    out[:, P_OVB] = -1.0
    out[:, P_OVT] = -1.0
    out[:, P_INTENT] = intent
    return out


def rep_boundaries(t: Task, duration_s: float = TRIAL_S) -> list[float]:
    """Times (s) at which each repetition after the first begins."""
    return [i * t.period_s for i in range(1, round(duration_s / t.period_s))]
