"""The paper's protocol on the simulator: metric, trials with and without the tuner,
determinism, and the ``exotune experiment paper`` command's outputs and errors."""

from __future__ import annotations

import csv
import json
import math
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

from core_fuzzy.tuner import GAIN_MAX, GAIN_MIN, TunerSettings
from server.cli import main
from sim_device import experiment as E
from sim_device import model as M
from sim_device.params import ModelParams, pack
from sim_device.patients import virtual_patient
from sim_device.settings import TuningProfile
from sim_device.tasks import SCENARIOS, TASKS

CELL_KEYS = {"muscle", "task", "scenario", "A_f", "A_m", "r", "A_f_above_rest",
             "A_m_above_rest", "r_above_rest", "r_paper", "final_gain_bicep",
             "final_gain_tricep", "tracking_rms_deg_manual", "tracking_rms_deg_fuzzy",
             "intention"}


def col(tel: np.ndarray, name: str) -> np.ndarray:
    return tel[:, M.CHANNELS.index(name)]


def key(c: dict) -> tuple[str, str, str]:
    return c["muscle"], c["task"], c["scenario"]


@pytest.fixture(scope="module")
def default_cal() -> tuple[E.Calibration, dict[str, float]]:
    return E.calibrate(ModelParams(), 0)


# --- the metric --------------------------------------------------------------------------------


def test_ratio_is_the_papers_formula() -> None:
    assert E.ratio(2.0, 1.0) == 0.5  # ratio(A_m, A_f): the tuner halved the area
    assert E.ratio(1.0, 2.0) == -0.5
    assert E.ratio(3.0, 3.0) == 0.0
    assert E.ratio(0.0, 0.0) == 0.0
    assert E.ratio(5.0, 0.0) == 1.0 and E.ratio(0.0, 5.0) == -1.0
    rng = np.random.default_rng(0)
    for a_m, a_f in rng.uniform(0, 50, size=(200, 2)):
        r = E.ratio(a_m, a_f)
        assert -1.0 <= r <= 1.0
        assert r == pytest.approx((a_m - a_f) / max(a_f, a_m))


def test_area_is_trapezoidal_above_the_baseline() -> None:
    assert E.area(np.ones(1001)) == pytest.approx(1.0)  # 1 V for 1 s
    assert E.area(np.linspace(0.0, 2.0, 2001)) == pytest.approx(2.0)  # triangle over 2 s
    assert E.area(np.full(1001, 0.5), baseline=0.7) == 0.0  # below baseline counts 0
    assert E.area(np.full(1001, 0.9), baseline=0.7) == pytest.approx(0.2)
    assert E.area(np.array([1.0])) == 0.0


def test_rest_baseline_is_a_settled_relaxed_rest_per_task(default_cal) -> None:
    # The baseline of r_above_rest is what the pads read at a relaxed rest in each task's
    # start posture: the preload alone on a table (no gravity torque), the preload plus the
    # arm hanging on the cuff in the vertical task (extension side loaded, flexion side
    # unloaded).
    p = ModelParams()
    cal, rest = default_cal
    preload = M.pad_voltage(p.f_pre, pack(p)[0])
    by_task = E.rest_voltages(p, cal, 0)
    assert rest == by_task["vertical"]
    for task_name in ("horizontal", "push"):
        for muscle in E.MUSCLES:
            assert by_task[task_name][muscle] == pytest.approx(preload, abs=0.05)
    assert by_task["vertical"]["tricep"] > preload > by_task["vertical"]["bicep"]


# --- trials --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("task_name", "scenario"), [("vertical", "normal"),
                                                     ("push", "sensitive")])
def test_tuned_trial_changes_gains_within_the_device_range(default_cal, task_name,
                                                           scenario) -> None:
    cal, _ = default_cal
    p, profile = ModelParams(), TuningProfile()
    fuzzy = E.run_trial(p, task_name, scenario, profile, cal, 42, tuned=True)
    manual = E.run_trial(p, task_name, scenario, profile, cal, 42, tuned=False)
    assert fuzzy.telemetry.shape == manual.telemetry.shape == (30000, len(M.CHANNELS))
    for m in "bt":
        g = col(fuzzy.telemetry, f"gain_{m}")
        assert np.all((g >= GAIN_MIN) & (g <= GAIN_MAX))
        assert np.all(col(manual.telemetry, f"gain_{m}") == 10.0)
        # the tuner acts once per period (0.1 s): gains are constant within each period
        assert np.all(g.reshape(-1, 100) == g.reshape(-1, 100)[:, :1])
    gb, gt = col(fuzzy.telemetry, "gain_b"), col(fuzzy.telemetry, "gain_t")
    assert np.any(gb != 10.0) and np.any(gt != 10.0)
    assert len(np.unique(np.concatenate([gb, gt]))) > 3
    thr = SCENARIOS[scenario]
    assert np.all(col(fuzzy.telemetry, "threshold_b") == thr)
    # same seed: manual and fuzzy differ only by the tuner (identical first period)
    assert np.array_equal(fuzzy.telemetry[:100], manual.telemetry[:100])
    assert not np.array_equal(fuzzy.telemetry, manual.telemetry)


def test_disabled_tuner_keeps_the_manual_gains(default_cal) -> None:
    cal, _ = default_cal
    p = ModelParams()
    profile = TuningProfile(tuner=TunerSettings(enabled=False))
    fuzzy = E.run_trial(p, "horizontal", "normal", profile, cal, 5, tuned=True)
    manual = E.run_trial(p, "horizontal", "normal", profile, cal, 5, tuned=False)
    assert np.all(col(fuzzy.telemetry, "gain_b") == 10.0)
    assert np.all(col(fuzzy.telemetry, "gain_t") == 10.0)
    assert np.array_equal(fuzzy.telemetry, manual.telemetry)


def test_tuner_band_and_rate_limit_are_respected(default_cal) -> None:
    cal, _ = default_cal
    profile = TuningProfile(tuner=TunerSettings(gain_floor=4.0, gain_ceiling=15.0,
                                                max_change=0.5, period_s=0.05))
    tel = E.run_trial(ModelParams(), "vertical", "sensitive", profile, cal, 8,
                      tuned=True).telemetry
    for m in "bt":
        g = col(tel, f"gain_{m}")
        assert g.min() >= 4.0 and g.max() <= 15.0
        assert np.max(np.abs(np.diff(g))) <= 0.5 + 1e-12
        changes = np.flatnonzero(np.diff(g)) + 1
        assert len(changes) > 10 and np.all(changes % 50 == 0)


def test_trial_uses_the_profiles_device_settings_but_resets_gains(default_cal) -> None:
    cal, _ = default_cal
    profile = TuningProfile.model_validate({"device": {"movement_type": "constant",
                                                       "gain_bicep": 3.0}})
    tel = E.run_trial(ModelParams(), "horizontal", "resistant", profile, cal, 1,
                      tuned=False).telemetry
    assert set(np.unique(np.abs(col(tel, "omega_cmd_dps")))) == {0.0, 45.0}
    assert np.all(col(tel, "threshold_t") == 40.0)
    assert np.all(col(tel, "gain_b") == 10.0)  # manual gains are 10/10 whatever the profile


def test_run_patient_is_deterministic_and_seed_dependent() -> None:
    p, profile = ModelParams(), TuningProfile()
    a, _ = E.run_patient(p, profile, 1)
    b, _ = E.run_patient(p, profile, 1)
    c, _ = E.run_patient(p, profile, 2)
    assert a == b
    assert [x["r"] for x in a] != [x["r"] for x in c]


# --- the command ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper_seed3")
    assert main(["experiment", "paper", "--out", str(out), "--seed", "3"]) == 0
    return out


@pytest.fixture(scope="module")
def results(paper_run) -> dict:
    return json.loads((paper_run / "results.json").read_text())


def test_paper_run_writes_every_output(paper_run) -> None:
    for name in ("results.json", "tables.md", "table_bicep.csv", "table_tricep.csv",
                 "fig4.png"):
        assert (paper_run / name).is_file(), name
    png = (paper_run / "fig4.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 20_000
    assert not (paper_run / "population.md").exists()


def test_results_json_has_all_18_cells(results) -> None:
    cells = results["cells"]
    assert len(cells) == 18
    assert {key(c) for c in cells} == {(m, t, s) for m in E.MUSCLES for t in TASKS
                                       for s in SCENARIOS}
    for c in cells:
        assert set(c) >= CELL_KEYS, key(c)
        assert c["A_f"] > 0 and c["A_m"] > 0
        assert c["r"] == pytest.approx((c["A_m"] - c["A_f"]) / max(c["A_f"], c["A_m"]))
        assert -1.0 <= c["r"] <= 1.0 and -1.0 <= c["r_above_rest"] <= 1.0
        a_m0, a_f0 = c["A_m_above_rest"], c["A_f_above_rest"]
        assert 0 <= a_m0 <= c["A_m"] and 0 <= a_f0 <= c["A_f"]
        assert c["r_above_rest"] == pytest.approx(E.ratio(a_m0, a_f0))
        assert c["r_paper"] == E.PAPER_R[c["muscle"]][c["scenario"]][c["task"]]
        for g in ("final_gain_bicep", "final_gain_tricep"):
            assert GAIN_MIN <= c[g] <= GAIN_MAX
        assert set(c["intention"]) == {"correlation", "onset_latency_s", "onsets_detected",
                                       "onsets"}
    # the tuner did something somewhere
    assert any((c["final_gain_bicep"], c["final_gain_tricep"]) != (10.0, 10.0) for c in cells)
    assert any(c["r"] != 0.0 for c in cells)


def test_results_json_records_seed_parameters_version_and_profile(results) -> None:
    assert results["seed"] == 3
    assert results["model_parameters"] == ModelParams().model_dump()
    assert ModelParams.model_validate(results["model_parameters"]) == ModelParams()
    assert results["software_version"] == version("exotune")
    assert TuningProfile.model_validate(results["profile"]) == TuningProfile()


def test_paper_values_match_the_papers_tables() -> None:
    assert E.PAPER_R["bicep"]["sensitive"]["vertical"] == 0.6531
    assert E.PAPER_R["tricep"]["sensitive"]["horizontal"] == -0.38
    assert E.PAPER_R["tricep"]["normal"]["horizontal"] == 0.0002
    assert E.PAPER_R["bicep"]["resistant"]["push"] == 0.47


def test_tables_show_ours_beside_the_paper(paper_run, results) -> None:
    cells = {key(c): c for c in results["cells"]}
    md = (paper_run / "tables.md").read_text()
    for muscle in E.MUSCLES:
        assert f"### {muscle} pressure" in md
        with (paper_run / f"table_{muscle}.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        assert [r["scenario"] for r in rows] == list(SCENARIOS)
        for row in rows:
            for task_name in TASKS:
                c = cells[(muscle, task_name, row["scenario"])]
                assert float(row[f"{task_name}_r"]) == pytest.approx(c["r"], rel=1e-12)
                assert float(row[f"{task_name}_r_above_rest"]) == pytest.approx(
                    c["r_above_rest"], rel=1e-12)
                assert float(row[f"{task_name}_r_paper"]) == c["r_paper"]
                assert f"{100 * c['r']:.1f} % ({100 * c['r_paper']:.1f} %)" in md
    # 2 tables x (header + separator + 3 scenarios)
    assert sum(1 for line in md.splitlines() if line.startswith("| ")) == 2 * 4


def test_same_seed_gives_identical_results(paper_run, results, tmp_path) -> None:
    assert main(["experiment", "paper", "--out", str(tmp_path), "--seed", "3"]) == 0
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["cells"] == results["cells"]
    assert again["seed"] == results["seed"]
    assert ((tmp_path / "table_bicep.csv").read_text()
            == (paper_run / "table_bicep.csv").read_text())


def test_population_outputs(results, tmp_path) -> None:
    out = tmp_path / "pop"
    assert main(["experiment", "paper", "--out", str(out), "--seed", "3", "--patients", "2",
                 "--workers", "1"]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["cells"] == results["cells"]  # the reference patient is unaffected
    pop = data["population"]
    assert pop["n"] == 2 and pop["seeds"] == [4, 5]
    assert len(pop["summary"]) == 18
    for name in ("population.md", "population.csv", "population.png"):
        assert (out / name).is_file(), name
    assert (out / "population.png").read_bytes().startswith(b"\x89PNG")
    with (out / "population.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 18 and all(int(r["n"]) == 2 for r in rows)
    md_rows = [line for line in (out / "population.md").read_text().splitlines()
               if line.startswith("| ") and "muscle" not in line]
    assert len(md_rows) == 18 and all(" | 2 | " in line for line in md_rows)
    # the summary is the statistics of the two virtual patients' own runs
    patients = [E.run_patient(virtual_patient(s), TuningProfile(), s)[0] for s in (4, 5)]
    by = {key(c): [] for c in patients[0]}
    for cells in patients:
        for c in cells:
            by[key(c)].append(c["r"])
    for row in rows:
        rs = by[(row["muscle"], row["task"], row["scenario"])]
        assert float(row["median_r"]) == pytest.approx(np.median(rs), rel=1e-12, abs=1e-15)
        assert float(row["q1_r"]) <= float(row["median_r"]) <= float(row["q3_r"])
        assert float(row["share_improved"]) == np.mean(np.array(rs) > 0)


def test_population_is_the_same_with_parallel_workers() -> None:
    profile = TuningProfile()
    serial = E.run_population(2, profile, 10, workers=1)
    parallel = E.run_population(2, profile, 10, workers=2)
    assert serial == parallel
    assert E.summarize(serial) == E.summarize(parallel)


def test_disabled_tuner_profile_gives_r_zero_everywhere(tmp_path) -> None:
    profile = tmp_path / "profile.json"
    profile.write_text(TuningProfile(tuner=TunerSettings(enabled=False)).model_dump_json())
    out = tmp_path / "out"
    assert main(["experiment", "paper", "--out", str(out), "--profile", str(profile)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["profile"]["tuner"]["enabled"] is False
    assert all(c["r"] == 0.0 and c["A_f"] == c["A_m"] for c in data["cells"])


@pytest.mark.parametrize(("content", "fragments"), [
    ('{"device": {"gain_bicep": 50}}', ["is not valid", "device.gain_bicep"]),
    ('{"tuner": {"period_s": -1}}', ["is not valid", "tuner.period_s"]),
    ('{"devise": {}}', ["is not valid", "devise"]),
    ("not json", ["is not valid"]),
    (None, ["cannot read profile"]),
])
def test_bad_profile_exits_2_with_a_message(tmp_path, capsys, content, fragments) -> None:
    path = tmp_path / "profile.json"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out"
    assert main(["experiment", "paper", "--out", str(out), "--profile", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(path) in err
    for fragment in fragments:
        assert fragment in err
    assert not (out / "results.json").exists()


@pytest.mark.parametrize("args", [["--seed", "-1"], ["--patients", "-2"], ["--workers", "0"]])
def test_bad_numbers_exit_2(tmp_path, capsys, args) -> None:
    assert main(["experiment", "paper", "--out", str(tmp_path / "o"), *args]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_intention_quality_on_a_synthetic_signal() -> None:
    tel = np.zeros((4000, len(M.CHANNELS)))
    intent = np.zeros(4000)
    intent[1000:2000] = 1.0
    ih = np.zeros(4000)
    ih[1100:2000] = 1.0  # crosses 0.5 100 ms after the onset
    tel[:, M.C_INTENT], tel[:, M.C_IH] = intent, ih
    q = E.intention_quality(tel)
    assert q["onsets"] == 1.0 and q["onsets_detected"] == 1.0
    assert q["onset_latency_s"] == pytest.approx(0.1)
    assert q["correlation"] == pytest.approx(np.corrcoef(ih, intent)[0, 1])
    tel[:, M.C_IH] = 0.0
    q = E.intention_quality(tel)
    assert q["correlation"] == 0.0 and math.isnan(q["onset_latency_s"])
