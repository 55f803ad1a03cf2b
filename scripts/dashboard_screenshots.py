"""Regenerate the dashboard screenshots in docs/img/ from a real browser session.

Starts exotune (API + dashboard) on a throw-away database seeded like the browser tests, logs
in with headless Debian Chromium and saves one picture per main view. Run it with the venv's
Python after scripts/ci_chromium.sh: ``.venv/bin/python scripts/dashboard_screenshots.py``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "ui"))

import uikit  # noqa: E402  (the test helpers: server in a thread, seeded world, Chromium)

OUT = ROOT / "docs" / "img"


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
        browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
