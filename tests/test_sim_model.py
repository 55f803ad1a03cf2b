"""sim_device.model and params: physics sanity, limits, sensors and parameter validation.

Most tests drive the compiled ``model.advance`` directly with a handmade state, plan and
noise, so each one isolates one part of the equations (mechanics, servo, sEMG, pads)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import signal

from core_fuzzy.intention import ema_alpha
from sim_device import model as M
from sim_device.device import SimulatedDevice, _filters
from sim_device.params import ModelParams, pack, record_dtype

# --- helpers -------------------------------------------------------------------------------


def make_state(p: ModelParams, theta_deg: float = 60.0, *, mode: int = M.MODE_STANDBY,
               movement: int = M.MOVE_PROPORTIONAL, **fields: float) -> np.ndarray:
    """A one-record state at rest at ``theta_deg`` (both bodies), with sane calibration."""
    s = np.zeros(1, M.STATE_DTYPE)
    s["bp_scale"] = _filters(p.emg_band_lo_hz, p.emg_band_hi_hz, p.envelope_hz)[1]
    s["theta_h"] = s["theta_o"] = math.radians(theta_deg)
    s["env_max_b"] = s["env_max_t"] = 1.0
    s["theta_i"], s["width_i"], s["alpha_i"] = 0.1, 0.02, ema_alpha(M.DT)
    s["gain_b"] = s["gain_t"] = 10.0
    s["threshold_b"] = s["threshold_t"] = 20.0
    s["mode"], s["movement"] = mode, movement
    for name, value in fields.items():
        s[name] = value
    return s


def make_plan(n: int, ref_deg: float = 60.0, cos_phi: float = 0.0, ov_b: float = -1.0,
              ov_t: float = -1.0) -> np.ndarray:
    plan = np.zeros((n, len(M.PLAN)))
    plan[:, M.P_REF] = math.radians(ref_deg)
    plan[:, M.P_COSPHI] = cos_phi
    plan[:, M.P_OVB] = ov_b
    plan[:, M.P_OVT] = ov_t
    return plan


def run(p: ModelParams, state: np.ndarray, plan: np.ndarray,
        noise: np.ndarray | None = None, rec: np.ndarray | None = None) -> np.ndarray:
    """Advance ``state`` in place through ``plan``; the telemetry rows."""
    n = plan.shape[0]
    bp, _, env = _filters(p.emg_band_lo_hz, p.emg_band_hi_hz, p.envelope_hz)
    out = np.full((n, len(M.CHANNELS)), np.nan)
    M.advance(pack(p) if rec is None else rec, state, np.ascontiguousarray(plan),
              np.zeros((n, 4)) if noise is None else noise, bp, env, out)
    return out


def col(tel: np.ndarray, name: str) -> np.ndarray:
    return tel[:, M.CHANNELS.index(name)]


def mech_energy(p: ModelParams, s: np.ndarray, cos_phi: float) -> float:
    """Kinetic energy of both bodies + cuff spring + gravity + end-stop springs (J)."""
    x = s[0]
    lo, hi = math.radians(p.theta_min_deg), math.radians(p.theta_max_deg)

    def stop(th: float) -> float:
        pen = max(lo - th, 0.0) + max(th - hi, 0.0)
        return 0.5 * p.k_stop * pen * pen

    return float(0.5 * p.J_h * x["omega_h"] ** 2 + 0.5 * p.J_o * x["omega_o"] ** 2
                 + 0.5 * p.k_c * p.r_c ** 2 * (x["theta_o"] - x["theta_h"]) ** 2
                 + cos_phi * (p.m_h * p.g * p.l_h * (1.0 - math.cos(x["theta_h"]))
                              + p.m_o * p.g * p.l_o * (1.0 - math.cos(x["theta_o"])))
                 + stop(x["theta_h"]) + stop(x["theta_o"]))


def energy_trace(p: ModelParams, s: np.ndarray, plan: np.ndarray, cos_phi: float) -> np.ndarray:
    """Energy before the first step and after each step (one advance call per step)."""
    rec = pack(p)
    energies = [mech_energy(p, s, cos_phi)]
    for j in range(plan.shape[0]):
        run(p, s, plan[j:j + 1], rec=rec)
        energies.append(mech_energy(p, s, cos_phi))
    return np.array(energies)


def motor_torque(tel: np.ndarray, p: ModelParams, cos_phi: float, omega0_dps: float) -> np.ndarray:
    """The shell's motor torque reconstructed from its equation of motion:
    τ_mot = J_o θ̈_o + τ_c + m_o g l_o sin θ_o cos φ (valid away from the end stops)."""
    w = np.radians(np.concatenate([[omega0_dps], col(tel, "omega_dps")]))
    acc = np.diff(w) / M.DT
    th_prev = np.radians(np.concatenate([[np.nan], col(tel, "theta_deg")[:-1]]))
    return (p.J_o * acc + p.r_c * col(tel, "force_cuff_n")
            + p.m_o * p.g * p.l_o * np.sin(th_prev) * cos_phi)


PASSIVE = {"ov_b": 0.0, "ov_t": 0.0}  # overrides: no muscle activation at all


# --- parameters ----------------------------------------------------------------------------


def test_defaults_are_design_table_values() -> None:
    p = ModelParams()
    expected = {"m_h": 1.53, "l_h": 0.18, "J_h": 0.071, "theta_min_deg": 0.0,
                "theta_max_deg": 130.0, "b_h": 0.5, "k_c": 3000.0, "b_c": 30.0, "r_c": 0.15,
                "m_o": 0.8, "l_o": 0.12, "J_o": 0.10, "tau_max": 8.0, "omega_max_dps": 90.0,
                "K_pv": 5.0, "K_iv": 200.0, "K_0": 8.0, "B_h": 0.7, "delay_s": 0.06,
                "K_i": 10.0, "tau_z": 0.8, "tau_act_up": 0.010, "tau_act_down": 0.040,
                "emg_noise_floor": 0.01, "emg_crosstalk": 0.1, "emg_band_lo_hz": 20.0,
                "emg_band_hi_hz": 450.0}
    assert {k: getattr(p, k) for k in expected} == expected
    assert 0.02 <= p.c_0 <= 0.03 and 0.05 <= p.rho <= 0.12 and 2.0 <= p.f_pre <= 10.0


def test_pack_carries_every_field_as_float64() -> None:
    p = ModelParams(k_c=2500.0, daq_bits=12)
    rec = pack(p)
    assert rec.shape == (1,) and rec.dtype == record_dtype()
    assert set(rec.dtype.names) == set(ModelParams.model_fields)
    assert all(rec.dtype[name] == np.float64 for name in rec.dtype.names)
    for name in ModelParams.model_fields:
        assert rec[0][name] == float(getattr(p, name)), name


@pytest.mark.parametrize(("fields", "fragment"), [
    ({"m_h": -1.0}, "m_h"),
    ({"J_o": 0.0}, "J_o"),
    ({"k_c": math.inf}, "k_c"),
    ({"b_h": math.nan}, "b_h"),
    ({"theta_min_deg": 130.0}, "theta_min_deg (130.0) must be below theta_max_deg"),
    ({"theta_min_deg": 50.0, "theta_max_deg": 20.0}, "theta_min_deg"),
    ({"emg_band_hi_hz": 600.0}, "Nyquist"),
    ({"emg_band_hi_hz": 500.0}, "Nyquist"),
    ({"emg_band_lo_hz": 300.0, "emg_band_hi_hz": 200.0}, "emg_band_lo_hz < emg_band_hi_hz"),
    ({"envelope_hz": 80.0}, "envelope_hz"),
    ({"m_h": True}, "m_h"),
    ({"daq_bits": True}, "daq_bits"),
    ({"daq_bits": 11.5}, "daq_bits"),
    ({"k_c": "3000"}, "k_c"),
    ({"c_0": 1.5}, "c_0"),
    ({"delay_s": 0.5}, "delay_s"),
    ({"m_hh": 1.0}, "m_hh"),
])
def test_bad_parameters_are_rejected_with_a_message_naming_them(fields, fragment) -> None:
    with pytest.raises(ValidationError) as info:
        ModelParams(**fields)
    assert fragment in str(info.value)


def test_params_are_frozen() -> None:
    p = ModelParams()
    with pytest.raises(ValidationError):
        p.m_h = 2.0  # type: ignore[misc]


@pytest.mark.parametrize("fields", [{"J_h": 1e-5}, {"k_c": 1e8}])
def test_accepted_parameters_simulate_finitely(fields) -> None:
    with pytest.raises(ValidationError, match="too fast for the 1 kHz integration"):
        ModelParams(**fields)
    # The limit itself: the stiffest accepted cuff still simulates finitely.
    p = ModelParams(k_c=0.49e3 ** 2 * 0.071 / 0.15 ** 2 * 0.99)
    tel = SimulatedDevice("vertical", p, seed=0).advance(3000)
    assert np.isfinite(tel).all()


# --- mechanics: energy, end stops, limits --------------------------------------------------


@pytest.mark.parametrize("cos_phi", [0.0, 1.0])
def test_passive_system_without_servo_integral_never_gains_energy(cos_phi) -> None:
    """Standby motor with K_iv = 0 is a pure damper; passive human: E never increases."""
    p = ModelParams(K_iv=0.0)
    s = make_state(p, 60.0, omega_h=2.0, omega_o=-1.0)
    s["theta_o"] += math.radians(3.0)  # cuff spring pre-stretched
    e = energy_trace(p, s, make_plan(3000, 60.0, cos_phi, **PASSIVE), cos_phi)
    assert e[0] > 0.2
    assert np.max(np.diff(e)) <= 1e-12 * e[0]
    if cos_phi == 0.0:
        assert e[-1] < 1e-3 * e[0]  # horizontal plane: it all dissipates


@pytest.mark.parametrize("cos_phi", [0.0, 1.0])
def test_passive_system_with_standby_servo_stays_below_initial_energy(cos_phi) -> None:
    """With the default PI servo holding (its integral acts as a spring that starts relaxed),
    the mechanical energy may trade with the servo's store but never exceed the start."""
    p = ModelParams()
    s = make_state(p, 60.0, omega_h=2.0, omega_o=-1.0)
    s["theta_o"] += math.radians(3.0)
    e = energy_trace(p, s, make_plan(3000, 60.0, cos_phi, **PASSIVE), cos_phi)
    assert np.max(e) <= e[0] * (1.0 + 1e-9)
    assert np.all(np.isfinite(e))


def test_passive_impact_on_the_end_stop_dissipates() -> None:
    """Thrown into the flexion stop (horizontal plane, passive): stop springs included,
    energy does not grow and the bodies come back inside the range."""
    p = ModelParams(K_iv=0.0)
    s = make_state(p, 120.0, omega_h=4.0, omega_o=4.0)
    e = energy_trace(p, s, make_plan(2000, 120.0, 0.0, **PASSIVE), 0.0)
    assert np.max(np.diff(e)) <= 1e-12 * e[0]
    assert math.degrees(s[0]["theta_h"]) <= p.theta_max_deg + 0.5


@pytest.mark.parametrize("mode", M.MODES)
@pytest.mark.parametrize("cos_phi", [0.0, 1.0])
def test_angles_stay_in_the_elbow_range_under_maximal_drive(mode, cos_phi) -> None:
    """3 s of maximal bicep then 3 s of maximal tricep (activation overrides 1.0)."""
    p = ModelParams()
    s = make_state(p, 60.0, mode=M.MODES.index(mode), env_max_b=0.9, env_max_t=0.9)
    plan = np.concatenate([make_plan(3000, 60.0, cos_phi, 1.0, 0.0),
                           make_plan(3000, 60.0, cos_phi, 0.0, 1.0)])
    tel = run(p, s, plan, np.random.default_rng(0).standard_normal((6000, 4)))
    tol = 5.0  # degrees of soft end-stop penetration allowed (measured up to ~4.6)
    for name in ("theta_deg", "theta_h_deg"):
        th = col(tel, name)
        assert th.min() >= p.theta_min_deg - tol and th.max() <= p.theta_max_deg + tol, name
    # flexion drive reaches the flexion stop, extension drive the extension stop
    assert col(tel, "theta_h_deg")[2900] > p.theta_max_deg - tol
    assert col(tel, "theta_h_deg")[-1] < p.theta_min_deg + tol
    assert np.all(np.abs(col(tel, "omega_cmd_dps")) <= p.omega_max_dps)


@pytest.mark.parametrize("movement", M.MOVEMENTS)
def test_servo_drags_a_passive_arm_within_speed_limit_and_stops_at_the_end(movement) -> None:
    """A huge bicep effort (env_max tiny) with a passive arm: the shell moves at the commanded
    speed (servo overshoot bounded) and stops at the flexion end."""
    p = ModelParams()
    s = make_state(p, 60.0, mode=M.MODE_DUAL, movement=M.MOVEMENTS.index(movement),
                   env_max_b=0.01)
    tel = run(p, s, make_plan(4000, 60.0, 0.0, **PASSIVE),
              np.random.default_rng(1).standard_normal((4000, 4)))
    w, w_cmd = col(tel, "omega_dps"), col(tel, "omega_cmd_dps")
    assert np.all(w_cmd >= 0.0) and np.all(w_cmd <= p.omega_max_dps)
    commanded = w_cmd > 0
    assert commanded.mean() > 0.9
    assert np.max(np.abs(w)) <= 1.15 * np.max(w_cmd)  # PI step overshoot (measured ~12 %)
    steady = commanded & (np.arange(len(w)) > 300) & (col(tel, "theta_deg") < 120.0)
    assert abs(np.mean(w[steady]) - np.mean(w_cmd[steady])) < 0.03 * np.mean(w_cmd[steady])
    # the command is dropped at the range end: the servo does not push into the stop
    assert p.theta_max_deg - 0.5 < col(tel, "theta_deg")[-1] < p.theta_max_deg + 0.5
    assert np.max(col(tel, "theta_deg")) < p.theta_max_deg + 1.0
    assert abs(w[-1]) < 1.0


@pytest.mark.parametrize("task_name", ["vertical", "horizontal", "push"])
def test_motor_torque_never_exceeds_tau_max_in_a_task(task_name) -> None:
    p = ModelParams()
    dev = SimulatedDevice(task_name, p, seed=2)
    dev.calibrate()
    omega0 = math.degrees(float(dev._s["omega_o"][0]))
    tel = dev.advance(20000)
    tau = motor_torque(tel, p, math.cos(math.radians(dev.task.phi_deg)), omega0)
    th = col(tel, "theta_deg")
    inside = (th > p.theta_min_deg + 1.0) & (th < p.theta_max_deg - 1.0)
    inside[0] = False
    assert inside.sum() > 15000
    assert np.max(np.abs(tau[inside])) <= p.tau_max + 0.01
    assert np.max(np.abs(tau[inside])) > 0.5 * p.tau_max  # the check sees real torques
    assert np.max(np.abs(col(tel, "omega_cmd_dps"))) <= p.omega_max_dps


def test_motor_torque_saturates_at_tau_max_when_the_wearer_overpowers_it() -> None:
    """Standby servo holding against a maximal bicep in the horizontal plane."""
    p = ModelParams()
    s = make_state(p, 30.0)
    tel = run(p, s, make_plan(600, 30.0, 0.0, 1.0, 0.0))
    tau = motor_torque(tel, p, 0.0, 0.0)[1:]
    th = col(tel, "theta_deg")[1:]
    tau = tau[th < p.theta_max_deg - 1.0]
    assert np.min(tau) == pytest.approx(-p.tau_max, abs=0.01)
    assert np.max(np.abs(tau)) <= p.tau_max + 0.01


def test_flexion_is_positive_and_gravity_extends_a_passive_arm() -> None:
    p = ModelParams(K_iv=0.0)
    s = make_state(p, 60.0)
    up = run(p, s.copy(), make_plan(300, 60.0, 0.0, 0.8, 0.0))
    down = run(p, s.copy(), make_plan(300, 60.0, 0.0, 0.0, 0.8))
    assert col(up, "theta_h_deg")[-1] > 65.0 and col(down, "theta_h_deg")[-1] < 55.0
    pv = ModelParams(K_pv=0.01, K_iv=0.0)  # motor nearly limp
    fall = run(pv, make_state(pv, 90.0), make_plan(1500, 90.0, 1.0, **PASSIVE))
    assert col(fall, "theta_h_deg")[-1] < 45.0


def test_activation_time_constants() -> None:
    p = ModelParams()
    s = make_state(p)
    tel = run(p, s, np.concatenate([make_plan(200, ov_b=1.0, ov_t=0.0),
                                    make_plan(200, ov_b=0.0, ov_t=0.0)]))
    act = col(tel, "act_b")
    assert act[9] == pytest.approx(1.0 - (1.0 - M.DT / p.tau_act_up) ** 10)  # ~63 % at 10 ms
    assert 0.6 < act[9] < 0.7 and act[199] > 0.999
    assert 0.33 < act[199 + 40] < 0.40  # 40 ms down to ~37 %
    assert np.all(col(tel, "act_t") == 0.0)


def test_time_and_step_counter_advance_by_one_ms() -> None:
    p = ModelParams()
    s = make_state(p)
    tel = run(p, s, make_plan(2500))
    assert col(tel, "t")[0] == 0.0
    assert np.allclose(np.diff(col(tel, "t")), M.DT, atol=1e-12)
    assert s[0]["k"] == 2500 and s[0]["t"] == pytest.approx(2.5, abs=1e-12)


# --- device decision ----------------------------------------------------------------------


def _decision(e_b: float, e_t: float, mode: str, movement: str, thr_b: float = 20.0,
              thr_t: float = 30.0, **params: float) -> tuple[float, float, float, float]:
    p = ModelParams(**params)
    s = make_state(p, mode=M.MODES.index(mode), movement=M.MOVEMENTS.index(movement),
                   threshold_b=thr_b, threshold_t=thr_t)
    return M.command_speed(e_b, e_t, s[0], pack(p)[0])


def test_effort_formula() -> None:
    assert M.effort(0.25, 0.5, 10.0) == pytest.approx(50.0)
    assert M.effort(0.25, 0.5, 5.0) == pytest.approx(25.0)
    assert M.effort(0.25, 0.5, 20.0) == 100.0
    assert M.effort(0.5, 0.5, 20.0) == 100.0  # clipped
    assert M.effort(0.0, 0.5, 20.0) == 0.0
    assert M.effort(0.1, 1.0, 0.2) == pytest.approx(0.2)


@pytest.mark.parametrize(("movement", "speed"), [
    ("constant", 45.0), ("proportional", 1.5 * 30.0), ("exponential", 1.5 * 30.0 ** 2 / 100)])
def test_speed_law_per_movement_type(movement, speed) -> None:
    w, de, dom, mov = _decision(40.0, 10.0, "dual", movement)
    assert (de, dom, mov) == (30.0, 1.0, 1.0)
    assert w == pytest.approx(speed)
    w, de, dom, mov = _decision(10.0, 50.0, "dual", movement)  # tricep: 40 > 30
    assert (de, dom, mov) == (40.0, -1.0, -1.0)
    expected = {"constant": 45.0, "proportional": 60.0, "exponential": 24.0}[movement]
    assert w == pytest.approx(-expected)


@pytest.mark.parametrize("movement", ["proportional", "exponential"])
def test_speed_saturates_at_omega_max(movement) -> None:
    w, *_ = _decision(100.0, 0.0, "dual", movement)
    assert w == 90.0
    w, *_ = _decision(100.0, 0.0, "dual", movement, omega_max_dps=40.0)
    assert w == 40.0
    w, *_ = _decision(100.0, 0.0, "dual", "constant", omega_max_dps=40.0)
    assert w == 40.0


def test_threshold_is_strict_and_per_dominant_muscle() -> None:
    assert _decision(30.0, 10.0, "dual", "constant")[0] == 0.0  # ΔE = 20 = threshold_b
    assert _decision(30.5, 10.0, "dual", "constant")[0] == 45.0
    assert _decision(10.0, 40.0, "dual", "constant")[0] == 0.0  # ΔE = 30 = threshold_t
    assert _decision(10.0, 40.5, "dual", "constant")[0] == -45.0
    # a ΔE of 25 moves the bicep (threshold 20) but not the tricep (threshold 30)
    assert _decision(35.0, 10.0, "dual", "constant")[3] == 1.0
    assert _decision(10.0, 35.0, "dual", "constant")[3] == 0.0


def test_modes_gate_the_muscles() -> None:
    for e_b, e_t in ((80.0, 5.0), (5.0, 80.0), (60.0, 60.0), (100.0, 100.0)):
        assert _decision(e_b, e_t, "standby", "proportional") == (0.0, 0.0, 0.0, 0.0)
    # bicep mode ignores the tricep: ΔE = E_b, never extends
    w, de, dom, _ = _decision(50.0, 45.0, "bicep", "proportional")
    assert (de, dom) == (50.0, 1.0) and w == pytest.approx(75.0)
    assert _decision(5.0, 80.0, "bicep", "proportional")[0] == 0.0
    # tricep mode ignores the bicep: ΔE = E_t, never flexes
    w, de, dom, _ = _decision(45.0, 50.0, "tricep", "proportional")
    assert (de, dom) == (50.0, -1.0) and w == pytest.approx(-75.0)
    assert _decision(80.0, 5.0, "tricep", "proportional")[0] == 0.0
    # dual: co-contraction cancels
    assert _decision(60.0, 60.0, "dual", "proportional")[0] == 0.0


# --- sEMG and envelopes ---------------------------------------------------------------------


def _emg(act_b: float, act_t: float, n: int = 20000, seed: int = 0,
         **params: float) -> np.ndarray:
    """Telemetry with activations held by the overrides (started at their targets)."""
    p = ModelParams(**params)
    s = make_state(p, act_b=act_b, act_t=act_t)
    rng = np.random.default_rng(seed)
    return run(p, s, make_plan(n, ov_b=act_b, ov_t=act_t), rng.standard_normal((n, 4)))[2000:]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


def test_emg_is_band_limited_to_20_450_hz() -> None:
    x = col(_emg(0.5, 0.0, n=60000), "emg_raw_b")
    f, pxx = signal.welch(x, fs=1000.0, nperseg=2048)
    in_band = (f >= 40) & (f <= 400)
    ref = np.median(pxx[in_band])
    assert np.max(pxx[f <= 5.0]) < 0.05 * ref
    assert np.max(pxx[f >= 495.0]) < 0.05 * ref
    power = pxx.sum()
    assert pxx[(f >= 20) & (f <= 450)].sum() > 0.85 * power
    assert abs(np.mean(x)) < 0.02 * _rms(x)


@pytest.mark.parametrize("act", [0.1, 0.4, 0.9])
def test_emg_amplitude_follows_activation(act) -> None:
    tel = _emg(act, 0.0)
    floor = ModelParams().emg_noise_floor
    assert _rms(col(tel, "emg_raw_b")) == pytest.approx(math.hypot(act, floor), rel=0.05)
    # envelope = low-passed rectified signal: mean |x| of Gaussian noise is sqrt(2/π) σ
    env = col(tel, "env_b")
    assert np.mean(env) == pytest.approx(math.sqrt(2 / math.pi) * math.hypot(act, floor),
                                         rel=0.05)
    assert np.std(env) < 0.25 * np.mean(env) < np.std(col(tel, "emg_raw_b"))
    assert np.all(env >= 0.0)


def test_crosstalk_and_noise_floor() -> None:
    p = ModelParams()
    only_t = _emg(0.0, 0.6)
    assert _rms(col(only_t, "emg_raw_b")) == pytest.approx(
        math.hypot(p.emg_crosstalk * 0.6, p.emg_noise_floor), rel=0.05)
    assert np.corrcoef(col(only_t, "emg_raw_b"), col(only_t, "emg_raw_t"))[0, 1] > 0.5
    quiet = _emg(0.0, 0.0)
    for m in "bt":
        assert _rms(col(quiet, f"emg_raw_{m}")) == pytest.approx(p.emg_noise_floor, rel=0.05)
    assert abs(np.corrcoef(col(quiet, "emg_raw_b"), col(quiet, "emg_raw_t"))[0, 1]) < 0.05
    no_xt = _emg(0.0, 0.6, emg_crosstalk=0.0, emg_noise_floor=0.02)
    assert _rms(col(no_xt, "emg_raw_b")) == pytest.approx(0.02, rel=0.05)


def test_envelope_lags_an_activation_step() -> None:
    p = ModelParams()
    s = make_state(p)
    rng = np.random.default_rng(3)
    n = 3000
    tel = run(p, s, np.concatenate([make_plan(1000, ov_b=0.0, ov_t=0.0),
                                    make_plan(n - 1000, ov_b=0.8, ov_t=0.0)]),
              rng.standard_normal((n, 4)))
    env = col(tel, "env_b")
    final = np.mean(env[2000:])
    assert env[1000 + 20] < 0.3 * final  # a 3 Hz low-pass has not caught up after 20 ms
    assert env[1000 + 400] > 0.8 * final


# --- pressure pads and encoder ---------------------------------------------------------------


def test_pad_voltage_chain() -> None:
    p = ModelParams()
    rec = pack(p)[0]
    lsb = 2.0 * p.daq_range_v / 2 ** p.daq_bits
    forces = np.concatenate([np.linspace(0.0, 20.0, 401), np.linspace(20.0, 600.0, 581)])
    v = np.array([M.pad_voltage(float(f), rec) for f in forces])
    assert M.pad_voltage(0.0, rec) == 0.0 and M.pad_voltage(-5.0, rec) == 0.0
    assert np.all(np.diff(v) >= 0.0)  # monotone
    assert v[forces == 1.0][0] < v[forces == 10.0][0] < v[forces == 100.0][0]
    assert np.allclose(v / lsb, np.round(v / lsb), atol=1e-9)  # on the DAQ grid
    sat = M.pad_voltage(p.fsr_f_sat, rec)
    assert all(M.pad_voltage(f, rec) == sat for f in (p.fsr_f_sat + 1.0, 1000.0, 1e6))
    assert M.pad_voltage(0.9 * p.fsr_f_sat, rec) < sat
    assert sat < p.supply_v
    # the power law through the divider, before quantization
    r = p.fsr_k * 10.0 ** (-p.fsr_alpha)
    ideal = p.supply_v * p.divider_r_kohm / (p.divider_r_kohm + r)
    assert abs(M.pad_voltage(10.0, rec) - ideal) <= lsb / 2 + 1e-12


def test_pads_rest_at_the_preload_voltage_with_lag() -> None:
    p = ModelParams(f_pre=6.0)
    rec = pack(p)[0]
    s = make_state(p)  # pads start unloaded (0 N)
    tel = run(p, s, make_plan(200, **PASSIVE))
    rest_v = M.pad_voltage(p.f_pre, rec)
    for m in "bt":
        v = col(tel, f"pressure_{m}_v")
        assert v[0] < 0.5 * rest_v  # first-order lag (5 ms)
        assert np.all(np.diff(v) >= 0.0)
        assert np.all(v[50:] == rest_v)


def test_pad_voltages_follow_the_cuff_force_through_the_lag() -> None:
    """Replay the pad model from the telemetry's cuff force: F_b = max(0, F_pre − F_c),
    F_t = max(0, F_pre + F_c), first-order lag, then the voltage chain."""
    p = ModelParams()
    rec = pack(p)[0]
    dev = SimulatedDevice("vertical", p, seed=5)
    pads = {"b": float(dev._s["pad_b"][0]), "t": float(dev._s["pad_t"][0])}
    tel = dev.advance(12000)
    fc = col(tel, "force_cuff_n")
    a = M.DT / (p.fsr_tau_s + M.DT)
    lsb = 2.0 * p.daq_range_v / 2 ** p.daq_bits
    for m, sign in (("b", -1.0), ("t", 1.0)):
        f = pads[m]
        expected = np.empty(len(fc))
        for k, fck in enumerate(fc):
            f += a * (max(0.0, p.f_pre + sign * fck) - f)
            expected[k] = M.pad_voltage(f, rec)
        got = col(tel, f"pressure_{m}_v")
        assert np.max(np.abs(got - expected)) <= lsb + 1e-12
        assert np.mean(got == expected) > 0.999
    # sides: the forearm pushing ahead into flexion (F_c < 0) presses the bicep-side pad
    rest = M.pad_voltage(p.f_pre, rec)
    pb, pt = col(tel, "pressure_b_v"), col(tel, "pressure_t_v")
    assert np.all(pb[fc < -5.0] > rest) and np.all(pt[fc < -5.0] < rest)
    assert np.all(pt[fc > 5.0] > rest) and np.all(pb[fc > 5.0] < rest)
    assert (fc < -5.0).sum() > 500 and (fc > 5.0).sum() > 500


def test_encoder_quantizes_the_shell_angle() -> None:
    p = ModelParams(encoder_counts=1024)
    s = make_state(p, 47.3)
    tel = run(p, s, make_plan(800, 47.3, 0.0, 0.6, 0.0))
    lsb = 360.0 / p.encoder_counts
    th = col(tel, "theta_deg")
    assert np.allclose(th / lsb, np.round(th / lsb), atol=1e-9)
    assert abs(th[-1] - math.degrees(float(s[0]["theta_o"]))) <= lsb / 2 + 1e-9
    assert len(np.unique(th)) > 10  # it moved, and the reading followed
