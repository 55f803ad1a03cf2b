"""The compiled MyoPro 2 + wearer + sensor model: the one copy of the model's equations.

``advance`` integrates the model for n steps of 1 ms (semi-implicit Euler) from a state
record, writing one telemetry row per step. The offline experiment and the real-time device
both call it, chunk by chunk; settings (gains, thresholds, mode, movement type) live in the
state record and may change between chunks.

Bodies on the elbow axis (angles in rad, flexion positive, 0 = fully extended):

    forearm  J_h θ̈_h = τ_mus − b_h θ̇_h − m_h g l_h sin θ_h cos φ + τ_c + τ_ext + τ_stop,h
    shell    J_o θ̈_o = τ_mot − τ_c − m_o g l_o sin θ_o cos φ + τ_stop,o
    cuff     F_c = k_c r_c (θ_o − θ_h) + b_c r_c (θ̇_o − θ̇_h),   τ_c = r_c F_c
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from core_fuzzy.intention import intention_step

DT = 0.001  # s: the device rate is 1 kHz
DELAY_BUF = 256  # samples of forearm history kept for the delayed human feedback

MODES = ("standby", "bicep", "tricep", "dual")
MOVEMENTS = ("constant", "proportional", "exponential")
MODE_STANDBY, MODE_BICEP, MODE_TRICEP, MODE_DUAL = 0, 1, 2, 3
MOVE_CONSTANT, MOVE_PROPORTIONAL, MOVE_EXPONENTIAL = 0, 1, 2

#: Telemetry channels written per step, in this order (DESIGN.md's frame plus model truth).
CHANNELS = (
    "t", "theta_deg", "theta_target_deg", "omega_dps", "emg_raw_b", "emg_raw_t", "env_b",
    "env_t", "effort_b", "effort_t", "delta_e", "dominant", "i_h", "gain_b", "gain_t",
    "threshold_b", "threshold_t", "pressure_b_v", "pressure_t_v", "moving", "theta_h_deg",
    "force_cuff_n", "act_b", "act_t", "intent_true", "omega_cmd_dps",
)
_CH = {name: i for i, name in enumerate(CHANNELS)}
C_T, C_THETA, C_TARGET, C_OMEGA = _CH["t"], _CH["theta_deg"], _CH["theta_target_deg"], \
    _CH["omega_dps"]
C_EMG_B, C_EMG_T, C_ENV_B, C_ENV_T = _CH["emg_raw_b"], _CH["emg_raw_t"], _CH["env_b"], \
    _CH["env_t"]
C_EFF_B, C_EFF_T, C_DE, C_DOM, C_IH = _CH["effort_b"], _CH["effort_t"], _CH["delta_e"], \
    _CH["dominant"], _CH["i_h"]
C_G_B, C_G_T, C_TH_B, C_TH_T = _CH["gain_b"], _CH["gain_t"], _CH["threshold_b"], \
    _CH["threshold_t"]
C_P_B, C_P_T, C_MOV, C_THETA_H = _CH["pressure_b_v"], _CH["pressure_t_v"], _CH["moving"], \
    _CH["theta_h_deg"]
C_FC, C_ACT_B, C_ACT_T, C_INTENT, C_WCMD = _CH["force_cuff_n"], _CH["act_b"], _CH["act_t"], \
    _CH["intent_true"], _CH["omega_cmd_dps"]

#: Plan channels per step: the person's reference, external load, task plane, overrides.
PLAN = ("theta_ref", "omega_ref", "tau_ext", "cos_phi", "override_b", "override_t", "intent")
P_REF, P_WREF, P_TEXT, P_COSPHI, P_OVB, P_OVT, P_INTENT = range(len(PLAN))
#: Noise channels per step: white unit-variance sources for the sEMG (muscle b, t; floor b,
#: t), band-limited inside ``advance``.
NOISE = ("src_b", "src_t", "floor_b", "floor_t")

STATE_DTYPE = np.dtype([
    ("t", np.float64), ("k", np.float64),
    ("theta_h", np.float64), ("omega_h", np.float64),
    ("theta_o", np.float64), ("omega_o", np.float64),
    ("servo_int", np.float64), ("act_b", np.float64), ("act_t", np.float64),
    ("hum_int", np.float64), ("tau_net", np.float64),
    ("env_b", np.float64), ("env_t", np.float64), ("zenv", np.float64, (2, 2)),
    ("zbp", np.float64, (4, 2, 2)), ("bp_scale", np.float64),
    ("pad_b", np.float64), ("pad_t", np.float64),
    ("i_h", np.float64), ("latched", np.float64), ("moving", np.float64),
    ("gain_b", np.float64), ("gain_t", np.float64),
    ("threshold_b", np.float64), ("threshold_t", np.float64),
    ("mode", np.float64), ("movement", np.float64),
    ("env_max_b", np.float64), ("env_max_t", np.float64),
    ("theta_i", np.float64), ("width_i", np.float64), ("alpha_i", np.float64),
    ("hist", np.float64, (DELAY_BUF, 2)),
])


@nb.njit(cache=True)
def _stop_torque(theta: float, omega: float, lo: float, hi: float, k: float,
                 b: float) -> float:
    if theta < lo:
        return k * (lo - theta) - b * min(omega, 0.0)
    if theta > hi:
        return k * (hi - theta) - b * max(omega, 0.0)
    return 0.0


@nb.njit(cache=True)
def _biquad(x: float, sos: np.ndarray, z: np.ndarray) -> float:
    """One sample through a second-order section (transposed direct form II)."""
    y = sos[0] * x + z[0]
    z[0] = sos[1] * x - sos[4] * y + z[1]
    z[1] = sos[2] * x - sos[5] * y
    return y


@nb.njit(cache=True)
def _band(x: float, sos: np.ndarray, z: np.ndarray) -> float:
    """x through cascaded second-order sections (rows of sos, states rows of z)."""
    for i in range(sos.shape[0]):
        x = _biquad(x, sos[i], z[i])
    return x


@nb.njit(cache=True)
def pad_voltage(force: float, p: np.ndarray) -> float:
    """FSR force (N) -> resistance (power law, open-circuit cap, saturation) -> divider
    voltage -> DAQ quantization."""
    f = min(max(force, 0.0), p.fsr_f_sat)
    r_open = p.fsr_r_open
    r = r_open if f <= 0.0 else min(p.fsr_k * f ** (-p.fsr_alpha), r_open)
    v = p.supply_v * p.divider_r_kohm / (p.divider_r_kohm + r)
    lsb = 2.0 * p.daq_range_v / 2.0 ** p.daq_bits
    return round(v / lsb) * lsb


@nb.njit(cache=True)
def effort(env: float, env_max: float, gain: float) -> float:
    """E = clip(100 (G / 10) env / env_max, 0, 100), in %."""
    return min(max(100.0 * (gain / 10.0) * env / env_max, 0.0), 100.0)


@nb.njit(cache=True)
def command_speed(e_b: float, e_t: float, s: np.ndarray, p: np.ndarray) -> tuple[float, float,
                                                                             float, float]:
    """The device's decision: (ω_cmd in deg/s, ΔE, dominant ±1, moving ±1/0)."""
    mode = s.mode
    if mode == MODE_STANDBY:
        return 0.0, 0.0, 0.0, 0.0
    if mode == MODE_BICEP:
        e_t = 0.0
    elif mode == MODE_TRICEP:
        e_b = 0.0
    dominant = 1.0 if e_b >= e_t else -1.0
    de = abs(e_b - e_t)
    threshold = s.threshold_b if dominant > 0 else s.threshold_t
    if de <= threshold:
        return 0.0, de, dominant, 0.0
    mv = s.movement
    if mv == MOVE_CONSTANT:
        speed = p.speed_const_dps
    elif mv == MOVE_PROPORTIONAL:
        speed = p.k_p * de
    else:
        speed = p.k_p * de * de / 100.0
    speed = min(speed, p.omega_max_dps)
    return dominant * speed, de, dominant, dominant


@nb.njit(cache=True)
def advance(params: np.ndarray, state: np.ndarray, plan: np.ndarray, noise: np.ndarray,
            sos_bp: np.ndarray, sos_env: np.ndarray, out: np.ndarray) -> None:
    """Integrate ``out.shape[0]`` steps from the one-record arrays params and state (state is
    updated in place); plan and white noise have one row per step; sos_bp (two sections)
    band-limits the noise, sos_env (one section) low-passes the rectified sEMG."""
    p = params[0]
    s = state[0]
    n = out.shape[0]
    dt = DT
    lo = math.radians(p.theta_min_deg)
    hi = math.radians(p.theta_max_deg)
    d_samples = min(round(p.delay_s / dt), DELAY_BUF - 1)
    enc = 2.0 * math.pi / p.encoder_counts
    w_max = math.radians(p.omega_max_dps)
    for j in range(n):
        k = int(s.k)
        t = s.t
        cos_phi = plan[j, P_COSPHI]
        # --- sensors: sEMG (activation-modulated band-limited noise) and envelopes
        src0 = _band(noise[j, 0], sos_bp, s.zbp[0]) * s.bp_scale
        src1 = _band(noise[j, 1], sos_bp, s.zbp[1]) * s.bp_scale
        src2 = _band(noise[j, 2], sos_bp, s.zbp[2]) * s.bp_scale
        src3 = _band(noise[j, 3], sos_bp, s.zbp[3]) * s.bp_scale
        emg_b = (s.act_b * src0 + p.emg_crosstalk * s.act_t * src1
                 + p.emg_noise_floor * src2)
        emg_t = (s.act_t * src1 + p.emg_crosstalk * s.act_b * src0
                 + p.emg_noise_floor * src3)
        s.env_b = max(_biquad(abs(emg_b), sos_env, s.zenv[0]), 0.0)
        s.env_t = max(_biquad(abs(emg_t), sos_env, s.zenv[1]), 0.0)
        # --- device: efforts, decision, velocity servo
        e_b = effort(s.env_b, s.env_max_b, s.gain_b)
        e_t = effort(s.env_t, s.env_max_t, s.gain_t)
        w_cmd_dps, de, dominant, moving = command_speed(e_b, e_t, s, p)
        if moving != 0.0:
            s.latched = moving
        w_cmd = math.radians(w_cmd_dps)
        if (s.theta_o >= hi and w_cmd > 0.0) or (s.theta_o <= lo and w_cmd < 0.0):
            w_cmd = 0.0
        w_cmd = min(max(w_cmd, -w_max), w_max)
        err_w = w_cmd - s.omega_o
        tau_mot = p.K_pv * err_w + p.K_iv * s.servo_int
        if abs(tau_mot) > p.tau_max:
            tau_mot = math.copysign(p.tau_max, tau_mot)
            # anti-windup: integrate only when it pulls the torque back inside the limit
            if err_w * tau_mot < 0.0:
                s.servo_int += err_w * dt
        else:
            s.servo_int += err_w * dt
        # --- intention from pre-gain normalized envelopes (latched dominant first)
        nb_ = s.env_b / s.env_max_b
        nt_ = s.env_t / s.env_max_t
        if s.latched < 0.0 or (s.latched == 0.0 and nt_ > nb_):
            s.i_h = intention_step(s.i_h, nt_, nb_, s.theta_i, s.width_i, s.alpha_i)
        else:
            s.i_h = intention_step(s.i_h, nb_, nt_, s.theta_i, s.width_i, s.alpha_i)
        # --- human: delayed PD + leaky integral around the plan, stiffness rising with torque
        slot = k % DELAY_BUF
        s.hist[slot, 0] = s.theta_h
        s.hist[slot, 1] = s.omega_h
        old = (k - d_samples) % DELAY_BUF if k >= d_samples else 0
        th_seen = s.hist[old, 0] if k >= d_samples else s.theta_h
        w_seen = s.hist[old, 1] if k >= d_samples else s.omega_h
        err = plan[j, P_REF] - th_seen
        overridden = plan[j, P_OVB] >= 0.0 or plan[j, P_OVT] >= 0.0
        # A person told to rest or to contract maximally is not tracking: no integral build-up.
        s.hum_int = 0.0 if overridden else s.hum_int + dt * (err - s.hum_int / p.tau_z)
        tau_ff = (p.gravity_ff * p.m_h * p.g * p.l_h * math.sin(plan[j, P_REF]) * cos_phi
                  + plan[j, P_TEXT])
        # Stiffness rises with the background (anticipated) torque, not with its own output.
        stiff = p.K_0 + p.K_tau * abs(tau_ff)
        tremor = p.tremor_amp * math.sin(2.0 * math.pi * p.tremor_hz * t)
        tau_net = (tau_ff + stiff * err + p.B_h * (plan[j, P_WREF] - w_seen)
                   + p.K_i * s.hum_int + tremor)
        s.tau_net = min(max(tau_net, -2.0 * p.strength), 2.0 * p.strength)
        u = s.tau_net / p.strength
        cc = p.c_0 + p.rho * abs(u)
        target_b = min(1.0, max(u, 0.0) + cc)
        target_t = min(1.0, max(-u, 0.0) + cc)
        if plan[j, P_OVB] >= 0.0:
            target_b = plan[j, P_OVB]
        if plan[j, P_OVT] >= 0.0:
            target_t = plan[j, P_OVT]
        tb = p.tau_act_up if target_b > s.act_b else p.tau_act_down
        tt = p.tau_act_up if target_t > s.act_t else p.tau_act_down
        s.act_b += dt * (target_b - s.act_b) / tb
        s.act_t += dt * (target_t - s.act_t) / tt
        tau_mus = p.strength * (s.act_b - s.act_t)
        # --- mechanics: cuff coupling, gravity, end stops; semi-implicit Euler
        f_c = (p.k_c * p.r_c * (s.theta_o - s.theta_h)
               + p.b_c * p.r_c * (s.omega_o - s.omega_h))
        tau_c = p.r_c * f_c
        acc_h = (tau_mus - p.b_h * s.omega_h
                 - p.m_h * p.g * p.l_h * math.sin(s.theta_h) * cos_phi + tau_c
                 + plan[j, P_TEXT]
                 + _stop_torque(s.theta_h, s.omega_h, lo, hi, p.k_stop, p.b_stop)) / p.J_h
        acc_o = (tau_mot - tau_c - p.m_o * p.g * p.l_o * math.sin(s.theta_o) * cos_phi
                 + _stop_torque(s.theta_o, s.omega_o, lo, hi, p.k_stop, p.b_stop)) / p.J_o
        s.omega_h += dt * acc_h
        s.omega_o += dt * acc_o
        s.theta_h += dt * s.omega_h
        s.theta_o += dt * s.omega_o
        # --- pressure pads on opposite sides of the cuff, with lag
        a_pad = dt / (p.fsr_tau_s + dt)
        s.pad_b += a_pad * (max(0.0, p.f_pre - f_c) - s.pad_b)
        s.pad_t += a_pad * (max(0.0, p.f_pre + f_c) - s.pad_t)
        # --- telemetry row
        row = out[j]
        row[C_T] = t
        row[C_THETA] = math.degrees(round(s.theta_o / enc) * enc)
        row[C_TARGET] = math.degrees(plan[j, P_REF])
        row[C_OMEGA] = math.degrees(s.omega_o)
        row[C_EMG_B] = emg_b
        row[C_EMG_T] = emg_t
        row[C_ENV_B] = s.env_b
        row[C_ENV_T] = s.env_t
        row[C_EFF_B] = e_b
        row[C_EFF_T] = e_t
        row[C_DE] = de
        row[C_DOM] = dominant
        row[C_IH] = s.i_h
        row[C_G_B] = s.gain_b
        row[C_G_T] = s.gain_t
        row[C_TH_B] = s.threshold_b
        row[C_TH_T] = s.threshold_t
        row[C_P_B] = pad_voltage(s.pad_b, p)
        row[C_P_T] = pad_voltage(s.pad_t, p)
        row[C_MOV] = moving
        row[C_THETA_H] = math.degrees(s.theta_h)
        row[C_FC] = f_c
        row[C_ACT_B] = s.act_b
        row[C_ACT_T] = s.act_t
        row[C_INTENT] = plan[j, P_INTENT]
        row[C_WCMD] = w_cmd_dps
        s.k = k + 1
        s.t = (k + 1) * dt  # from the step count: no drift over hours
