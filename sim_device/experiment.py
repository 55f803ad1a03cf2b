"""The paper's protocol on the simulator: 3 tasks x 3 threshold scenarios, manual gains
(both 10) against the fuzzy tuner, scored by the area under each pressure pad's curve."""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np

from core_fuzzy.engine import compile_spec
from core_fuzzy.tuner import GAIN_DEFAULT, GainTuner
from sim_device import model as M
from sim_device.device import Calibration, SimulatedDevice
from sim_device.params import ModelParams
from sim_device.patients import virtual_patient
from sim_device.settings import DeviceSettings, TuningProfile
from sim_device.tasks import SCENARIOS, TASKS, TRIAL_S, task

MUSCLES = ("bicep", "tricep")
PAD_COLUMN = {"bicep": M.C_P_B, "tricep": M.C_P_T}

#: The paper's Tables III (bicep) and IV (tricep): r per scenario and task, as fractions.
PAPER_R: dict[str, dict[str, dict[str, float]]] = {
    "bicep": {"sensitive": {"vertical": 0.6531, "horizontal": 0.83, "push": 0.401},
              "normal": {"vertical": 0.444, "horizontal": 0.74, "push": 0.51},
              "resistant": {"vertical": 0.63, "horizontal": 0.69, "push": 0.47}},
    "tricep": {"sensitive": {"vertical": 0.60, "horizontal": -0.38, "push": 0.20},
               "normal": {"vertical": 0.61, "horizontal": 0.0002, "push": 0.433},
               "resistant": {"vertical": 0.38, "horizontal": -0.342, "push": 0.38}},
}


@dataclass(frozen=True)
class Trial:
    """One 30 s trial: telemetry (rows per ms, columns model.CHANNELS)."""

    task: str
    scenario: str
    tuned: bool
    telemetry: np.ndarray


def ratio(a_m: float, a_f: float) -> float:
    """The paper's r = (A_m - A_f) / max(A_f, A_m): positive when the tuner reduced pressure."""
    top = max(a_f, a_m)
    return 0.0 if top <= 0.0 else (a_m - a_f) / top


def area(v: np.ndarray, baseline: float = 0.0) -> float:
    """Area (V·s) under a pad's voltage above ``baseline`` (trapezoidal rule at 1 kHz)."""
    x = np.maximum(np.asarray(v, dtype=np.float64) - baseline, 0.0)
    return float(np.sum(0.5 * (x[1:] + x[:-1])) * M.DT)


def calibrate(params: ModelParams, seed: int) -> tuple[Calibration, dict[str, float]]:
    """The device's calibration for this patient, and each pad's voltage at a relaxed rest
    in the vertical task's start posture (see ``rest_voltages`` for every task)."""
    dev = SimulatedDevice("vertical", params, seed=seed)
    cal = dev.calibrate()
    return cal, rest_voltages(params, cal, seed)["vertical"]


def rest_voltages(params: ModelParams, cal: Calibration,
                  seed: int) -> dict[str, dict[str, float]]:
    """Per task, each pad's median voltage over 1 s of relaxed rest in the start posture,
    after 1 s to settle: the baseline of ``r_above_rest``."""
    out = {}
    for task_name in TASKS:
        dev = SimulatedDevice(task(task_name), params, seed=seed)
        dev.set_calibration(cal)
        rest = dev.rest(2000)[1000:]
        out[task_name] = {m: float(np.median(rest[:, PAD_COLUMN[m]])) for m in MUSCLES}
    return out


def run_trial(params: ModelParams, task_name: str, scenario: str, profile: TuningProfile,
              cal: Calibration, seed: int, tuned: bool) -> Trial:
    """One trial; manual = both gains at 10 and no tuner. Same seed -> same noise, so the
    manual and fuzzy trials of a cell differ only by the tuner."""
    threshold = SCENARIOS[scenario]
    settings = profile.device.model_copy(update={
        "threshold_bicep": threshold, "threshold_tricep": threshold,
        "gain_bicep": GAIN_DEFAULT, "gain_tricep": GAIN_DEFAULT})
    dev = SimulatedDevice(task(task_name), params, DeviceSettings.model_validate(
        settings.model_dump()), seed=seed)
    dev.set_calibration(cal)
    tuner = None
    if tuned and profile.tuner.enabled:
        tuner = GainTuner(compile_spec(profile.controllers.f_Ed),
                          compile_spec(profile.controllers.f_Eo), profile.tuner,
                          gain_bicep=GAIN_DEFAULT, gain_tricep=GAIN_DEFAULT)
    n_total = round(TRIAL_S / M.DT)
    # Without a tuner nothing changes between periods: one chunk does.
    period = max(1, round(profile.tuner.period_s / M.DT)) if tuner else n_total
    chunks = []
    done = 0
    while done < n_total:
        n = min(period, n_total - done)
        out = dev.advance(n)
        chunks.append(out)
        done += n
        if tuner is not None:
            last = out[-1]
            step = tuner.step(float(last[M.C_IH]), float(last[M.C_EFF_B]),
                              float(last[M.C_EFF_T]), dev.latched)
            dev.set_gains(step.gain_bicep, step.gain_tricep)
    return Trial(task_name, scenario, tuned, np.concatenate(chunks))


def intention_quality(tel: np.ndarray) -> dict[str, float]:
    """How well I_h tracks the plan's true movement intention: correlation, and the median
    onset latency (I_h crossing 0.5 after each movement onset)."""
    ih = tel[:, M.C_IH]
    true = tel[:, M.C_INTENT]
    corr = float(np.corrcoef(ih, true)[0, 1]) if ih.std() > 0 and true.std() > 0 else 0.0
    onsets = np.flatnonzero((true[1:] > 0.5) & (true[:-1] <= 0.5)) + 1
    lat = []
    for k in onsets:
        after = np.flatnonzero(ih[k:k + 2000] >= 0.5)
        if after.size:
            lat.append(after[0] * M.DT)
    return {"correlation": corr,
            "onset_latency_s": float(np.median(lat)) if lat else math.nan,
            "onsets_detected": float(len(lat)), "onsets": float(len(onsets))}


def run_patient(params: ModelParams, profile: TuningProfile, seed: int,
                progress: Callable[[], None] | None = None,
                keep: bool = False) -> tuple[list[dict[str, object]], list[Trial]]:
    """All 18 cells (2 muscles x 3 tasks x 3 scenarios) for one patient."""
    cal, _ = calibrate(params, seed)
    rest_by_task = rest_voltages(params, cal, seed)
    cells: list[dict[str, object]] = []
    trials: list[Trial] = []
    for ti, task_name in enumerate(TASKS):
        for si, scenario in enumerate(SCENARIOS):
            trial_seed = seed * 1000 + ti * 10 + si
            manual = run_trial(params, task_name, scenario, profile, cal, trial_seed, False)
            fuzzy = run_trial(params, task_name, scenario, profile, cal, trial_seed, True)
            if keep:
                trials += [manual, fuzzy]
            quality = intention_quality(fuzzy.telemetry)
            rest_v = rest_by_task[task_name]
            for muscle in MUSCLES:
                col = PAD_COLUMN[muscle]
                a_m = area(manual.telemetry[:, col])
                a_f = area(fuzzy.telemetry[:, col])
                a_m0 = area(manual.telemetry[:, col], rest_v[muscle])
                a_f0 = area(fuzzy.telemetry[:, col], rest_v[muscle])
                cells.append({
                    "muscle": muscle, "task": task_name, "scenario": scenario,
                    "A_f": a_f, "A_m": a_m, "r": ratio(a_m, a_f),
                    "A_f_above_rest": a_f0, "A_m_above_rest": a_m0,
                    "r_above_rest": ratio(a_m0, a_f0),
                    "r_paper": PAPER_R[muscle][scenario][task_name],
                    "final_gain_bicep": float(fuzzy.telemetry[-1, M.C_G_B]),
                    "final_gain_tricep": float(fuzzy.telemetry[-1, M.C_G_T]),
                    "tracking_rms_deg_manual": _rms_error(manual.telemetry),
                    "tracking_rms_deg_fuzzy": _rms_error(fuzzy.telemetry),
                    "intention": quality,
                })
            if progress is not None:
                progress()
    return cells, trials


def _rms_error(tel: np.ndarray) -> float:
    return float(np.sqrt(np.mean((tel[:, M.C_THETA_H] - tel[:, M.C_TARGET]) ** 2)))


def _patient_job(args: tuple[int, str]) -> list[dict[str, object]]:
    seed, profile_json = args
    profile = TuningProfile.model_validate_json(profile_json)
    cells, _ = run_patient(virtual_patient(seed), profile, seed)
    return cells


def run_population(n: int, profile: TuningProfile, seed: int, workers: int = 2,
                   progress: Callable[[], None] | None = None) -> list[list[dict[str, object]]]:
    """The protocol over n virtual patients (seeds seed+1 .. seed+n), in parallel."""
    jobs = [(seed + 1 + i, profile.model_dump_json()) for i in range(n)]
    results: list[list[dict[str, object]]] = [[] for _ in jobs]
    if workers <= 1 or n == 1:
        for i, job in enumerate(jobs):
            results[i] = _patient_job(job)
            if progress is not None:
                progress()
        return results
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(_patient_job, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if progress is not None:
                progress()
    return results


def summarize(population: list[list[dict[str, object]]]) -> list[dict[str, object]]:
    """Median and interquartile range of r per cell over the population."""
    rows = []
    for muscle in MUSCLES:
        for task_name in TASKS:
            for scenario in SCENARIOS:
                rs = np.array([c["r"] for cells in population for c in cells
                               if c["muscle"] == muscle and c["task"] == task_name
                               and c["scenario"] == scenario], dtype=np.float64)
                q1, med, q3 = np.percentile(rs, [25, 50, 75])
                rows.append({"muscle": muscle, "task": task_name, "scenario": scenario,
                             "n": int(rs.size), "median_r": float(med), "q1_r": float(q1),
                             "q3_r": float(q3), "share_improved": float(np.mean(rs > 0)),
                             "r_paper": PAPER_R[muscle][scenario][task_name]})
    return rows
