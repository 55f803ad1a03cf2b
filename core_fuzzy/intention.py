"""Human intention I_h from pre-gain sEMG envelopes (plain signal processing, no device).

``I_h = EMA_tau(σ((ê_d − ê_o − θ_I) / w))`` where ê are the envelopes normalized by their
calibrated maxima, before any gain, so the estimate does not depend on the gains being tuned;
θ_I and w come from a rest calibration. The same compiled step runs inside the simulator and
behind the Python class used for live devices.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: EMA time constant of the intention estimate.
DEFAULT_TAU_S = 0.1
#: Rest statistics -> threshold: mean plus this many standard deviations of ê_d − ê_o.
REST_SIGMAS = 4.0
#: Smallest sigmoid width, so a perfectly quiet rest does not make the estimate a step.
MIN_WIDTH = 0.01


@nb.njit(cache=True)
def intention_step(i_prev: float, e_d: float, e_o: float, theta: float, width: float,
                   alpha: float) -> float:
    """One sample of the estimate; alpha = dt / (tau + dt). Non-finite input holds it."""
    z = (e_d - e_o - theta) / width
    if not math.isfinite(z):
        return i_prev
    z = min(max(z, -60.0), 60.0)
    return i_prev + alpha * (1.0 / (1.0 + math.exp(-z)) - i_prev)


def ema_alpha(dt: float, tau: float = DEFAULT_TAU_S) -> float:
    if not (dt > 0 and tau > 0):
        raise ValueError(f"dt and tau must be positive, got dt={dt}, tau={tau}")
    return dt / (tau + dt)


def rest_threshold(diff_at_rest: np.ndarray) -> tuple[float, float]:
    """(θ_I, w) from ê_d − ê_o recorded at rest (either muscle order: absolute values)."""
    d = np.abs(np.asarray(diff_at_rest, dtype=np.float64))
    d = d[np.isfinite(d)]
    if d.size < 10:
        raise ValueError("rest calibration needs at least 10 finite samples")
    sd = float(d.std())
    width = max(sd, MIN_WIDTH)
    return float(d.mean()) + REST_SIGMAS * width, width


class IntentionEstimator:
    """Streaming I_h for a live device: feed normalized pre-gain envelopes sample by sample."""

    def __init__(self, theta: float, width: float, dt: float,
                 tau: float = DEFAULT_TAU_S) -> None:
        if not (math.isfinite(theta) and width > 0 and math.isfinite(width)):
            raise ValueError(f"theta must be finite and width positive, got {theta}, {width}")
        self.theta = theta
        self.width = width
        self.alpha = ema_alpha(dt, tau)
        self.value = 0.0

    def update(self, e_d: float, e_o: float) -> float:
        self.value = intention_step(self.value, e_d, e_o, self.theta, self.width, self.alpha)
        return self.value
