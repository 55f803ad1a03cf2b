"""SimulatedDevice, settings, virtual patients and tasks: calibration, modes, movement types,
thresholds, streaming setting changes, telemetry, determinism and input validation."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from pydantic import ValidationError

from core_fuzzy.intention import MIN_WIDTH
from sim_device import model as M
from sim_device.device import Calibration, SimulatedDevice
from sim_device.params import ModelParams
from sim_device.patients import RANGES, virtual_patient
from sim_device.settings import DeviceSettings, TuningProfile
from sim_device.tasks import SCENARIOS, TASKS, TRIAL_S, plan_rows, rep_boundaries, task

N_TRIAL = round(TRIAL_S / M.DT)


def col(tel: np.ndarray, name: str) -> np.ndarray:
    return tel[:, M.CHANNELS.index(name)]


def calibrated(task_name: str = "vertical", seed: int = 0, **settings: object
               ) -> SimulatedDevice:
    dev = SimulatedDevice(task_name, settings=DeviceSettings(**settings), seed=seed)
    dev.calibrate()
    return dev


@pytest.fixture(scope="module")
def vertical_run() -> tuple[SimulatedDevice, np.ndarray]:
    """A calibrated device (dual, proportional, thresholds 20/20) over a 30 s vertical trial."""
    dev = calibrated("vertical", seed=0)
    return dev, dev.advance(N_TRIAL)


def expected_speed(de: np.ndarray, movement: str, p: ModelParams, k_p: float) -> np.ndarray:
    speed = {"constant": np.full_like(de, p.speed_const_dps), "proportional": k_p * de,
             "exponential": k_p * de * de / 100.0}[movement]
    return np.minimum(speed, p.omega_max_dps)


def check_decision(tel: np.ndarray, dev: SimulatedDevice, movement: str, k_p: float) -> None:
    """Every row: motion iff ΔE exceeds the dominant muscle's threshold, at the law's speed."""
    de, dom = col(tel, "delta_e"), col(tel, "dominant")
    thr = np.where(dom > 0, col(tel, "threshold_b"), col(tel, "threshold_t"))
    w, moving = col(tel, "omega_cmd_dps"), col(tel, "moving")
    below = de <= thr
    assert np.all(w[below] == 0.0) and np.all(moving[below] == 0.0)
    above = ~below
    assert np.all(moving[above] == dom[above])
    assert np.allclose(np.abs(w[above]), expected_speed(de[above], movement, dev.params, k_p),
                       rtol=1e-12, atol=1e-12)
    assert np.all(np.sign(w[above]) == dom[above])


# --- calibration ------------------------------------------------------------------------------


def test_calibration_sets_envelope_maxima_near_the_full_activation_envelope(vertical_run) -> None:
    dev, _ = vertical_run
    cal = dev.calibration
    assert cal is not None
    p = dev.params
    # mean rectified Gaussian sEMG at full activation (plus crosstalk of the brace and floor)
    brace = p.c_0 + p.rho
    full = math.sqrt(2 / math.pi) * math.sqrt(1 + (p.emg_crosstalk * brace) ** 2
                                              + p.emg_noise_floor ** 2)
    for env_max in (cal.env_max_b, cal.env_max_t):
        assert 0.95 * full <= env_max <= 1.25 * full
    assert 0.0 < cal.theta_i < 0.15
    assert cal.width_i >= MIN_WIDTH


def test_calibration_is_stored_and_reported_through_progress() -> None:
    dev = SimulatedDevice("horizontal", seed=1)
    assert dev.calibration is None
    seen: list[tuple[str, float]] = []
    cal = dev.calibrate(rest_s=1.0, mvc_s=1.0, progress=lambda ph, f: seen.append((ph, f)))
    assert dev.calibration == cal
    assert [ph for ph, _ in seen] == ["rest"] * 10 + ["bicep"] * 10 + ["tricep"] * 10
    for phase in ("rest", "bicep", "tricep"):
        fracs = [f for ph, f in seen if ph == phase]
        assert fracs == sorted(fracs) and fracs[-1] == 1.0
    assert dev.mode == "dual"  # calibration runs in standby and restores the mode


def test_intention_is_low_at_rest_after_calibration() -> None:
    dev = calibrated("horizontal", seed=2)
    p = dev.params
    # relaxed hold at the start posture (the calibration's own rest plan)
    tel = dev._run(dev._hold_plan(3000, p.c_0, p.c_0))
    ih = col(tel, "i_h")
    assert np.median(ih[1000:]) < 0.05 and np.max(ih[1000:]) < 0.3
    # and a maximal bicep contraction drives it to ~1
    tel = dev._run(dev._hold_plan(1000, 1.0, p.c_0))
    assert col(tel, "i_h")[-1] > 0.95


@pytest.mark.xfail(strict=True, reason="I_h is ~0.99 during the task's rest/hold phases "
                   "(the wearer keeps ~12-17 % effort against a device that stopped short of "
                   "the target, well above θ_I ≈ 0.04) and dips at every reversal (the latched "
                   "muscle becomes the antagonist): corr(I_h, intent_true) ≈ -0.26 (vertical, "
                   "seed 0), -0.3 horizontal, -0.38 push")
def test_intention_rises_during_movement_phases(vertical_run) -> None:
    _, tel = vertical_run
    ih, intent = col(tel, "i_h"), col(tel, "intent_true")
    assert np.corrcoef(ih, intent)[0, 1] > 0.0
    assert np.mean(ih[intent == 1.0]) > np.mean(ih[intent == 0.0])


def test_calibration_leaves_the_arm_at_the_start_posture() -> None:
    dev = SimulatedDevice("vertical", seed=0)
    dev.calibrate()
    assert abs(math.degrees(float(dev._s["theta_o"][0])) - dev.task.start_deg) < 5.0


def test_calibration_phases_must_last_a_second() -> None:
    dev = SimulatedDevice("vertical", seed=0)
    with pytest.raises(ValueError, match="at least 1 s"):
        dev.calibrate(rest_s=0.5)
    with pytest.raises(ValueError, match="at least 1 s"):
        dev.calibrate(mvc_s=math.nan)


@pytest.mark.parametrize(("cal", "name"), [
    (Calibration(0.0, 1.0, 0.05, 0.01), "env_max_b"),
    (Calibration(1.0, -1.0, 0.05, 0.01), "env_max_t"),
    (Calibration(math.nan, 1.0, 0.05, 0.01), "env_max_b"),
    (Calibration(1.0, 1.0, 0.05, 0.0), "width_i"),
    (Calibration(1.0, math.inf, 0.05, 0.01), "env_max_t"),
])
def test_set_calibration_rejects_bad_values(cal, name) -> None:
    dev = SimulatedDevice("vertical", seed=0)
    with pytest.raises(ValueError, match=name):
        dev.set_calibration(cal)


def test_set_calibration_rejects_a_non_finite_intention_threshold() -> None:
    dev = SimulatedDevice("vertical", seed=0)
    with pytest.raises(ValueError, match="theta_i"):
        dev.set_calibration(Calibration(1.0, 1.0, math.nan, 0.02))


# --- telemetry against the device's equations ---------------------------------------------------


def test_effort_formula_against_telemetry(vertical_run) -> None:
    dev, tel = vertical_run
    cal = dev.calibration
    for m, env_max in (("b", cal.env_max_b), ("t", cal.env_max_t)):
        expected = np.clip(100.0 * (col(tel, f"gain_{m}") / 10.0) * col(tel, f"env_{m}")
                           / env_max, 0.0, 100.0)
        assert np.allclose(col(tel, f"effort_{m}"), expected, rtol=1e-12, atol=1e-12)
    e_b, e_t = col(tel, "effort_b"), col(tel, "effort_t")
    assert np.allclose(col(tel, "delta_e"), np.abs(e_b - e_t), rtol=0, atol=1e-12)
    assert np.all(col(tel, "dominant") == np.where(e_b >= e_t, 1.0, -1.0))
    assert e_b.max() > 30.0 and e_t.max() > 30.0  # both muscles really work in this task


def test_thresholds_and_proportional_law_against_telemetry(vertical_run) -> None:
    dev, tel = vertical_run
    assert np.all(col(tel, "threshold_b") == 20.0) and np.all(col(tel, "threshold_t") == 20.0)
    check_decision(tel, dev, "proportional", dev.params.k_p)
    w = col(tel, "omega_cmd_dps")
    assert (w > 0).sum() > 1000 and (w < 0).sum() > 1000
    assert np.max(np.abs(w)) == dev.params.omega_max_dps  # saturation is reached


@pytest.mark.parametrize("movement", ["constant", "exponential"])
def test_movement_types_against_telemetry(movement) -> None:
    dev = calibrated("horizontal", seed=3, movement_type=movement)
    tel = dev.advance(15000)
    check_decision(tel, dev, movement, dev.params.k_p)
    w = np.abs(col(tel, "omega_cmd_dps"))
    if movement == "constant":
        assert set(np.unique(w)) == {0.0, dev.params.speed_const_dps}
    else:
        assert len(np.unique(w)) > 100


@pytest.mark.parametrize(("mode", "task_name"), [("standby", "vertical"), ("bicep", "vertical"),
                                                 ("tricep", "vertical"), ("dual", "vertical"),
                                                 ("bicep", "horizontal"),
                                                 ("tricep", "horizontal")])
def test_modes_over_a_task_run(mode, task_name) -> None:
    dev = calibrated(task_name, seed=1, mode=mode)
    tel = dev.advance(N_TRIAL)
    w, moving = col(tel, "omega_cmd_dps"), col(tel, "moving")
    n_pos, n_neg = int((w > 0).sum()), int((w < 0).sum())
    if mode == "standby":
        assert n_pos == n_neg == 0 and np.all(moving == 0.0)
        assert np.all(col(tel, "delta_e") == 0.0)
        # the arm still moves: the wearer does it alone
        assert np.ptp(col(tel, "theta_h_deg")) > 10.0
        return
    check_decision(tel, dev, "proportional", dev.params.k_p)
    if mode == "bicep":
        assert n_pos > 500 and n_neg == 0
        assert np.array_equal(col(tel, "delta_e"), col(tel, "effort_b"))
    elif mode == "tricep":
        assert n_neg > 500 and n_pos == 0
        assert np.array_equal(col(tel, "delta_e"), col(tel, "effort_t"))
    else:
        assert n_pos > 500 and n_neg > 500


def test_shell_speed_stays_near_omega_max_when_the_wearer_does_not_overpower_it() -> None:
    """Horizontal plane, constant speed: the shell follows a 45 °/s command closely."""
    dev = calibrated("horizontal", seed=0, movement_type="constant")
    tel = dev.advance(N_TRIAL)
    assert np.max(np.abs(col(tel, "omega_dps"))) < 1.25 * dev.params.speed_const_dps


def test_angle_stays_in_range_and_encoder_grid(vertical_run) -> None:
    dev, tel = vertical_run
    p = dev.params
    th = col(tel, "theta_deg")
    lsb = 360.0 / p.encoder_counts
    assert np.allclose(th / lsb, np.round(th / lsb), atol=1e-9)
    assert th.min() >= p.theta_min_deg - 5.0 and th.max() <= p.theta_max_deg + 5.0
    assert np.ptp(th) > 60.0  # the curl really happens


def test_pads_on_the_daq_grid_and_at_preload_at_rest() -> None:
    dev = SimulatedDevice("push", seed=4, settings=DeviceSettings(mode="standby"))
    p = dev.params
    lsb = 2.0 * p.daq_range_v / 2 ** p.daq_bits
    tel = dev.advance(500)  # the push task's rest phase: horizontal plane, no load
    from sim_device.params import pack

    rest = M.pad_voltage(p.f_pre, pack(p)[0])
    for m in "bt":
        v = col(tel, f"pressure_{m}_v")
        assert np.allclose(v / lsb, np.round(v / lsb), atol=1e-9)
        assert np.all(v == rest)


def test_telemetry_frame_carries_the_design_fields(vertical_run) -> None:
    design = ("t, mode, movement_type, status, theta_deg, theta_target_deg, omega_dps, "
              "emg_raw_b, emg_raw_t, env_b, env_t, effort_b, effort_t, delta_e, dominant, i_h, "
              "gain_b, gain_t, threshold_b, threshold_t, pressure_b_v, pressure_t_v, faults")
    fields = [f.strip() for f in design.split(",")]
    numeric = [f for f in fields if f not in ("mode", "movement_type", "status", "faults")]
    assert set(numeric) <= set(M.CHANNELS)
    dev, tel = vertical_run
    frames = dev.frames(tel[:1000], every=20)
    assert len(frames) == 50
    for frame in frames:
        assert set(fields) <= set(frame)
        assert frame["mode"] == "dual" and frame["movement_type"] == "proportional"
    row = 20 * 7
    assert frames[7]["theta_deg"] == col(tel, "theta_deg")[row]
    assert frames[7]["pressure_b_v"] == col(tel, "pressure_b_v")[row]
    every = dev.frames(tel)
    moving = col(tel, "moving")
    assert {f["status"] for f, m in zip(every, moving, strict=True) if m > 0} == {"flexing"}
    assert {f["status"] for f, m in zip(every, moving, strict=True) if m < 0} == {"extending"}
    assert {f["dominant"] for f in every} == {"bicep", "tricep"}
    with pytest.raises(ValueError, match="every"):
        dev.frames(tel, every=0)


# --- streaming: settings change between chunks ------------------------------------------------


def test_gain_changes_take_effect_in_the_next_chunk() -> None:
    dev = calibrated("vertical", seed=6)
    cal = dev.calibration
    first = dev.advance(1500)
    assert np.all(col(first, "gain_b") == 10.0) and np.all(col(first, "gain_t") == 10.0)
    dev.set_gains(3.5, 17.0)
    assert dev.gains == (3.5, 17.0)
    nxt = dev.advance(1500)
    assert np.all(col(nxt, "gain_b") == 3.5) and np.all(col(nxt, "gain_t") == 17.0)
    assert np.allclose(col(nxt, "effort_b"),
                       np.clip(35.0 * col(nxt, "env_b") / cal.env_max_b, 0, 100), rtol=1e-12)
    assert np.allclose(col(nxt, "effort_t"),
                       np.clip(170.0 * col(nxt, "env_t") / cal.env_max_t, 0, 100), rtol=1e-12)


def test_gains_are_clamped_to_the_device_range_and_nan_refused() -> None:
    dev = SimulatedDevice("vertical", seed=0)
    dev.set_gains(50.0, 0.0)
    assert dev.gains == (20.0, 0.2)
    with pytest.raises(ValueError, match="finite"):
        dev.set_gains(math.nan, 10.0)
    assert dev.gains == (20.0, 0.2)


def test_mode_threshold_movement_and_kp_changes_take_effect_in_the_next_chunk() -> None:
    dev = calibrated("vertical", seed=7)
    a = dev.advance(3000)
    assert np.any(col(a, "omega_cmd_dps") != 0.0)
    dev.set_mode("standby")
    assert dev.mode == "standby"
    b = dev.advance(3000)
    assert np.all(col(b, "omega_cmd_dps") == 0.0)
    dev.set_mode("dual")
    dev.set_thresholds(35.0, 45.0)
    dev.set_movement_type("exponential")
    dev.set_kp(3.0)
    c = dev.advance(9000)
    assert np.all(col(c, "threshold_b") == 35.0) and np.all(col(c, "threshold_t") == 45.0)
    check_decision(c, dev, "exponential", 3.0)
    assert np.any(col(c, "omega_cmd_dps") != 0.0)
    dev.set_movement_type("constant")
    d = dev.advance(6000)
    assert set(np.unique(np.abs(col(d, "omega_cmd_dps")))) == {0.0, 45.0}
    # the time base continues across chunks
    t = np.concatenate([col(x, "t") for x in (a, b, c, d)])
    assert np.allclose(np.diff(t), M.DT, atol=1e-9)


def test_construction_applies_device_settings() -> None:
    s = DeviceSettings(mode="tricep", movement_type="constant", threshold_bicep=30.0,
                       threshold_tricep=15.0, gain_bicep=4.0, gain_tricep=12.5, k_p=2.0)
    dev = SimulatedDevice("horizontal", settings=s, seed=0)
    tel = dev.advance(10)
    assert dev.mode == "tricep" and dev.gains == (4.0, 12.5)
    assert np.all(col(tel, "threshold_b") == 30.0) and np.all(col(tel, "threshold_t") == 15.0)
    assert float(dev._p["k_p"][0]) == 2.0
    assert float(dev._s["movement"][0]) == M.MOVEMENTS.index("constant")


# --- determinism ------------------------------------------------------------------------------


def test_same_seed_gives_bit_identical_telemetry() -> None:
    a = calibrated("push", seed=11)
    b = calibrated("push", seed=11)
    assert a.calibration == b.calibration
    assert np.array_equal(a.advance(8000), b.advance(8000))


def test_different_seeds_differ() -> None:
    a = SimulatedDevice("vertical", seed=1).advance(3000)
    b = SimulatedDevice("vertical", seed=2).advance(3000)
    assert not np.array_equal(col(a, "emg_raw_b"), col(b, "emg_raw_b"))
    assert not np.array_equal(col(a, "pressure_b_v"), col(b, "pressure_b_v"))


def test_chunk_sizes_do_not_change_the_result() -> None:
    a = SimulatedDevice("horizontal", seed=4)
    b = SimulatedDevice("horizontal", seed=4)
    whole = a.advance(7000)
    parts = np.concatenate([b.advance(n) for n in (1, 999, 0, 2500, 7, 3493)])
    assert np.array_equal(whole, parts)
    assert b.advance(0).shape == (0, len(M.CHANNELS))


def test_plan_is_periodic_beyond_the_trial() -> None:
    dev = SimulatedDevice("horizontal", seed=0)
    tel = dev.advance(2 * N_TRIAL + 123)
    target = col(tel, "theta_target_deg")
    period = round(TASKS["horizontal"].period_s / M.DT)
    assert np.array_equal(target[:N_TRIAL], target[N_TRIAL:2 * N_TRIAL])
    assert np.array_equal(target[:period], target[period:2 * period])


# --- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(("call", "fragment"), [
    (lambda d: d.set_mode("foo"), "unknown mode 'foo'; modes are standby, bicep, tricep, dual"),
    (lambda d: d.set_movement_type("fast"), "unknown movement type 'fast'"),
    (lambda d: d.set_thresholds(math.nan, 1.0), "bicep threshold must be a number in [1, 100] %"),
    (lambda d: d.set_thresholds(10.0, 0.0), "tricep threshold"),
    (lambda d: d.set_thresholds(10.0, 101.0), "tricep threshold"),
    (lambda d: d.set_thresholds(-5.0, 10.0), "bicep threshold"),
    (lambda d: d.set_kp(0.0), "k_p must be a number in (0, 10]"),
    (lambda d: d.set_kp(math.inf), "k_p"),
    (lambda d: d.advance(-1), "n must be >= 0, got -1"),
])
def test_device_rejects_bad_input_with_a_clear_message(call, fragment) -> None:
    dev = SimulatedDevice("vertical", seed=0)
    before = (dev.mode, dev.gains, dev._s.copy())
    with pytest.raises(ValueError, match=re.escape(fragment)):
        call(dev)
    assert (dev.mode, dev.gains) == before[:2]
    assert dev._s["threshold_b"][0] == before[2]["threshold_b"][0]


@pytest.mark.parametrize("call", [lambda d: d.set_thresholds(0.5, 0.5),
                                  lambda d: d.set_kp(1000.0)], ids=["threshold", "k_p"])
def test_device_setters_accept_what_device_settings_accepts(call) -> None:
    dev = SimulatedDevice("vertical", seed=0)
    with pytest.raises(ValueError, match=r"threshold|k_p"):
        call(dev)


def test_unknown_task_is_rejected() -> None:
    message = "unknown task 'foo'; tasks are vertical, horizontal, push"
    with pytest.raises(ValueError, match=re.escape(message)):
        SimulatedDevice("foo")
    with pytest.raises(ValueError, match="unknown task"):
        task("Vertical")


@pytest.mark.parametrize(("fields", "fragment"), [
    ({"gain_bicep": 0.1}, "gain_bicep"), ({"gain_tricep": 20.5}, "gain_tricep"),
    ({"gain_bicep": math.nan}, "gain_bicep"), ({"gain_bicep": True}, "gain_bicep"),
    ({"threshold_bicep": 0.5}, "threshold_bicep"), ({"threshold_tricep": 150.0}, "threshold"),
    ({"mode": "foo"}, "mode"), ({"movement_type": "linear"}, "movement_type"),
    ({"k_p": 0.0}, "k_p"), ({"k_p": 11.0}, "k_p"), ({"gain": 10.0}, "gain"),
])
def test_device_settings_reject_out_of_range_values(fields, fragment) -> None:
    with pytest.raises(ValidationError) as info:
        DeviceSettings(**fields)
    assert fragment in str(info.value)


def test_device_settings_accept_the_range_edges() -> None:
    s = DeviceSettings(gain_bicep=0.2, gain_tricep=20.0, threshold_bicep=1.0,
                       threshold_tricep=100.0)
    assert (s.gain_bicep, s.gain_tricep) == (0.2, 20.0)
    assert TuningProfile(device=s).device == s


# --- virtual patients -------------------------------------------------------------------------


def test_virtual_patients_are_reproducible_and_differ_by_seed() -> None:
    assert virtual_patient(5) == virtual_patient(5)
    assert virtual_patient(5) != virtual_patient(6)
    assert virtual_patient(0) != ModelParams()


def test_patient_ranges_include_the_design_table() -> None:
    assert RANGES["c_0"] == (0.02, 0.03)
    assert RANGES["rho"] == (0.05, 0.12)
    assert RANGES["f_pre"] == (2.0, 10.0)
    for name, (lo, hi) in RANGES.items():
        assert 0.0 <= lo < hi, name
        if name != "arm_mass":
            ModelParams(**{name: lo})  # both ends are valid model parameters
            ModelParams(**{name: hi})


def test_virtual_patients_stay_in_documented_ranges() -> None:
    base = ModelParams()
    drawn: dict[str, list[float]] = {name: [] for name in RANGES}
    for seed in range(300):
        p = virtual_patient(seed)
        for name, (lo, hi) in RANGES.items():
            value = p.m_h if name == "arm_mass" else getattr(p, name)
            assert lo <= value <= hi, (seed, name, value)
            drawn[name].append(value)
        scale = p.m_h / base.m_h
        assert p.l_h == pytest.approx(base.l_h * scale ** (1 / 3))
        assert p.J_h == pytest.approx(base.J_h * scale ** (5 / 3))
        untouched = set(ModelParams.model_fields) - set(RANGES) - {"m_h", "l_h", "J_h"}
        assert all(getattr(p, f) == getattr(base, f) for f in untouched)
    for name, (lo, hi) in RANGES.items():  # the population spans the ranges
        values = np.array(drawn[name])
        assert values.min() < lo + 0.1 * (hi - lo) and values.max() > hi - 0.1 * (hi - lo)


def test_virtual_patient_keeps_the_base_parameters_it_does_not_draw() -> None:
    base = ModelParams(k_p=2.0, tau_max=6.0, m_h=1.4)
    p = virtual_patient(9, base=base)
    assert p.k_p == 2.0 and p.tau_max == 6.0
    assert RANGES["arm_mass"][0] <= p.m_h <= RANGES["arm_mass"][1]
    assert p.strength == virtual_patient(9).strength


def test_negative_patient_seed_is_rejected() -> None:
    with pytest.raises(ValueError, match="patient seed must be >= 0, got -1"):
        virtual_patient(-1)


def test_a_virtual_patient_calibrates_and_runs() -> None:
    dev = SimulatedDevice("push", virtual_patient(17), seed=17)
    cal = dev.calibrate()
    assert cal.env_max_b > 0 and cal.env_max_t > 0
    tel = dev.advance(6000)
    assert np.isfinite(tel).all()
    assert np.any(col(tel, "omega_cmd_dps") != 0.0)


# --- tasks -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(TASKS))
def test_task_plans(name) -> None:
    t = TASKS[name]
    assert t.reps == {"vertical": 5, "horizontal": 6, "push": 9}[name]
    plan = plan_rows(t, 0, N_TRIAL)
    intent = plan[:, M.P_INTENT]
    onsets = np.flatnonzero((intent[1:] == 1.0) & (intent[:-1] == 0.0)) + 1
    assert len(onsets) == 2 * t.reps  # out and back per repetition
    ref = np.degrees(plan[:, M.P_REF])
    assert ref.min() == pytest.approx(min(t.start_deg, t.end_deg), abs=1e-9)
    assert ref.max() == pytest.approx(max(t.start_deg, t.end_deg), abs=1e-9)
    assert ref[0] == pytest.approx(t.start_deg)
    # minimum jerk: ω_ref is the derivative of θ_ref and peaks at 1.875 Δθ / T_move
    dref = np.gradient(plan[:, M.P_REF], M.DT)
    assert np.max(np.abs(dref - plan[:, M.P_WREF])) < 1e-3
    peak = 1.875 * math.radians(abs(t.end_deg - t.start_deg)) / (t.move * t.period_s)
    assert np.max(np.abs(plan[:, M.P_WREF])) == pytest.approx(peak, rel=1e-3)
    assert np.all(plan[:, M.P_COSPHI] == pytest.approx(math.cos(math.radians(t.phi_deg))))
    assert np.all(plan[:, M.P_OVB] == -1.0) and np.all(plan[:, M.P_OVT] == -1.0)
    assert len(rep_boundaries(t)) == t.reps - 1
    load = plan[:, M.P_TEXT]
    assert np.all(load == 0.0) if t.load_nm == 0 else (load.max() == t.load_nm)


def test_scenarios_are_the_paper_thresholds() -> None:
    assert SCENARIOS == {"sensitive": 10.0, "normal": 20.0, "resistant": 40.0}
