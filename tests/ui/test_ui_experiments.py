"""The Experiments tab: the result tables without a browser, then in headless Debian Chromium
a clinician running the protocol (progress, tables, figure), comparing two versions, and a
viewer who may look but not run."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
import uikit
from sqlalchemy import select

from clinic_ui import experiment_tables as tables
from clinic_ui import rule_table
from clinic_ui.draft import Draft
from server.audit.models import AuditEntry
from server.experiments import service as experiments
from server.experiments.models import Experiment
from server.patients.models import Patient
from server.profiles import service as profiles
from server.users.models import User
from sim_device.experiment import PAPER_R
from sim_device.settings import TuningProfile

TIMEOUT_MS = 20_000
#: The protocol in a child process: spawning it, one patient and one virtual patient.
JOB_TIMEOUT_MS = 90_000
browser_only = pytest.mark.skipif(not uikit.chromium_available(),
                                  reason=f"no Chromium at {uikit.CHROMIUM} "
                                         "(scripts/ci_chromium.sh installs it)")


def _cells(r: dict[tuple[str, str, str], float | None]) -> list[dict[str, Any]]:
    return [{"muscle": m, "task": t, "scenario": s, "r": v, "r_paper": PAPER_R[m][s][t]}
            for (m, t, s), v in r.items()]


def _grid(value: float) -> dict[tuple[str, str, str], float | None]:
    return {(m, t, s): value for m in PAPER_R for s in PAPER_R[m] for t in PAPER_R[m][s]}


# --- the tables, no browser -----------------------------------------------------------------


def test_r_tables_put_ours_beside_the_papers():
    r = _grid(0.25)
    r[("tricep", "push", "resistant")] = None  # an undefined ratio
    md = tables.r_tables(_cells(r))
    assert md.count("| scenario | vertical | horizontal | push |") == 2
    bicep, tricep = md.split("**Tricep pressure**")
    assert "| sensitive | **25.0 %** (65.3 %) | **25.0 %** (83.0 %) | **25.0 %** (40.1 %) |" \
        in bicep
    assert "| resistant | **25.0 %** (38.0 %) | **25.0 %** (-34.2 %) | **–** (38.0 %) |" \
        in tricep


def test_comparison_gives_b_minus_a_per_cell():
    a, b = _grid(0.10), _grid(0.10)
    b[("bicep", "vertical", "normal")] = 0.35
    b[("tricep", "horizontal", "sensitive")] = -0.05
    b[("tricep", "push", "normal")] = None
    diff = tables.differences(_cells(a), _cells(b))
    assert diff[("bicep", "vertical", "normal")] == pytest.approx(0.25)
    assert diff[("tricep", "horizontal", "sensitive")] == pytest.approx(-0.15)
    assert diff[("tricep", "push", "normal")] is None
    assert diff[("bicep", "push", "resistant")] == 0.0
    md = tables.compare_tables(_cells(a), _cells(b), "v1", "v2")
    assert "| vertical · normal | 10.0 % | 35.0 % | **+25.0** | 44.4 % |" in md
    assert "| horizontal · sensitive | 10.0 % | -5.0 % | **-15.0** | -38.0 % |" in md
    assert "| push · normal | 10.0 % | – | – | 43.3 % |" in md
    assert "v2 relieved the pads more in 1 of 18 cells and less in 1." in md


def test_population_table_gives_median_and_iqr():
    summary = [{"muscle": m, "task": t, "scenario": s, "median_r": 0.2, "q1_r": 0.1,
                "q3_r": 0.3} for m, t, s in _grid(0)]
    md = tables.population_table({"n": 5, "summary": summary})
    assert md.startswith("Over 5 virtual patients")
    assert "| normal | 20.0 % [10.0 %, 30.0 %] |" in md


# --- in the browser -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, uikit.World]]:
    with uikit.serve(tmp_path_factory.mktemp("ui-exp")) as (running, world):
        # A second version of P-A1 that differs in one rule of f_Ed (not active).
        with running.app.state.sessions() as db:
            patient = db.get(Patient, world.patient_a)
            base = TuningProfile()
            draft = Draft.load(patient.id, 1, 1, base)
            draft.set_controller("f_Ed", rule_table.with_cell(
                draft.controller("f_Ed"), "still", "resistant", "increase"))
            profiles.create_version(db, patient, 1, "a bolder resistant gain", draft.profile,
                                    None)
            db.commit()
        yield running, world


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=uikit.CHROMIUM, args=uikit.CHROMIUM_ARGS,
                              timeout=TIMEOUT_MS)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000},
                                  accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    yield page
    context.close()


def _open(page: Any, url: str, email: str) -> Any:
    uikit.login(page, url, email)
    uikit.choose(page, page.locator("body"), "Patient", "P-A1")
    page.get_by_text("Active profile").wait_for()
    page.get_by_role("tab", name="Experiments").click()
    page.get_by_text("The paper's protocol for").wait_for()
    # viser's tab panels have no role: the tab's column is the intro's wrapper's parent.
    return page.locator(f"xpath={PANEL}")


PANEL = "//p[starts-with(normalize-space(.), \"The paper's protocol for\")]/../.."


#: Records every value the Experiments tab's progress bar shows (a mutation observer, so a
#: quick step between two polls of the test is not missed).
WATCH_PROGRESS = """() => {
    window.__progress = [];
    const look = () => {
        const intro = [...document.querySelectorAll('p')].find(
            p => p.innerText.startsWith("The paper's protocol for"));
        if (!intro) return;
        const panel = intro.parentElement.parentElement;
        for (const s of panel.querySelectorAll('.mantine-Progress-section')) {
            const v = Number(s.getAttribute('aria-valuenow'));
            const seen = window.__progress;
            if (!seen.length || seen[seen.length - 1] !== v) seen.push(v);
        }
    };
    new MutationObserver(look).observe(document.body, {subtree: true, childList: true,
        attributes: true, attributeFilter: ['aria-valuenow', 'style']});
    look();
}"""


def _result(app: Any, experiment_id: int) -> dict[str, Any]:
    with app.state.sessions() as db:
        row = db.get(Experiment, experiment_id)
        assert row is not None and row.status == "done", row and (row.status, row.error)
        return json.loads(row.result)


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f} %"


@browser_only
def test_clinician_runs_the_protocol_and_compares_two_versions(served, page):
    running, _ = served
    panel = _open(page, running.url, "ot@ui.test")
    assert uikit.dropdown_value(panel, "Profile version") == "v1 (active)"
    uikit.field_row(panel, "Virtual patients").locator("input").fill("1")
    page.evaluate(WATCH_PROGRESS)
    page.get_by_role("button", name="Run the paper protocol").click()
    page.get_by_text(re.compile(r"^Running: #1 \(v1\)")).wait_for()
    finished = page.get_by_text(re.compile(r"^Finished: #1 \(v1\)"))
    finished.wait_for(timeout=JOB_TIMEOUT_MS)
    seen = page.evaluate("window.__progress")
    assert seen[-1] == 100 and seen == sorted(seen), seen
    assert any(0 < v < 100 for v in seen), seen  # the bar moved through the run

    # The two tables: every cell holds the row's r and the paper's, as the job stored them.
    result = _result(running.app, 1)
    text = panel.inner_text()
    for c in result["cells"]:
        assert f"{_pct(c['r'])} ({_pct(c['r_paper'])})" in text, c
    assert "Bicep pressure" in text and "Tricep pressure" in text
    assert re.search(r"Experiment #1: version 1, seed 0, the nominal virtual patient and 1 "
                     r"more · done", text)
    # The Fig. 4-style plot, decoded from the row's PNG (1350 x 810 px).
    figure = panel.locator("img").last
    page.wait_for_function("img => img.complete && img.naturalWidth === 1350",
                           arg=figure.element_handle())
    with page.expect_download() as download:
        page.get_by_role("button", name="Download the figure (PNG)").click()
    assert download.value.suggested_filename == "P-A1_experiment1_v1_fig4.png"

    # Compare v1 (A) with v2 (B): both run, then the tables side by side with B - A.
    page.get_by_text("Compare two versions", exact=True).click()
    compare = uikit.folder(panel, "Compare two versions")
    uikit.choose(page, compare, "Version A", "v1 (active)")
    uikit.choose(page, compare, "Version B", "v2")
    page.get_by_role("button", name="Run both and compare").click()
    page.get_by_text(re.compile(r"^Finished: #2 \(v1\); #3 \(v2\)")).wait_for(
        timeout=JOB_TIMEOUT_MS)
    page.get_by_text("#2 v1 against #3 v2", exact=False).wait_for()
    a, b = _result(running.app, 2), _result(running.app, 3)
    diff = tables.differences(a["cells"], b["cells"])
    text = panel.inner_text()
    row = next(c for c in a["cells"] if c["muscle"] == "bicep" and c["task"] == "vertical"
               and c["scenario"] == "resistant")
    other = next(c for c in b["cells"] if (c["muscle"], c["task"], c["scenario"]) ==
                 ("bicep", "vertical", "resistant"))
    d = diff[("bicep", "vertical", "resistant")]
    assert re.search(rf"vertical · resistant\s+{re.escape(_pct(row['r']))}\s+"
                     rf"{re.escape(_pct(other['r']))}\s+{re.escape(f'{100 * d:+.1f}')}", text)
    # Same seed, so v1's runs agree exactly: the comparison shows the versions, not noise.
    assert a["cells"] == result["cells"]

    with running.app.state.sessions() as db:
        started = db.scalars(select(AuditEntry).where(AuditEntry.action == "experiment.start"))
        assert [(e.actor_email, e.target, json.loads(e.new)["profile_version"])
                for e in started] == [("ot@ui.test", "experiment:1", 1),
                                      ("ot@ui.test", "experiment:2", 1),
                                      ("ot@ui.test", "experiment:3", 2)]


def _run_jobs(app: Any, patient_id: int, runs: list[tuple[int, int]]) -> list[int]:
    """Start (version, seed) runs as the clinician through the service, wait until done."""
    with app.state.sessions() as db:
        clinician = db.scalar(select(User).where(User.email == "ot@ui.test"))
        ids = [experiments.start(db, clinician, patient_id, version, 0, seed, "127.0.0.1",
                                 app.state.experiments,
                                 app.state.settings.max_experiments).id
               for version, seed in runs]
    deadline = time.monotonic() + JOB_TIMEOUT_MS / 1000
    while True:
        with app.state.sessions() as db:
            states = [db.get(Experiment, i).status for i in ids]
        if all(s in ("done", "failed") for s in states):
            break
        assert time.monotonic() < deadline, states
        time.sleep(0.2)
    assert states == ["done"] * len(ids)
    return ids


@browser_only
def test_viewer_sees_results_but_cannot_run(served, page):
    running, world = served
    old, new = _run_jobs(running.app, world.patient_a, [(1, 0), (2, 5)])
    panel = _open(page, running.url, "viewer@ui.test")
    page.get_by_text("running experiments needs the role").wait_for()
    assert not page.get_by_role("button", name="Run the paper protocol").is_visible()
    assert not page.get_by_role("button", name="Run both and compare").is_visible()
    assert uikit.field_row(panel, "Virtual patients").locator("input").is_disabled()
    assert uikit.dropdown_value(panel, "Results of").startswith(f"#{new} · v2 · done")
    page.get_by_text(re.compile(rf"^Experiment #{new}: version 2, seed 5")).wait_for()
    assert "Tricep pressure" in panel.inner_text()
    # Looking at an older run beside it needs no role either.
    labels = uikit.dropdown_options(page, panel, "Compare with")
    uikit.choose(page, panel, "Compare with", next(x for x in labels
                                                   if x.startswith(f"#{old} ")))
    page.get_by_text(f"#{new} v2 against #{old} v1", exact=False).wait_for()
    page.get_by_text("different seeds", exact=False).wait_for()
    with running.app.state.sessions() as db:
        assert db.scalars(select(AuditEntry).where(
            AuditEntry.action == "experiment.start",
            AuditEntry.actor_email == "viewer@ui.test")).first() is None
