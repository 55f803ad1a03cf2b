"""The live-session components without a browser: TelemetryView's batching, decimation,
plots and events; the inference trace's inputs, checked against GainTuner itself; event
labels; calibration progress; "Try on device" drafts."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import viser

from clinic_ui import rule_table
from clinic_ui.draft import Draft
from clinic_ui.session_events import describe
from clinic_ui.surfaces import HEIGHT, scene_point
from clinic_ui.telemetry_view import PLOTS, TelemetryView
from clinic_ui.trace import Latch, operating_point, rule_label, trace_both
from clinic_ui.trace_view import TraceView
from clinic_ui.views.session import calibration_progress
from core_fuzzy.engine import compile_spec
from core_fuzzy.presets import f_Ed, f_Eo
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.tuner import GainTuner, TunerSettings
from server.profiles.service import CheckError
from sim_device.settings import TuningProfile


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def frame(t: float, **values: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "t": t, "theta_deg": 40.0 + 30.0 * math.sin(t), "theta_target_deg": 50.0,
        "env_b": 0.2, "env_t": 0.05, "effort_b": 40.0, "effort_t": 10.0, "delta_e": 30.0,
        "threshold_b": 20.0, "threshold_t": 20.0, "i_h": 0.7, "gain_b": 10.0, "gain_t": 8.0,
        "pressure_b_v": 1.0, "pressure_t_v": 0.8, "status": "flexing", "mode": "dual",
        "dominant": "bicep", "faults": []}
    return {**base, **values}


def series(view: TelemetryView, title: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    i = next(i for i, p in enumerate(PLOTS) if p.title.startswith(title))
    j = 1 + [s.label for s in PLOTS[i].series].index(label)
    data = view.plots[i].data
    return data[0], data[j]


# --- TelemetryView ----------------------------------------------------------------------------


def test_push_keeps_one_point_per_plot_period_and_draws_once(server):
    view = TelemetryView(server, window_s=10.0, plot_hz=25.0, prefix="/t1")
    view.push([frame(i * 0.01) for i in range(3001)])  # 30 s at 100 Hz in one batch
    assert view.renders == 1 and view.frames_in == 3001
    x, theta = series(view, "Elbow angle", "elbow")
    # The last 10 s at 25 Hz, time ordered, in seconds before the newest frame (t = 30 s).
    assert x[0] == pytest.approx(-10.0, abs=0.05) and x[-1] == pytest.approx(0.0, abs=0.05)
    assert len(x) == pytest.approx(251, abs=2) and np.all(np.diff(x) > 0)
    assert theta[-1] == pytest.approx(40.0 + 30.0 * math.sin(30.0 + x[-1]))
    # The arm and the readout show the newest frame.
    assert "elbow **" + f"{40.0 + 30.0 * math.sin(30.0):.1f}°" in view.readout.content
    w, _, y, _ = view.arm.joint.wxyz
    assert math.degrees(2 * math.atan2(y, w)) == pytest.approx(-(40 + 30 * math.sin(30.0)))
    view.remove()


def test_plots_refresh_at_most_at_their_rate_the_readout_every_push(server):
    view = TelemetryView(server, window_s=10.0, plot_hz=25.0, plot_refresh_hz=20.0,
                         prefix="/t7")
    sent = []
    for k in range(30):  # 30 pushes within a few ms
        view.push([frame(k * 0.04)])
        sent.append(view.plots[0].data[0][-1])
    assert view.renders == 30 and "t 1.16 s" in view.readout.content
    assert len(set(sent)) == 1  # one plot refresh: the first
    view.refresh()
    x, _ = series(view, "Gains", "G bicep")
    assert len(x) == 31  # the pad point and all 30 kept points
    view.remove()


def test_a_flood_of_frames_costs_little(server):
    """A producer publishing as fast as it can: the reader's batch holds thousands of frames
    per read; all but one per plot period are skipped after one lookup."""
    view = TelemetryView(server, window_s=20.0, prefix="/t2")
    batch = [frame(5.0 + i * 1e-6) for i in range(50_000)]
    began = time.perf_counter()
    view.push(batch)
    elapsed = time.perf_counter() - began
    assert elapsed < 0.5, f"50 000 frames took {elapsed:.3f} s"
    assert len(series(view, "Gains", "G bicep")[0]) <= 3  # a pad point and one or two kept
    view.remove()


def test_time_going_back_starts_the_plots_afresh(server):
    view = TelemetryView(server, window_s=10.0, plot_hz=25.0, prefix="/t3")
    view.push([frame(100 + i * 0.04) for i in range(100)])
    view.push([frame(i * 0.04) for i in range(10)])
    view.refresh()  # the plots' next refresh is not due yet (at most 20 a second)
    x, gain = series(view, "Gains", "G bicep")
    assert x[0] == pytest.approx(-10.0) and np.isnan(gain[0])  # the window, padded
    assert len(x) == 11 and x[1] == pytest.approx(-0.36)  # the 10 new points only
    view.remove()


def test_events_are_vertical_lines_and_a_list(server):
    view = TelemetryView(server, window_s=10.0, prefix="/t4")
    view.add_event(3.0, "too old")
    view.add_event(14.0, "gains 10/8 → 12/8 · ot@ui.test")
    view.add_event(16.5, "E-STOP · viewer@ui.test")
    view.push([frame(i * 0.01) for i in range(2001)])
    for plot in view.plots:
        x, ev = plot.data[0], plot.data[-1]
        at = np.isfinite(ev)
        # Three points per event at its time (the newest frame is t = 20 s).
        assert list(x[at]) == pytest.approx([-6.0] * 3 + [-3.5] * 3)
        assert list(ev[at]) == [-1.0, 1.0, -1.0] * 2  # below the plot, top, below again
        assert np.all(np.diff(x) >= 0)
    assert "E-STOP · viewer@ui.test" in view.events_md.content and view.events_md.visible
    assert view.events_md.content.index("E-STOP") < view.events_md.content.index("gains")
    view.reset()
    assert view.latest is None and not view.events_md.visible
    view.remove()


def test_envelope_thresholds_follow_the_gain(server):
    view = TelemetryView(server, window_s=10.0, prefix="/t5")
    # E = 100 (G/10) env / env_max with env_max 0.5: doubling the gain halves the envelope
    # the effort needs to reach its threshold.
    rows = [frame(i * 0.04, env_b=0.1, gain_b=g, effort_b=100 * (g / 10) * 0.1 / 0.5,
                  threshold_b=20.0) for i, g in enumerate([5.0] * 50 + [10.0] * 50)]
    view.push(rows)
    _, threshold = series(view, "sEMG envelopes", "bicep threshold")
    finite = threshold[np.isfinite(threshold)]
    assert finite[0] == pytest.approx(0.1 * 20.0 / 10.0)  # env * threshold / E at G 5
    assert finite[-1] == pytest.approx(finite[0] / 2)
    # The envelope axis is fixed and fits the envelopes (a round number above their peak).
    assert view.plots[0].scales["y"]["range"] == [0.0, 0.2]
    view.remove()


def test_missing_fields_leave_gaps_not_errors(server):
    view = TelemetryView(server, window_s=10.0, prefix="/t6")
    # A live device has no target angle; a frame without a time is skipped.
    view.push([frame(i * 0.04, theta_target_deg=None, env_b=None) for i in range(50)]
              + [{"status": "standby"}])
    _, target = series(view, "Elbow angle", "intended")
    assert np.all(np.isnan(target)) and not view.arm.intent.visible
    assert "intended" not in view.readout.content
    view.remove()


# --- the inference trace ----------------------------------------------------------------------


def test_the_trace_uses_the_tuners_inputs_exactly():
    """Random periods through GainTuner; the operating point from the frame (gains before
    the step, the latch followed from the statuses) and the two traces give the same new
    gains as the tuner's own step."""
    f_ed, f_eo = compile_spec(f_Ed()), compile_spec(f_Eo())
    settings = TunerSettings(gain_floor=0.2, gain_ceiling=20.0)
    tuner = GainTuner(f_ed, f_eo, settings, gain_bicep=10.0, gain_tricep=10.0)
    latch = Latch()
    rng = random.Random(6)
    for k in range(300):
        active = rng.choice([None, None, "bicep", "tricep"])
        status = {"bicep": "flexing", "tricep": "extending", None: "holding"}[active]
        e_b, e_t = rng.uniform(0, 100), rng.uniform(0, 100)
        g_b, g_t = tuner.gains
        f = frame(k * 0.1, i_h=rng.random(), effort_b=e_b, effort_t=e_t, gain_b=g_b,
                  gain_t=g_t, status=status)
        point = operating_point(f, latch.update(f))
        assert point is not None
        ed, eo = trace_both(f_ed, f_eo, point)
        step = tuner.step(f["i_h"], e_b, e_t, active)
        assert step.dominant == point.dominant
        assert step.delta_e == pytest.approx(point.delta_e)
        want_d = min(max(point.gain_dominant + ed.output, 0.2), 20.0)
        want_o = min(max(point.gain_opposing + eo.output, 0.2), 20.0)
        got_d, got_o = (step.gain_bicep, step.gain_tricep) if point.dominant == "bicep" \
            else (step.gain_tricep, step.gain_bicep)
        assert got_d == pytest.approx(want_d) and got_o == pytest.approx(want_o)
        for t in (ed, eo):
            if t.fired:
                assert sum(b.share for b in t.bars) == pytest.approx(1.0)
                assert sum(b.contribution for b in t.bars) == pytest.approx(t.output)


def test_latch_and_missing_inputs():
    latch = Latch()
    assert latch.update(frame(0, status="holding")) is None
    assert latch.update(frame(0, status="extending")) == "tricep"
    assert latch.update(frame(0, status="calibrating")) == "tricep"  # the tuner keeps it
    assert latch.update(frame(0, latched="bicep")) == "bicep"
    # Before any crossing the larger effort is dominant (tricep only when strictly larger).
    assert operating_point(frame(0, effort_b=5.0, effort_t=5.0), None).dominant == "bicep"
    assert operating_point(frame(0, effort_b=5.0, effort_t=6.0), None).dominant == "tricep"
    assert operating_point(frame(0, i_h=None), "bicep") is None
    assert operating_point(frame(0, effort_t=float("nan")), "bicep") is None


def test_rule_labels_read_like_the_paper():
    rules = f_Ed().rules
    assert rule_label(rules[0]) == "I_h movement · G_d resistant → increase"
    assert rule_label(f_Eo().rules[4]) == "I_h still · dE co contraction → decrease"


def test_trace_view_bars_and_points_on_the_surfaces(server):
    view = TraceView(server, surface_x={"f_Ed": -1.35, "f_Eo": 0.35}, prefix="/tr",
                     rate_hz=1000.0)
    view.set_controllers(f_Ed(), f_Eo(), "profile version 1")
    view.push([frame(0.0, status="extending"), frame(0.01, i_h=0.9, status="holding")])
    point = view.point
    assert point is not None and point.dominant == "tricep" and point.latched
    ed, _ = view.traces
    bars = view._bars["f_Ed"].bars
    assert [b.value for b in bars] == [float(round(100 * b.share)) for b in ed.bars]
    assert {b.color for b in bars} <= {"red", "blue", "gray"}
    u, v, w = scene_point(f_Ed(), point.i_h, point.gain_dominant, ed.output)
    assert tuple(view._points["f_Ed"].position) == pytest.approx((-1.35 + u, v, w))
    assert 0 <= w <= HEIGHT and view._points["f_Eo"].visible
    view.reset()
    assert not view._points["f_Ed"].visible
    view.remove()


def test_scene_point_clips_to_the_ranges():
    spec = f_Ed()  # I_h [0, 1], G_d [1, 20], δ [-3, 3]
    assert scene_point(spec, 0.5, 10.5, 0.0) == pytest.approx((0.5, 0.5, HEIGHT / 2))
    assert scene_point(spec, 2.0, -5.0, 9.0) == pytest.approx((1.0, 0.0, HEIGHT))


# --- events, calibration, trying a draft ----------------------------------------------------


def test_event_labels():
    assert describe("settings", {"gains": [[10, 10], [12.5, 10]], "tuner": [True, False]}) \
        == "gains 10/10 → 12.5/10; tuner off"
    assert describe("settings", {"mode": ["dual", "standby"]}) == "mode dual → standby"
    assert describe("estop", {}) == "E-STOP"
    assert describe("fault", {"faults": ["stale:env_b"]}) == "fault: stale:env_b"
    assert describe("marker", {"label": "cup lifted"}) == "marker: cup lifted"
    assert describe("controllers", {}) == "profile tried on the device (not saved)"


def test_calibration_progress_runs_through_three_phases():
    assert calibration_progress(None) is None
    assert calibration_progress({"running": False, "done": True}) is None
    assert calibration_progress({"running": True, "phase": "rest", "fraction": 0.5}) == (
        "rest", pytest.approx(1 / 6))
    assert calibration_progress({"running": True, "phase": "tricep", "fraction": 1.0}) == (
        "tricep", 1.0)


def test_a_draft_is_tried_only_when_the_checks_find_no_error():
    draft = Draft.load(1, 1, 1, TuningProfile())
    assert draft.for_trial() == TuningProfile()
    assert draft.trial_note() == "the editor's profile (version 1 as it is)"
    draft.set_controller("f_Ed", rule_table.with_cell(draft.controller("f_Ed"), "still",
                                                      "resistant", "increase"))
    assert draft.trial_note() == "the editor's profile (version 1 with 1 unsaved change)"
    assert draft.for_trial() == draft.profile
    # A second rule with rule 1's IF part and another conclusion: an error the checks
    # refuse, as a save would.
    spec = draft.controller("f_Ed")
    data = spec.model_dump(by_alias=True)
    data["rules"].append({**data["rules"][0], "then": "decrease"})
    draft.set_controller("f_Ed", ControllerSpec.model_validate(data))
    with pytest.raises(CheckError, match="same IF part"):
        draft.for_trial()
