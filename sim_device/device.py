"""A simulated MyoPro 2 worn by a virtual patient, advancing in chunks like a live device.

Between chunks the caller may change gains, thresholds, mode, movement type and k_p; each
chunk returns one telemetry row per 1 ms step (columns: ``model.CHANNELS``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import TypeAdapter, ValidationError
from scipy import signal

from core_fuzzy.intention import ema_alpha, rest_threshold
from core_fuzzy.tuner import Muscle, clamp_gain
from sim_device import model as M
from sim_device.params import ModelParams, pack
from sim_device.settings import DeviceSettings, KpSetting, Threshold
from sim_device.tasks import Task, plan_rows, task

FS = 1.0 / M.DT
# The setters accept exactly what DeviceSettings accepts.
_THRESHOLD = TypeAdapter(Threshold)
_KP = TypeAdapter(KpSetting)


@dataclass(frozen=True)
class Calibration:
    """The device's auto-calibration: envelope maxima (MVC) and the intention threshold."""

    env_max_b: float
    env_max_t: float
    theta_i: float
    width_i: float


@functools.lru_cache(maxsize=64)
def _filters(band_lo: float, band_hi: float, env_hz: float) -> tuple[np.ndarray, float,
                                                                     np.ndarray]:
    """(band-pass sections, unit-RMS factor, envelope section), designed once per setting."""
    bp, scale = _unit_band_noise_sos(band_lo, band_hi)
    env = signal.butter(2, env_hz, fs=FS, output="sos")[0]
    for a in (bp, env):
        a.setflags(write=False)
    return bp, scale, env


def _unit_band_noise_sos(band_lo: float, band_hi: float) -> tuple[np.ndarray, float]:
    """Band-pass sections for the sEMG sources and the factor that gives them unit RMS."""
    sos = signal.butter(2, [band_lo, band_hi], btype="bandpass", fs=FS, output="sos")
    _, h = signal.sosfreqz(sos, worN=4096)
    power = float(np.mean(np.abs(h) ** 2))  # white noise of unit variance in, this out
    return sos, 1.0 / math.sqrt(power)


#: Numeric telemetry fields of DESIGN.md's frame, taken from the model's channels.
FRAME_NUMERIC = ("t", "theta_deg", "theta_target_deg", "omega_dps", "emg_raw_b", "emg_raw_t",
                 "env_b", "env_t", "effort_b", "effort_t", "delta_e", "i_h", "gain_b",
                 "gain_t", "threshold_b", "threshold_t", "pressure_b_v", "pressure_t_v")
_FRAME_COLS = [M.CHANNELS.index(name) for name in FRAME_NUMERIC]


def frame_status(mode: str, moving: float, faults: Sequence[str] = (),
                 calibrating: bool = False) -> str:
    """The frame's ``status``: fault, calibrating, standby, flexing, extending or holding."""
    return ("fault" if faults else "calibrating" if calibrating else
            "standby" if mode == "standby" else
            "flexing" if moving > 0 else "extending" if moving < 0 else "holding")


def telemetry_frame(row: np.ndarray, mode: str, movement_type: str,
                    faults: tuple[str, ...] = ()) -> dict[str, object]:
    """DESIGN.md's telemetry frame for one model row."""
    frame: dict[str, object] = {name: float(row[c]) for name, c in
                                zip(FRAME_NUMERIC, _FRAME_COLS, strict=True)}
    dom = row[M.C_DOM]
    frame["dominant"] = "bicep" if dom > 0 else "tricep" if dom < 0 else None
    moving = row[M.C_MOV]
    frame["mode"] = mode
    frame["movement_type"] = movement_type
    frame["status"] = frame_status(mode, float(moving), faults)
    frame["faults"] = list(faults)
    return frame


class SimulatedDevice:
    """The model of ``model.py`` behind a device-like interface."""

    def __init__(self, task_name: str | Task = "vertical", params: ModelParams | None = None,
                 settings: DeviceSettings | None = None, seed: int = 0) -> None:
        self.params = params if params is not None else ModelParams()
        self.task = task_name if isinstance(task_name, Task) else task(task_name)
        self.seed = seed
        self._p = pack(self.params)
        self._s = np.zeros(1, dtype=M.STATE_DTYPE)
        self._rng = np.random.default_rng(seed)
        self._sos_bp, bp_scale, self._sos_env = _filters(
            self.params.emg_band_lo_hz, self.params.emg_band_hi_hz, self.params.envelope_hz)
        self._plan_k = 0
        self.calibration: Calibration | None = None
        s = self._s
        s["bp_scale"] = bp_scale
        # The plan is periodic: one repetition, indexed modulo its length.
        self._period_plan = plan_rows(self.task, 0, round(self.task.period_s / M.DT))
        start = math.radians(self.task.start_deg)
        s["theta_h"] = start
        s["theta_o"] = start
        s["env_max_b"] = 1.0
        s["env_max_t"] = 1.0
        s["theta_i"] = 0.1
        s["width_i"] = 0.02
        s["alpha_i"] = ema_alpha(M.DT)
        self.apply(settings if settings is not None else DeviceSettings())
        self._settle(1.0)

    # --- settings ----------------------------------------------------------------------------

    def apply(self, settings: DeviceSettings) -> None:
        """Apply every device setting at once (validated by DeviceSettings)."""
        self.set_mode(settings.mode)
        self.set_movement_type(settings.movement_type)
        self.set_thresholds(settings.threshold_bicep, settings.threshold_tricep)
        self.set_gains(settings.gain_bicep, settings.gain_tricep)
        self.set_kp(settings.k_p)

    def set_gains(self, gain_bicep: float, gain_tricep: float) -> None:
        self._s["gain_b"] = clamp_gain(gain_bicep)
        self._s["gain_t"] = clamp_gain(gain_tricep)

    def set_thresholds(self, bicep: float, tricep: float) -> None:
        for name, v in (("bicep", bicep), ("tricep", tricep)):
            try:
                _THRESHOLD.validate_python(v)
            except ValidationError:
                raise ValueError(f"{name} threshold must be a number in [1, 100] %, "
                                 f"got {v!r}") from None
        self._s["threshold_b"] = bicep
        self._s["threshold_t"] = tricep

    def set_mode(self, mode: str) -> None:
        if mode not in M.MODES:
            raise ValueError(f"unknown mode {mode!r}; modes are {', '.join(M.MODES)}")
        self._s["mode"] = M.MODES.index(mode)

    def set_movement_type(self, movement: str) -> None:
        if movement not in M.MOVEMENTS:
            raise ValueError(f"unknown movement type {movement!r}; types are "
                             f"{', '.join(M.MOVEMENTS)}")
        self._s["movement"] = M.MOVEMENTS.index(movement)

    def set_kp(self, k_p: float) -> None:
        try:
            _KP.validate_python(k_p)
        except ValidationError:
            raise ValueError(f"k_p must be a number in (0, 10] (deg/s) per %, got {k_p!r}") \
                from None
        self._p["k_p"] = k_p

    @property
    def gains(self) -> tuple[float, float]:
        return float(self._s["gain_b"][0]), float(self._s["gain_t"][0])

    @property
    def mode(self) -> str:
        return M.MODES[int(self._s["mode"][0])]

    @property
    def movement_type(self) -> str:
        return M.MOVEMENTS[int(self._s["movement"][0])]

    def frames(self, rows: np.ndarray, every: int = 1) -> list[dict[str, object]]:
        """Telemetry frames for every ``every``-th row (e.g. 20 for 50 Hz)."""
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        return [telemetry_frame(r, self.mode, self.movement_type) for r in rows[::every]]

    @property
    def latched(self) -> Muscle | None:
        """The muscle whose effort last crossed its threshold (the device's direction)."""
        v = float(self._s["latched"][0])
        return "bicep" if v > 0 else "tricep" if v < 0 else None

    @property
    def time_s(self) -> float:
        return float(self._s["t"][0])

    # --- running -----------------------------------------------------------------------------

    def _run(self, plan: np.ndarray) -> np.ndarray:
        n = plan.shape[0]
        out = np.empty((n, len(M.CHANNELS)))
        M.advance(self._p, self._s, np.ascontiguousarray(plan),
                  self._rng.standard_normal((n, 4)), self._sos_bp, self._sos_env, out)
        return out

    def advance(self, n: int) -> np.ndarray:
        """Run the task for n steps (1 ms each); one telemetry row per step."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        idx = np.arange(self._plan_k, self._plan_k + n) % self._period_plan.shape[0]
        self._plan_k += n
        return self._run(self._period_plan[idx])

    def _hold_plan(self, n: int, override_b: float, override_t: float) -> np.ndarray:
        plan = plan_rows(self.task, 0, n)  # the task's rest posture
        plan[:, M.P_REF] = math.radians(self.task.start_deg)
        plan[:, M.P_WREF] = 0.0
        plan[:, M.P_TEXT] = 0.0
        plan[:, M.P_INTENT] = 0.0
        plan[:, M.P_OVB] = override_b
        plan[:, M.P_OVT] = override_t
        return plan

    def rest(self, n: int) -> np.ndarray:
        """n steps of relaxed rest (activation at c_0) in the start posture, device in its
        current mode; the task plan does not advance."""
        p = self.params
        return self._run(self._hold_plan(n, p.c_0, p.c_0))

    def _settle(self, seconds: float) -> None:
        mode = self._s["mode"].copy()
        self._s["mode"] = M.MODE_STANDBY
        self._run(self._hold_plan(int(seconds * FS), -1.0, -1.0))
        self._s["mode"] = mode
        self._s["latched"] = 0.0
        self._s["i_h"] = 0.0

    def calibrate(self, rest_s: float = 3.0, mvc_s: float = 3.0,
                  progress: Callable[[str, float], None] | None = None) -> Calibration:
        """Rest, then maximum bicep and tricep contraction, in standby, as the device's own
        auto-calibration does; sets the envelope maxima and the intention threshold."""
        if not (rest_s >= 1.0 and mvc_s >= 1.0):
            raise ValueError("calibration phases need at least 1 s each")
        mode = self._s["mode"].copy()
        self._s["mode"] = M.MODE_STANDBY
        p = self.params
        relaxed = p.c_0
        brace = min(1.0, p.c_0 + p.rho)
        phases = (("rest", rest_s, relaxed, relaxed), ("bicep", mvc_s, 1.0, brace),
                  ("tricep", mvc_s, brace, 1.0))
        recorded: dict[str, np.ndarray] = {}
        for name, seconds, ov_b, ov_t in phases:
            n = int(seconds * FS)
            chunks = []
            for k0 in range(0, n, 100):
                chunks.append(self._run(self._hold_plan(min(100, n - k0), ov_b, ov_t)))
                if progress is not None:
                    progress(name, min(1.0, (k0 + 100) / n))
            recorded[name] = np.concatenate(chunks)
        # Use the last two thirds of each phase: the envelope filter has settled by then.
        def steady(name: str, col: int) -> np.ndarray:
            x = recorded[name][:, col]
            return x[len(x) // 3:]

        env_max_b = float(np.percentile(steady("bicep", M.C_ENV_B), 95))
        env_max_t = float(np.percentile(steady("tricep", M.C_ENV_T), 95))
        diff = steady("rest", M.C_ENV_B) / env_max_b - steady("rest", M.C_ENV_T) / env_max_t
        theta_i, width_i = rest_threshold(diff)
        cal = Calibration(env_max_b, env_max_t, theta_i, width_i)
        self.set_calibration(cal)
        self._s["mode"] = mode
        self._reposition()
        self._settle(1.0)
        return cal

    def _reposition(self) -> None:
        """The clinician places the arm back in the task's start posture: maximal
        contractions overpower the 8 N·m motor, so they are not isometric."""
        start = math.radians(self.task.start_deg)
        s = self._s
        for name in ("theta_h", "theta_o"):
            s[name] = start
        for name in ("omega_h", "omega_o", "servo_int", "hum_int", "tau_net"):
            s[name] = 0.0
        s["hist"][0, :, 0] = start
        s["hist"][0, :, 1] = 0.0

    def set_calibration(self, cal: Calibration) -> None:
        for name, v in (("env_max_b", cal.env_max_b), ("env_max_t", cal.env_max_t),
                        ("width_i", cal.width_i)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"calibration {name} must be positive, got {v!r}")
        if not math.isfinite(cal.theta_i):
            raise ValueError(f"calibration theta_i must be finite, got {cal.theta_i!r}")
        self._s["env_max_b"] = cal.env_max_b
        self._s["env_max_t"] = cal.env_max_t
        self._s["theta_i"] = cal.theta_i
        self._s["width_i"] = cal.width_i
        self.calibration = cal
