"""The dashboard in headless Debian Chromium: login, patients, the tuner editor, saving,
logout, and what a viewer may not do."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
import uikit
from sqlalchemy import select

from server.audit.models import AuditEntry

pytestmark = pytest.mark.skipif(not uikit.chromium_available(),
                                reason=f"no Chromium at {uikit.CHROMIUM} "
                                       "(scripts/ci_chromium.sh installs it)")
TIMEOUT_MS = 20_000
F_ED = "f_Ed · dominant gain (Table I)"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, uikit.World]]:
    with uikit.serve(tmp_path_factory.mktemp("ui")) as running:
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
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    yield page
    context.close()


def _url(served: Any) -> str:
    return served[0].url


def _pick_patient(page: Any, code: str) -> None:
    uikit.choose(page, page.locator("body"), "Patient", code)
    page.get_by_text("Active profile").wait_for()


def _text(locator: Any) -> str:
    return locator.inner_text().strip()


def test_unauthenticated_browser_sees_only_the_login_form(served, page):
    url = _url(served)
    page.goto(url + "/")
    assert page.url == url + "/login"
    assert page.locator("input[type=password]").count() == 1
    assert "P-A1" not in page.content()
    page.goto(url + "/ui/")
    assert page.url == url + "/login"
    # The dashboard's websocket is refused without a login: it never opens. (Tried from a
    # page of the origin without the login page's CSP, which would block it client-side.)
    page.goto(url + "/login/state")
    outcome = page.evaluate("""() => new Promise(resolve => {
        setTimeout(() => resolve("no answer"), 10000);
        const ws = new WebSocket(location.origin.replace("http", "ws") + "/ui",
                                 ["viser-v1.1.1"]);
        ws.onopen = () => resolve("open");
        ws.onclose = (e) => resolve("closed " + e.code);
    })""")
    assert outcome == "closed 1006"


def test_wrong_password_is_refused(served, page):
    url = _url(served)
    page.goto(url + "/login")
    page.fill("#email", "ot@ui.test")
    page.fill("#password", "not the password")
    page.click("button[type=submit]")
    page.get_by_role("alert").wait_for()
    assert "wrong email or password" in _text(page.get_by_role("alert"))
    assert page.url.endswith("/login")
    assert page.context.cookies() == []


def test_clinician_edits_a_rule_sees_checks_and_surface_and_saves(served, browser, page):
    url = _url(served)
    uikit.login(page, url, "ot@ui.test")
    body = page.locator("body")
    # The care team's patients only (P-B1 is another team's).
    assert uikit.dropdown_options(page, body, "Patient") == ["— choose a patient —", "P-A1"]
    _pick_patient(page, "P-A1")
    page.get_by_role("tab", name="Rules").click()
    ed = uikit.folder(body, F_ED)
    summary = page.get_by_text(re.compile(r"^Surface of f_Ed:"))
    summary.wait_for()
    before_summary = _text(summary)
    checks = page.locator("p", has_text=re.compile(r"^Checks:"))
    assert "warning" in _text(checks)
    page.get_by_text("Warnings", exact=True).click()  # unfold the warnings
    unused = page.locator("li", has_text="f_Ed · delta.no_change")
    page.locator("li", has_text="f_Eo · delta.increase").wait_for()
    assert unused.count() == 0
    canvas = page.locator("canvas").first
    page.wait_for_timeout(500)  # the surfaces' first frames
    before_pixels = canvas.screenshot()

    still = uikit.folder(ed, "I_h is still")
    assert uikit.dropdown_value(still, "G_d resistant") == "no change"
    uikit.choose(page, still, "G_d resistant", "increase")

    unused.wait_for()  # the checks ran on the edit: nothing concludes "no change" any more
    assert "unused-term" in _text(unused)
    page.wait_for_function(
        "before => [...document.querySelectorAll('p')].some(p => "
        "p.innerText.startsWith('Surface of f_Ed:') && p.innerText !== before)",
        arg=before_summary)
    page.get_by_text(re.compile("1 unsaved change")).wait_for()
    page.wait_for_timeout(500)
    assert canvas.screenshot() != before_pixels  # the mesh in the scene was redrawn

    # Someone else opens the same profile meanwhile (another browser, same clinician).
    other_context = browser.new_context(viewport={"width": 1400, "height": 1000})
    other = other_context.new_page()
    other.set_default_timeout(TIMEOUT_MS)
    uikit.login(other, url, "ot@ui.test")
    _pick_patient(other, "P-A1")

    page.get_by_role("button", name="Save as new version…").click()
    dialog = page.get_by_role("dialog")
    uikit.field_row(dialog, "Reason").locator("textarea").fill(
        "Arm lags when starting from rest with a resistant gain")
    dialog.get_by_role("button", name="Save", exact=True).click()
    page.get_by_text(re.compile(r"version 2 \(active\)")).wait_for()
    page.get_by_role("tab", name="Versions").click()
    assert uikit.dropdown_value(body, "Version").startswith("v2 ·")

    # The other browser's base is now stale: its save gets the API's 409 message.
    other.get_by_role("tab", name="Rules").click()
    other_still = uikit.folder(uikit.folder(other.locator("body"), F_ED), "I_h is still")
    uikit.choose(other, other_still, "G_d normal", "decrease")
    other.get_by_role("button", name="Save as new version…").click()
    other_dialog = other.get_by_role("dialog")
    uikit.field_row(other_dialog, "Reason").locator("textarea").fill("A change of my own")
    other_dialog.get_by_role("button", name="Save", exact=True).click()
    other.get_by_text(re.compile("is stale")).first.wait_for()
    other_context.close()

    app = served[0].app
    with app.state.sessions() as db:
        saved = db.scalars(select(AuditEntry).where(AuditEntry.action == "profile.create",
                                                    AuditEntry.actor_email == "ot@ui.test"))
        assert [e.reason for e in saved] == [
            "Arm lags when starting from rest with a resistant gain"]


def test_log_out_returns_to_the_login_form(served, page):
    url = _url(served)
    uikit.login(page, url, "ot@ui.test")
    page.get_by_role("button", name="Log out").click()
    page.wait_for_url("**/login?ended=out")
    page.get_by_text("You have logged out.").wait_for()
    page.goto(url + "/ui/")
    assert page.url == url + "/login"


def test_viewer_cannot_save(served, page):
    uikit.login(page, _url(served), "viewer@ui.test")
    _pick_patient(page, "P-A1")
    page.get_by_role("tab", name="Rules").click()
    page.get_by_text("saving needs a clinician", exact=False).wait_for()
    assert page.get_by_role("button", name="Save as new version…").count() == 0 or \
        not page.get_by_role("button", name="Save as new version…").is_visible()
    still = uikit.folder(uikit.folder(page.locator("body"), F_ED), "I_h is still")
    assert uikit.field_row(still, "G_d resistant").locator("input").first.is_disabled()
    assert page.locator("text=New patient").count() == 0 or \
        not page.locator("text=New patient").first.is_visible()



def test_versions_export_import_and_make_active(served, page, tmp_path):
    url = _url(served)
    uikit.login(page, url, "admin@ui.test")  # an admin sees every care team's patients
    _pick_patient(page, "P-B1")
    page.get_by_role("tab", name="Versions").click()
    body = page.locator("body")
    page.get_by_text("Controller files", exact=True).click()
    files = uikit.folder(body, "Controller files")
    uikit.choose(page, files, "Format", "fis")
    with page.expect_download() as download:
        page.get_by_role("button", name="Download from this version").click()
    assert download.value.suggested_filename == "P-B1_v1_f_Ed.fis"
    saved = tmp_path / "f_Ed.fis"
    download.value.save_as(saved)
    assert "[System]" in saved.read_text()

    # The file comes back (as if tuned in MATLAB) into f_Ed of the editor, then one more edit.
    tuned = tmp_path / "tuned_f_Ed.fis"
    tuned.write_text(saved.read_text())
    page.locator("input[type=file]").set_input_files(str(tuned))
    page.get_by_text(re.compile("imported f_Ed from tuned_f_Ed.fis")).wait_for()
    page.get_by_role("tab", name="Rules").click()
    ed = uikit.folder(body, F_ED)
    uikit.choose(page, uikit.folder(ed, "I_h is movement"), "G_d sensitive", "increase")
    page.get_by_role("button", name="Save as new version…").click()
    dialog = page.get_by_role("dialog")
    uikit.field_row(dialog, "Reason").locator("textarea").fill("Tuned offline in MATLAB")
    uikit.field_row(dialog, "Make it the active version").locator("input").uncheck()
    dialog.get_by_role("button", name="Save", exact=True).click()
    page.get_by_text(re.compile(r"version 2 ·")).wait_for()

    page.get_by_role("tab", name="Versions").click()
    uikit.choose(page, body, "Version", uikit.dropdown_options(page, body, "Version")[0])
    page.get_by_text(re.compile(r"difference\(s\) from version 1")).wait_for()
    page.get_by_role("button", name="Make active…").click()
    dialog = page.get_by_role("dialog")
    uikit.field_row(dialog, "Reason").locator("textarea").fill("Use the MATLAB tuning")
    dialog.get_by_role("button", name="Make active", exact=True).click()
    page.get_by_text(re.compile(r"version 2 \(active\)")).wait_for()

    app = served[0].app
    with app.state.sessions() as db:
        actions = [(e.action, e.reason) for e in db.scalars(
            select(AuditEntry).where(AuditEntry.actor_email == "admin@ui.test",
                                     AuditEntry.action.like("profile.%")))]
    assert actions == [("profile.import", "Tuned offline in MATLAB"),
                       ("profile.activate", "Use the MATLAB tuning")]
