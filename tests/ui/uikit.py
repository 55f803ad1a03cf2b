"""Helpers for the dashboard tests: an exotune server (API + dashboard) in a thread on
127.0.0.1, a seeded world of accounts and patients, and headless Debian Chromium.

Imported by the tests in this directory as ``uikit`` (pytest puts tests/ui on sys.path); not
named conftest so it cannot shadow tests/conftest.py.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import uvicorn

from clinic_ui import mount
from clinic_ui.config import DashboardSettings
from server.app import create_app
from server.core.config import Settings
from server.patients import service as patients
from server.patients.schemas import PatientCreate
from server.profiles import service as profiles
from server.users import service as users
from server.users.schemas import UserCreate
from sim_device.settings import TuningProfile

PASSWORD = "correct horse battery staple"
SECRET = "u" * 20 + "-ui-test-signing-key-" + "k" * 10
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]
#: Seeded accounts: email -> role. Clinic team A has the clinician and the viewer.
ACCOUNTS = {"admin@ui.test": "admin", "ot@ui.test": "clinician", "viewer@ui.test": "viewer",
            "other@ui.test": "clinician"}


@dataclass
class World:
    team_a: int
    team_b: int
    patient_a: int  # P-A1 in team A, with the paper's profile as version 1
    patient_b: int  # P-B1 in team B (invisible to team A)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def seed(app: Any) -> World:
    with app.state.sessions() as db:
        made = {e: users.create_user(db, UserCreate(email=e, full_name=e.split("@")[0].title(),
                                                    role=r, password=PASSWORD), None)
                for e, r in ACCOUNTS.items()}
        db.flush()
        a = users.create_team(db, "Clinic A", None)
        b = users.create_team(db, "Clinic B", None)
        for email in ("ot@ui.test", "viewer@ui.test"):
            users.add_member(db, a, made[email], None)
        users.add_member(db, b, made["other@ui.test"], None)
        pa = patients.create(db, PatientCreate(code="P-A1", team_id=a.id,
                                               notes="Left arm, post-stroke"), None)
        pb = patients.create(db, PatientCreate(code="P-B1", team_id=b.id, notes="Right arm"),
                             None)
        for p in (pa, pb):
            profiles.create_version(db, p, None, "the paper's presets", TuningProfile(), None)
        db.commit()
        return World(a.id, b.id, pa.id, pb.id)


class Running:
    """An app served by uvicorn in a background thread."""

    def __init__(self, app: Any, port: int) -> None:
        self.app = app
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                lifespan="on", ws="websockets-sansio")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def start(self, timeout: float = 30.0) -> None:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.05)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)


@contextmanager
def serve(tmp: Path, **ui: Any) -> Iterator[tuple[Running, World]]:
    """A fresh database, seeded, and exotune with its dashboard on a free loopback port."""
    settings = Settings(database_url=f"sqlite:///{tmp / 'ui.db'}", secret_key=SECRET,
                        environment="production", create_demo=False)
    app = create_app(settings, migrate=True)
    world = seed(app)
    mount(app, settings, ui=DashboardSettings(**ui))
    running = Running(app, free_port())
    running.start()
    try:
        yield running, world
    finally:
        running.stop()
        app.state.engine.dispose()


def chromium_available() -> bool:
    return os.access(CHROMIUM, os.X_OK)


# --- driving viser's GUI (Mantine components) -----------------------------------------------


def folder(scope: Any, title: str) -> Any:
    """The innermost folder under ``scope`` whose header reads ``title``."""
    return scope.locator("div[data-with-border='true']").filter(
        has=scope.page.get_by_text(title, exact=True)).last


def field_row(scope: Any, label: str) -> Any:
    """The row (label + input) of the GUI element labelled ``label`` under ``scope``."""
    # One XPath from the label up to its row: filtering every row with has= is far slower
    # on viser's large DOM.
    return scope.locator(
        f"xpath=.//label[normalize-space(.)={_xpath_literal(label)}]"
        "/ancestor::div[contains(@class, 'mantine-Flex-root')][1]").last


def _xpath_literal(text: str) -> str:
    return f"'{text}'" if "'" not in text else f'"{text}"'


#: How long one click waits for a dropdown to open before clicking again.
OPEN_WAIT_MS = 3_000


def open_dropdown(page: Any, scope: Any, label: str, timeout_ms: float = 30_000) -> None:
    """Click the dropdown labelled ``label`` until its list is open."""
    # force: Playwright's stability check waits for two equal animation frames, and frames
    # come slowly while software WebGL draws the scene; the elements are there and visible.
    # A forced click lands where the input was a moment ago: while viser is still laying the
    # panel out it can miss, so it is repeated (bounded) until the list shows.
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    listbox = page.get_by_role("listbox").filter(visible=True)
    deadline = time.monotonic() + timeout_ms / 1e3
    while True:
        field_row(scope, label).locator("input").first.click(force=True)
        try:
            listbox.first.wait_for(timeout=OPEN_WAIT_MS)
            return
        except PlaywrightTimeout:
            if time.monotonic() > deadline:
                raise AssertionError(f"the dropdown {label!r} did not open") from None


def choose(page: Any, scope: Any, label: str, option: str, tries: int = 4) -> None:
    """Pick ``option`` in the dropdown labelled ``label``, and see it picked."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    value = field_row(scope, label).locator("input").first
    for _ in range(tries):
        open_dropdown(page, scope, label)
        choice = page.get_by_role("option", name=option, exact=True)
        choice.wait_for()
        choice.click(force=True)  # forced (see open_dropdown), so it can miss the same way
        # The locator is resolved afresh each time: picking can rebuild the panel.
        until = time.monotonic() + OPEN_WAIT_MS / 1e3
        while time.monotonic() < until:
            try:
                if value.input_value(timeout=OPEN_WAIT_MS) == option:
                    return
            except PlaywrightTimeout:
                pass
            page.wait_for_timeout(100)
        page.keyboard.press("Escape")
    raise AssertionError(f"{option!r} could not be picked in the dropdown {label!r}; it shows "
                         f"{value.input_value()!r}")


def dropdown_value(scope: Any, label: str) -> str:
    return field_row(scope, label).locator("input").first.input_value()


def login(page: Any, url: str, email: str, password: str = PASSWORD) -> None:
    """Log in through the form and wait for the dashboard to be built."""
    page.goto(url + "/login")
    page.fill("#email", email)
    page.fill("#password", password)
    page.click("button[type=submit]")
    # The first page of a fresh server and browser can take a while on a loaded machine.
    page.wait_for_url("**/ui/", timeout=60_000)
    page.get_by_text("exotune ·").wait_for()


def dropdown_options(page: Any, scope: Any, label: str) -> list[str]:
    open_dropdown(page, scope, label)
    options = page.get_by_role("option")
    options.first.wait_for()
    names = [o.inner_text().strip() for o in options.all()]
    page.keyboard.press("Escape")
    return names
