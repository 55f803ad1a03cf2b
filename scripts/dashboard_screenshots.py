"""Regenerate the dashboard screenshots in docs/img/ from a real browser session.

Starts exotune (API + dashboard) on a throw-away database seeded like the browser tests, logs
in with headless Debian Chromium and saves one picture per main view, then starts a simulated
session from the Session tab and saves the live view (arm, plots, E-STOP) and the inference
trace once the tuner has worked for a while. Run it with the venv's Python after
scripts/ci_chromium.sh: ``.venv/bin/python scripts/dashboard_screenshots.py``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "ui"))

import uikit  # noqa: E402  (the test helpers: server in a thread, seeded world, Chromium)

OUT = ROOT / "docs" / "img"
#: How long the simulated session runs before its pictures: a few repetitions of the task,
#: so the plots hold a full window and the gains have been tuned.
SESSION_S = 22


def main() -> int:
    from playwright.sync_api import sync_playwright

    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, uikit.serve(Path(tmp)) as (running, _), \
            sync_playwright() as p:
        browser = p.chromium.launch(executable_path=uikit.CHROMIUM, args=uikit.CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        page.set_default_timeout(20_000)
        page.goto(running.url + "/login")
        page.screenshot(path=str(OUT / "dashboard_login.png"))
        uikit.login(page, running.url, "ot@ui.test")
        # The software-WebGL notice is about this headless browser, not the dashboard.
        page.locator("button.mantine-Notification-closeButton").first.click()
        uikit.choose(page, page.locator("body"), "Patient", "P-A1")
        page.get_by_text("Active profile").wait_for()
        shots = {"dashboard_patient.png": "Patient", "dashboard_rules.png": "Rules",
                 "dashboard_memberships.png": "Memberships",
                 "dashboard_versions.png": "Versions"}
        for name, tab in shots.items():
            page.get_by_role("tab", name=tab).click()
            page.wait_for_timeout(1200)  # plots and the scene settle
            page.screenshot(path=str(OUT / name))
            print(OUT / name)
        page.get_by_role("tab", name="Session", exact=True).click()
        page.get_by_role("button", name="Start session").click()
        page.get_by_role("button", name="E-STOP").wait_for()
        page.wait_for_timeout(SESSION_S * 1000)
        page.screenshot(path=str(OUT / "dashboard_session.png"))
        print(OUT / "dashboard_session.png")
        page.get_by_role("tab", name="Inference").click()
        page.wait_for_timeout(1500)
        page.screenshot(path=str(OUT / "dashboard_trace.png"))
        print(OUT / "dashboard_trace.png")
        page.get_by_role("tab", name="Signals").click()
        page.get_by_role("button", name="E-STOP").click()
        page.get_by_text("STANDBY — E-STOP", exact=False).first.wait_for()
        page.wait_for_timeout(1200)
        page.screenshot(path=str(OUT / "dashboard_estop.png"))
        print(OUT / "dashboard_estop.png")
        page.get_by_role("button", name="Stop session").click()
        page.get_by_text("No session runs for").wait_for()
        browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
