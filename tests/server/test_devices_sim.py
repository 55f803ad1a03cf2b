"""SimDevice: the simulated MyoPro 2 behind the session's Device interface."""

from __future__ import annotations

import time

import numpy as np
import pytest

from server.devices.base import CalibrationResult, Device
from server.devices.sim import SimDevice
from sim_device.model import CHANNELS, MODES, MOVEMENTS
from sim_device.patients import virtual_patient
from sim_device.settings import DeviceSettings
from sim_device.tasks import SCENARIOS

COL = {c: i for i, c in enumerate(CHANNELS)}


def fast(**kw) -> SimDevice:
    return SimDevice(realtime_calibration=False, **kw)


def test_is_a_device_with_the_model_channels():
    d = fast()
    assert isinstance(d, Device)
    assert d.kind == "sim" and d.rate_hz == 1000 and d.channels == CHANNELS
    rows = d.read(250)
    assert rows.shape == (250, len(CHANNELS)) and rows.dtype == np.float64
    assert np.allclose(np.diff(rows[:, COL["t"]]), 0.001)
    more = d.read(10)
    assert more[0, COL["t"]] == pytest.approx(rows[-1, COL["t"]] + 0.001)
    assert d.read(0).shape == (0, len(CHANNELS))


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_scenario_sets_both_thresholds(scenario):
    rows = fast(scenario=scenario).read(5)
    assert (rows[:, COL["threshold_b"]] == SCENARIOS[scenario]).all()
    assert (rows[:, COL["threshold_t"]] == SCENARIOS[scenario]).all()


def test_settings_are_applied_and_scenario_none_keeps_their_thresholds():
    s = DeviceSettings(mode="bicep", movement_type="constant", threshold_bicep=33.0,
                       threshold_tricep=44.0, gain_bicep=4.0, gain_tricep=6.0)
    d = fast(scenario=None, settings=s)
    row = d.read(1)[0]
    assert (row[COL["threshold_b"]], row[COL["threshold_t"]]) == (33.0, 44.0)
    assert (row[COL["gain_b"]], row[COL["gain_t"]]) == (4.0, 6.0)
    assert d.mode == "bicep" and d.movement_type == "constant" and d.gains == (4.0, 6.0)
    overridden = fast(scenario="resistant", settings=s).read(1)[0]
    assert overridden[COL["threshold_b"]] == overridden[COL["threshold_t"]] == 40.0


def test_virtual_patient_seed_selects_the_patient_and_runs_are_reproducible():
    a = fast(virtual_patient_seed=7)
    assert a.sim.params == virtual_patient(7)
    assert np.array_equal(a.read(300), fast(virtual_patient_seed=7).read(300))
    assert not np.array_equal(fast(virtual_patient_seed=8).read(300),
                              fast(virtual_patient_seed=7).read(300))
    assert fast(virtual_patient_seed=None).sim.params == type(a.sim.params)()


def test_setters_take_effect_from_the_next_row():
    d = fast()
    d.read(10)
    d.set_gains(2.5, 17.0)
    d.set_thresholds(12.0, 30.0)
    d.set_mode("tricep")
    d.set_movement_type("exponential")
    d.set_kp(2.0)
    row = d.read(1)[0]
    assert (row[COL["gain_b"]], row[COL["gain_t"]]) == (2.5, 17.0)
    assert (row[COL["threshold_b"]], row[COL["threshold_t"]]) == (12.0, 30.0)
    assert d.mode == "tricep" and d.movement_type == "exponential"
    assert d.sim._p["k_p"][0] == 2.0
    d.set_gains(100.0, 0.0)  # the device range is [0.2, 20]
    assert d.gains == (20.0, 0.2)


def test_latched_follows_the_movement():
    d = fast(task_name="vertical", scenario="sensitive")
    assert d.latched is None
    rows = d.read(6000)  # the first repetition's flexion
    moving = rows[:, COL["moving"]]
    assert (moving > 0).any()
    last = moving[moving != 0][-1]
    assert d.latched == ("bicep" if last > 0 else "tricep")


@pytest.mark.parametrize(("make", "match"), [
    (lambda: fast(task_name="juggling"), "unknown task 'juggling'"),
    (lambda: fast(scenario="brave"), "unknown scenario 'brave'; scenarios are sensitive"),
    (lambda: fast(virtual_patient_seed=-1), "seed must be >= 0"),
    (lambda: fast(virtual_patient_seed=1.5), "virtual patient seed must be an integer"),
])
def test_bad_construction_is_refused_by_name(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_settings_type_is_refused():
    with pytest.raises(TypeError, match="DeviceSettings"):
        SimDevice(settings={"mode": "dual"})  # type: ignore[arg-type]


def test_bad_commands_are_refused_by_name():
    d = fast()
    with pytest.raises(ValueError, match="unknown mode 'turbo'"):
        d.set_mode("turbo")
    with pytest.raises(ValueError, match="unknown movement type"):
        d.set_movement_type("fast")
    with pytest.raises(ValueError, match="bicep threshold"):
        d.set_thresholds(0.5, 20.0)
    with pytest.raises(ValueError, match="gain must be a finite number"):
        d.set_gains(float("nan"), 10.0)
    with pytest.raises(ValueError, match="k_p"):
        d.set_kp(0.0)
    with pytest.raises(ValueError, match="n must be >= 0"):
        d.read(-1)
    with pytest.raises(TypeError, match="n must be an integer"):
        d.read(1.5)  # type: ignore[arg-type]
    assert d.mode == "dual"


def test_calibration_without_pacing_is_fast_and_reports_each_phase():
    d = fast()
    d.set_mode("dual")
    seen: list[tuple[str, float]] = []
    start = time.monotonic()
    cal = d.calibrate(lambda phase, f: seen.append((phase, f)), rest_s=1.0, mvc_s=1.0)
    assert time.monotonic() - start < 1.0
    assert isinstance(cal, CalibrationResult)
    assert cal.env_max_b > 0 and cal.env_max_t > 0 and cal.width_i > 0
    phases = [p for p, _ in seen]
    assert phases == sorted(phases, key=["rest", "bicep", "tricep"].index)
    assert {p for p, f in seen if f == 1.0} == {"rest", "bicep", "tricep"}
    assert d.mode == "dual"  # calibration runs in standby and gives the mode back
    assert d.read(1)[0, COL["t"]] > 3.0


def test_realtime_calibration_keeps_wall_clock_pace():
    d = SimDevice()  # realtime by default
    stamps: list[tuple[str, float, float]] = []
    start = time.monotonic()
    d.calibrate(lambda p, f: stamps.append((p, f, time.monotonic() - start)), rest_s=1.0,
                mvc_s=1.0)
    took = time.monotonic() - start
    assert 2.9 <= took < 4.0, took
    assert len(stamps) == 30
    # Each callback fires when its 100 steps' worth of wall time (0.1 s) has passed.
    for k, (_, _, at) in enumerate(stamps, start=1):
        assert at >= 0.1 * k - 0.01, (k, at)


def test_calibration_refuses_short_or_bad_phases():
    d = fast()
    with pytest.raises(ValueError, match="at least 1 s"):
        d.calibrate(rest_s=0.5)
    with pytest.raises(ValueError, match="mvc_s must be a number"):
        d.calibrate(mvc_s=float("inf"))


def test_modes_and_movements_round_trip():
    d = fast()
    for m in MODES:
        d.set_mode(m)
        assert d.mode == m
    for m in MOVEMENTS:
        d.set_movement_type(m)
        assert d.movement_type == m
