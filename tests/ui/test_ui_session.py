"""Live sessions in headless Debian Chromium: the first run (`exotune serve`, the printed
password, the demo patient, a simulated arm tuned live within a minute); a clinician starts a
simulated session and sees
the elbow and the plots move, e-stops it (standby, as the REST API and the audit log say),
resumes, changes a setting and sees its event, calibrates, tries an edited profile on the
device without saving it, and stops; a viewer watches and may only press E-STOP."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uikit
from sqlalchemy import func, select

from server.audit.models import AuditEntry
from server.profiles.models import ProfileVersion
from server.sessions.manager import session_for
from server.sessions.schemas import SessionStart
from server.users.models import User

pytestmark = pytest.mark.skipif(not uikit.chromium_available(),
                                reason=f"no Chromium at {uikit.CHROMIUM} "
                                       "(scripts/ci_chromium.sh installs it)")
TIMEOUT_MS = 20_000
#: The guided calibration takes 9 s of wall-clock time (3 phases of 3 s).
CALIBRATION_MS = 30_000

#: Each uPlot chart's title, x range, newest values and a digest of all its values.
PLOTS_JS = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(u => {
    const c = u.chart;
    let digest = 0;
    for (const s of c.data.slice(1)) for (const v of s) if (Number.isFinite(v)) digest += v;
    return {title: c.root.querySelector('.u-title')?.textContent ?? '', digest,
            x: [c.scales.x.min, c.scales.x.max],
            last: c.data.slice(1).map(s => s[s.length - 1])};
})"""


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, uikit.World]]:
    with uikit.serve(tmp_path_factory.mktemp("session")) as running:
        yield running


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=uikit.CHROMIUM, args=uikit.CHROMIUM_ARGS,
                              timeout=TIMEOUT_MS)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any, served: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    yield page
    context.close()
    _stop_all(served[0].app)


def _stop_all(app: Any) -> None:
    mgr = app.state.session_manager
    with app.state.sessions() as db:
        admin = db.scalar(select(User).where(User.email == "admin@ui.test"))
        for live in mgr.all():
            mgr.stop(db, session_for(db, admin, live.id), admin, "127.0.0.1")


def _login(page: Any, url: str, email: str) -> None:
    uikit.login(page, url, email)
    # Headless Chromium draws WebGL in software and viser says so in a notification over
    # the top-left corner, where the live panel docks.
    notice = page.get_by_text("Software WebGL rendering detected")
    try:
        notice.wait_for(timeout=5000)
    except Exception:
        return
    page.locator("button.mantine-Notification-closeButton").first.click()
    notice.wait_for(state="hidden")


def _session_id(app: Any) -> int:
    live = app.state.session_manager.all()
    assert len(live) == 1
    return live[0].id


def _rest_status(url: str, session_id: int) -> str:
    with httpx.Client(base_url=url, trust_env=False, timeout=10.0) as http:
        token = http.post("/api/v1/auth/login", data={
            "username": "ot@ui.test", "password": uikit.PASSWORD}).json()["access_token"]
        body = http.get(f"/api/v1/sessions/{session_id}",
                        headers={"Authorization": f"Bearer {token}"}).json()
    return body["status"]


def _readout(page: Any) -> str:
    return page.locator("p", has_text=re.compile(r"· elbow ")).first.inner_text()


def _elbow(page: Any) -> float:
    return float(re.search(r"elbow (-?\d+\.\d)°", _readout(page)).group(1))


def _plots(page: Any) -> dict[str, dict[str, Any]]:
    return {p["title"]: p for p in page.evaluate(PLOTS_JS)}


def _pick(page: Any, code: str) -> None:
    uikit.choose(page, page.locator("body"), "Patient", code)
    page.get_by_text("Active profile").wait_for()


def _audit(app: Any, action: str, session_id: int) -> list[AuditEntry]:
    with app.state.sessions() as db:
        return list(db.scalars(select(AuditEntry).where(
            AuditEntry.action == action, AuditEntry.target == f"session:{session_id}")
            .order_by(AuditEntry.id)))


def test_clinician_runs_a_simulated_session(served, page):
    running, _ = served
    app = running.app
    _login(page, running.url, "ot@ui.test")
    _pick(page, "P-A1")
    page.get_by_role("tab", name="Session", exact=True).click()
    page.get_by_text("No session runs for").wait_for()
    assert page.get_by_role("button", name="E-STOP").count() == 0
    body = page.locator("body")
    uikit.choose(page, body, "Thresholds", "sensitive (10 %)")
    uikit.field_row(body, "Virtual patient").locator("input").fill("3")
    page.get_by_role("button", name="Start session").click()
    estop = page.get_by_role("button", name="E-STOP")
    estop.wait_for()
    sid = _session_id(app)

    # The elbow and the plots move over time.
    page.locator("p", has_text=re.compile(r"· elbow ")).wait_for()
    page.wait_for_function("() => Object.keys(window.__viserTestpoints?.uplots ?? {}).length"
                           " >= 6")
    angles, before = [_elbow(page)], _plots(page)
    for _ in range(8):
        page.wait_for_timeout(500)
        angles.append(_elbow(page))
    after = _plots(page)
    angles.append(_elbow(page))
    assert max(angles) - min(angles) > 2.0, angles
    assert set(before) >= {"Efforts and ΔE (%)", "Gains", "Elbow angle (°)", "Intention I_h",
                           "Pad pressures (V)"} and len(before) == 6
    for title, plot in after.items():
        assert plot["digest"] != before[title]["digest"], title  # the window slides on
        assert plot["x"] == [-20.0, 0.0], title  # seconds before now, on a fixed axis
    # The plot's newest elbow point is the session's elbow as the readout showed it (it may
    # hold still at a stop between two looks, so it is not compared with the earlier look).
    newest = after["Elbow angle (°)"]["last"][0]
    assert min(angles) - 5.0 <= newest <= max(angles) + 5.0, (newest, angles)
    # Hidden for a while (another tab of the live panel), the plots still follow.
    page.get_by_role("tab", name="Inference").click()
    page.get_by_text(re.compile(r"^Dominant muscle (bicep|tricep)")).wait_for()
    page.wait_for_timeout(2500)
    page.get_by_role("tab", name="Signals").click()
    page.wait_for_timeout(1000)
    again = _plots(page)
    for title, plot in again.items():
        assert plot["x"] == [-20.0, 0.0] and plot["digest"] != after[title]["digest"], title
    assert after["Efforts and ΔE (%)"]["last"][3] == 10.0  # the sensitive threshold line
    assert "session started · ot@ui.test" in page.locator("p", has_text="Events").inner_text()

    # E-STOP: standby within a chunk, as the REST API and the audit log say.
    estop.click()
    page.get_by_text("STANDBY — E-STOP", exact=False).first.wait_for()
    assert app.state.session_manager.get(sid).snapshot().status == "standby"
    assert _rest_status(running.url, sid) == "standby"
    assert [e.actor_email for e in _audit(app, "session.estop", sid)] == ["ot@ui.test"]
    page.locator("p", has_text=re.compile(r"E-STOP · ot@ui\.test")).wait_for()  # its event

    page.get_by_role("button", name="Resume").click()
    page.get_by_text("● Running", exact=False).first.wait_for()
    assert _rest_status(running.url, sid) == "running"

    # A setting changed here is audited and appears among the events.
    uikit.choose(page, body, "Movement", "constant")
    page.locator("p", has_text=re.compile(r"movement type proportional → constant")).wait_for()
    [change] = _audit(app, "session.settings", sid)
    assert change.actor_email == "ot@ui.test" and "constant" in change.new
    uikit.field_row(body, "Threshold bicep %").locator("input").fill("30")
    uikit.field_row(body, "Reason").locator("input").fill("starts too easily")
    page.get_by_role("button", name="Apply thresholds and gains").click()
    page.locator("p", has_text=re.compile(r"thresholds 10/10 → 30/10")).wait_for()
    assert _audit(app, "session.settings", sid)[-1].reason == "starts too easily"
    snap = app.state.session_manager.get(sid).snapshot()
    assert (snap.threshold_bicep, snap.threshold_tricep) == (30.0, 10.0)

    page.get_by_role("button", name="Stop session").click()
    page.get_by_text("No session runs for").wait_for()
    assert app.state.session_manager.all() == []
    assert [e.action for e in _audit(app, "session.stop", sid)] == ["session.stop"]


def test_guided_calibration_prompts_and_progress(served, page):
    running, _ = served
    _login(page, running.url, "ot@ui.test")
    _pick(page, "P-A1")
    page.get_by_role("tab", name="Session", exact=True).click()
    page.get_by_role("button", name="Start session").click()
    page.get_by_role("button", name="E-STOP").wait_for()
    page.get_by_role("button", name="Start calibration").click()
    page.get_by_text("step 1 of 3", exact=False).first.wait_for()
    assert "Relax the arm" in page.locator("p", has_text="step 1 of 3").first.inner_text()
    page.get_by_text("step 2 of 3", exact=False).first.wait_for()
    page.get_by_text("step 3 of 3", exact=False).first.wait_for()
    assert page.locator(".mantine-Progress-root").count() >= 2  # tab and E-STOP panel
    page.get_by_text("Calibration done", exact=False).wait_for(timeout=CALIBRATION_MS)
    [done] = _audit(running.app, "session.calibrate", _session_id(running.app))
    assert done.actor_email == "ot@ui.test"


def test_try_an_edited_profile_on_the_device_without_saving(served, page):
    running, _ = served
    app = running.app
    _login(page, running.url, "ot@ui.test")
    _pick(page, "P-A1")
    page.get_by_role("tab", name="Session", exact=True).click()
    page.get_by_role("button", name="Start session").click()
    page.get_by_role("button", name="E-STOP").wait_for()
    with app.state.sessions() as db:
        versions = db.scalar(select(func.count()).select_from(ProfileVersion))
    page.get_by_role("tab", name="Rules").click()
    ed = uikit.folder(page.locator("body"), "f_Ed · dominant gain (Table I)")
    uikit.choose(page, uikit.folder(ed, "I_h is still"), "G_d normal", "no change")
    page.get_by_text(re.compile("1 unsaved change")).wait_for()
    page.get_by_role("button", name="Try on device (not saved)").click()
    page.get_by_text("Trying on the device — not saved").wait_for()
    page.get_by_text(re.compile(r"Tuning with an unsaved profile tried by ot@ui\.test"))\
        .wait_for()
    [tried] = _audit(app, "session.try_profile", _session_id(app))
    assert tried.reason == "tried on the device, not saved"
    assert '"then": "no_change"' in tried.new or '"then":"no_change"' in tried.new
    with app.state.sessions() as db:
        assert db.scalar(select(func.count()).select_from(ProfileVersion)) == versions
    page.get_by_role("tab", name="Inference").click()
    page.get_by_text(re.compile(r"^Controllers: an unsaved profile tried by")).wait_for()
    page.get_by_text(re.compile(r"^I_h still · G_d normal → no change · \*?\*?\d+ %")).wait_for()


def test_viewer_watches_and_may_only_e_stop(served, page):
    running, world = served
    app = running.app
    mgr = app.state.session_manager
    with app.state.sessions() as db:
        ot = db.scalar(select(User).where(User.email == "ot@ui.test"))
        row = mgr.start(db, ot, SessionStart.model_validate({
            "patient_id": world.patient_a, "device": {"kind": "sim"}}), "127.0.0.1")
    _login(page, running.url, "viewer@ui.test")
    _pick(page, "P-A1")  # the session already running is shown at once
    estop = page.get_by_role("button", name="E-STOP")
    estop.wait_for()
    page.get_by_role("tab", name="Session", exact=True).click()
    page.get_by_text("starting and changing one needs a clinician", exact=False).wait_for()
    for name in ("Start session", "Stop session", "Apply thresholds and gains",
                 "Start calibration", "Try on device (not saved)"):
        button = page.get_by_role("button", name=name)
        assert button.count() == 0 or not button.first.is_visible(), name
    body = page.locator("body")
    assert uikit.field_row(body, "Gain bicep").locator("input").first.is_disabled()
    start = time.monotonic()
    first = _elbow(page)
    while _elbow(page) == first and time.monotonic() - start < 10:
        page.wait_for_timeout(200)
    assert _elbow(page) != first
    estop.click()
    page.get_by_text("A clinician can resume", exact=False).first.wait_for()
    assert mgr.get(row.id).snapshot().standby_reason == "estop"
    assert [e.actor_email for e in _audit(app, "session.estop", row.id)] == ["viewer@ui.test"]
    resume = page.get_by_role("button", name="Resume")
    assert resume.count() == 0 or not resume.first.is_visible()


def _serve(tmp: Path) -> tuple[subprocess.Popen[str], queue.Queue[str]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env.update(EXOTUNE_DATA_DIR=str(tmp / "data"), EXOTUNE_PORT=str(uikit.free_port()),
               EXOTUNE_HOST="127.0.0.1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], env=env,
                            cwd=str(Path(__file__).resolve().parents[2]), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    threading.Thread(target=read, daemon=True).start()
    return proc, lines


def _printed(lines: queue.Queue[str], pattern: str, seen: list[str],
             deadline: float) -> re.Match[str]:
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        if match := re.search(pattern, line):
            return match
    raise AssertionError(f"{pattern!r} not printed; the server said:\n{''.join(seen)}")


def test_first_run_a_simulated_arm_tuned_live_within_a_minute(browser, tmp_path):
    """The issue's "Done when": the printed URL and password, the demo patient there, a
    simulated session in a couple of clicks, the arm moving and the gains being tuned."""
    proc, lines = _serve(tmp_path)
    seen: list[str] = []
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    try:
        deadline = time.monotonic() + 90  # migrations and the numba cache on a fresh start
        url = _printed(lines, r"exotune on (http://127\.0\.0\.1:\d+)/ ", seen,
                       deadline).group(1)
        password = _printed(lines, r"one-time password \(shown only now\): (\S+)", seen,
                            deadline).group(1)
        _printed(lines, r"Uvicorn running on", seen, deadline)
        page = context.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        began = time.monotonic()
        page.goto(url + "/")
        page.fill("#email", "admin@exotune.local")
        page.fill("#password", password)
        page.click("button[type=submit]")
        page.get_by_text("exotune ·").wait_for()
        _pick(page, "DEMO-001")
        page.get_by_role("tab", name="Session", exact=True).click()
        page.get_by_role("button", name="Start session").click()
        page.get_by_role("button", name="E-STOP").wait_for(timeout=45_000)
        page.locator("p", has_text=re.compile(r"· elbow ")).wait_for()
        readings = []
        while time.monotonic() - began < 60 and len(readings) < 20:
            text = _readout(page)
            readings.append((float(re.search(r"elbow (-?\d+\.\d)°", text).group(1)),
                             float(re.search(r"G bicep (\d+\.\d+)", text).group(1))))
            page.wait_for_timeout(400)
        elapsed = time.monotonic() - began
        angles, gains = zip(*readings, strict=True)
        assert max(angles) - min(angles) > 2.0, readings  # the arm moves
        assert len(set(gains)) > 3, readings  # the tuner changes the bicep gain
        assert elapsed < 60, f"{elapsed:.0f} s from the login page to a tuned arm"
    finally:
        context.close()
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
