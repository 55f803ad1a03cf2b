"""GainTuner: the DESIGN.md update rule, latching, limits, and gains that never escape."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import core_fuzzy as cf
from core_fuzzy.tuner import GAIN_MAX, GAIN_MIN, GainTuner, TunerSettings, clamp_gain


@pytest.fixture
def tuner(f_ed: cf.Controller, f_eo: cf.Controller) -> GainTuner:
    return GainTuner(f_ed, f_eo)


def test_step_applies_both_controllers_to_the_old_gains(tuner, f_ed, f_eo) -> None:
    tuner.set_gains(6.0, 12.0)
    step = tuner.step(0.8, 40.0, 15.0, active="bicep")
    assert step.applied and step.dominant == "bicep"
    assert step.delta_e == pytest.approx(25.0)
    assert step.gain_bicep == pytest.approx(6.0 + f_ed.evaluate(0.8, 6.0), abs=1e-15)
    assert step.gain_tricep == pytest.approx(12.0 + f_eo.evaluate(0.8, 25.0), abs=1e-15)
    assert step.change_dominant == pytest.approx(step.gain_bicep - 6.0)


def test_tricep_dominant_uses_tricep_gain_and_signed_delta(tuner, f_ed, f_eo) -> None:
    tuner.set_gains(10.0, 3.0)
    step = tuner.step(0.9, 50.0, 20.0, active="tricep")
    # The opposing (bicep) muscle is stronger: ΔE = E_t - E_b is negative (fighting).
    assert step.dominant == "tricep" and step.delta_e == pytest.approx(-30.0)
    assert step.gain_tricep == pytest.approx(3.0 + f_ed.evaluate(0.9, 3.0))
    assert step.gain_bicep == pytest.approx(10.0 + f_eo.evaluate(0.9, -30.0))


def test_dominant_is_latched_until_the_other_muscle_crosses(tuner) -> None:
    assert tuner.dominant is None
    tuner.step(0.9, 10.0, 30.0, active="bicep")
    assert tuner.step(0.1, 5.0, 60.0).dominant == "bicep"
    assert tuner.step(0.1, 5.0, 60.0, active="tricep").dominant == "tricep"
    assert tuner.step(0.1, 80.0, 0.0).dominant == "tricep"


def test_before_any_crossing_the_stronger_muscle_is_dominant(tuner) -> None:
    assert tuner.step(0.5, 10.0, 30.0).dominant == "tricep"
    assert tuner.step(0.5, 30.0, 10.0).dominant == "bicep"
    assert tuner.dominant is None


def test_intention_to_move_raises_a_low_dominant_gain(tuner) -> None:
    tuner.set_gains(2.0, 10.0)
    for _ in range(20):
        step = tuner.step(1.0, 60.0, 5.0, active="bicep")
    assert step.gain_bicep > 15.0


def test_rest_with_co_contraction_lowers_the_opposing_gain(tuner) -> None:
    tuner.set_gains(10.0, 10.0)
    tuner.step(0.0, 20.0, 20.0, active="bicep")
    assert tuner.gains[1] < 10.0


def test_max_change_limits_each_step(f_ed, f_eo) -> None:
    tuner = GainTuner(f_ed, f_eo, TunerSettings(max_change=0.5), gain_bicep=2.0)
    step = tuner.step(1.0, 60.0, 0.0, active="bicep")
    assert step.change_dominant == pytest.approx(0.5)
    assert abs(step.change_opposing) <= 0.5 + 1e-12


def test_disabled_tuner_keeps_gains(f_ed, f_eo) -> None:
    tuner = GainTuner(f_ed, f_eo, TunerSettings(enabled=False), gain_bicep=3.0)
    step = tuner.step(1.0, 60.0, 0.0, active="bicep")
    assert not step.applied and tuner.gains == (3.0, 10.0) and step.fault is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("slot", [0, 1, 2])
def test_non_finite_input_leaves_gains_unchanged_and_reports(tuner, bad, slot) -> None:
    tuner.set_gains(7.0, 9.0)
    args = [0.5, 30.0, 10.0]
    args[slot] = bad
    step = tuner.step(*args, active="bicep")
    assert not step.applied and tuner.gains == (7.0, 9.0)
    name = ["I_h", "effort_bicep", "effort_tricep"][slot]
    assert step.fault is not None and name in step.fault and "unchanged" in step.fault
    assert tuner.faults == 1


def test_non_numeric_input_is_a_fault_not_a_crash(tuner) -> None:
    step = tuner.step("high", 30.0, 10.0)  # type: ignore[arg-type]
    assert not step.applied and "I_h" in (step.fault or "")


def test_bad_active_muscle_is_rejected(tuner) -> None:
    with pytest.raises(ValueError, match="active"):
        tuner.step(0.5, 1.0, 1.0, active="deltoid")  # type: ignore[arg-type]


def test_gains_are_clamped_and_nan_gains_refused(tuner) -> None:
    tuner.set_gains(-5.0, 99.0)
    assert tuner.gains == (GAIN_MIN, GAIN_MAX)
    with pytest.raises(ValueError, match="finite"):
        tuner.set_gains(math.nan, 1.0)
    with pytest.raises(ValueError, match="finite"):
        clamp_gain(math.inf)


def test_settings_are_validated_strictly() -> None:
    with pytest.raises(ValidationError):
        TunerSettings(period_s=0.0)
    with pytest.raises(ValidationError):
        TunerSettings(max_change=-1.0)
    with pytest.raises(ValidationError):
        TunerSettings.model_validate({"enabled": 1})
    with pytest.raises(ValidationError):
        TunerSettings.model_validate({"period_s": True})


def test_tuner_rejects_controllers_of_wrong_arity() -> None:
    from conftest import triangle_spec

    one_input = cf.compile_spec(triangle_spec(gap=False))
    with pytest.raises(ValueError, match="two inputs"):
        GainTuner(one_input, None)


anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                     st.floats(min_value=-200, max_value=200))


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(anything, anything, anything,
                                st.sampled_from([None, "bicep", "tricep"])),
                      min_size=1, max_size=60),
       start=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
       max_change=st.one_of(st.none(), st.floats(0.01, 19.8)))
def test_gains_never_leave_the_device_range(f_ed, f_eo, steps, start, max_change) -> None:
    tuner = GainTuner(f_ed, f_eo, TunerSettings(max_change=max_change),
                      gain_bicep=start[0], gain_tricep=start[1])
    for i_h, e_b, e_t, active in steps:
        before = tuner.gains
        step = tuner.step(i_h, e_b, e_t, active)
        for g in tuner.gains:
            assert GAIN_MIN <= g <= GAIN_MAX and math.isfinite(g)
        if not all(math.isfinite(v) for v in (i_h, e_b, e_t)):
            assert tuner.gains == before and not step.applied
        elif max_change is not None:
            assert abs(tuner.gains[0] - before[0]) <= max_change + 1e-12
            assert abs(tuner.gains[1] - before[1]) <= max_change + 1e-12


def test_gain_floor_keeps_the_opposing_gain_usable_after_rest(f_ed, f_eo) -> None:
    # Table II lowers the opposing gain at every rest; without a floor it reaches 0.2.
    plain = GainTuner(f_ed, f_eo)
    floored = GainTuner(f_ed, f_eo, TunerSettings(gain_floor=5.0))
    for _ in range(50):
        plain.step(0.0, 3.0, 3.0, active="bicep")
        floored.step(0.0, 3.0, 3.0, active="bicep")
    assert plain.gains[1] == GAIN_MIN
    assert floored.gains[1] == 5.0 and floored.gains[0] >= 5.0


def test_hand_set_gain_outside_band_only_moves_toward_it(f_ed, f_eo) -> None:
    tuner = GainTuner(f_ed, f_eo, TunerSettings(gain_floor=5.0, gain_ceiling=15.0),
                      gain_bicep=2.0, gain_tricep=19.0)
    tuner.step(0.0, 3.0, 3.0, active="bicep")  # still: f_Ed says no change/decrease
    assert tuner.gains[0] >= 2.0
    tuner.step(1.0, 60.0, 3.0, active="tricep")  # tricep dominant, wants to increase
    assert tuner.gains[1] <= 19.0


def test_band_must_be_ordered() -> None:
    with pytest.raises(ValidationError, match="gain_floor"):
        TunerSettings(gain_floor=10.0, gain_ceiling=5.0)


@settings(max_examples=100, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(0, 1), st.floats(0, 100), st.floats(0, 100),
                                st.sampled_from([None, "bicep", "tricep"])),
                      min_size=1, max_size=40),
       floor=st.floats(0.2, 9.0), width=st.floats(0.5, 10.0))
def test_tuned_gains_stay_in_the_band(f_ed, f_eo, steps, floor, width) -> None:
    band = TunerSettings(gain_floor=floor, gain_ceiling=min(floor + width, 20.0))
    tuner = GainTuner(f_ed, f_eo, band, gain_bicep=floor, gain_tricep=band.gain_ceiling)
    for step in steps:
        tuner.step(*step)
        for g in tuner.gains:
            assert band.gain_floor - 1e-12 <= g <= band.gain_ceiling + 1e-12
