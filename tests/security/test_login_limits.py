"""Login rate limits as an attacker meets them: per account (failures, from any address and
either way in, API or dashboard form) and per address (every attempt), 429 with Retry-After,
and a blocked answer that does not tell whether the password was right.

The design (server/users/service.authenticate over server/core/ratelimit.SlidingWindow): an
account's failures are counted whatever address they come from, and once over the limit the
account is blocked for everyone, its rightful user included, until the window has passed; the
per-address limit blocks one address for all accounts and leaves the others alone. Each test
makes an app of its own with small limits on the stack's database (the stack's world logs in)."""

from __future__ import annotations

import warnings
from typing import Any

import seckit
import srvkit

from clinic_ui import mount
from clinic_ui.config import DashboardSettings
from server.app import create_app

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*starlette.testclient.*")
    from fastapi.testclient import TestClient

WRONG = "not the password!"
WINDOW_S = 900.0


def _app(stack: seckit.Stack, **limits: Any) -> Any:
    settings = srvkit.make_settings(stack.settings.url, create_demo=False, **limits)
    app = create_app(settings, migrate=False)
    mount(app, settings, ui=DashboardSettings())  # the login form; viser is never started
    return app


def _from(app: Any, address: str) -> TestClient:
    return TestClient(app, client=(address, 50000), follow_redirects=False)


def _form(client: TestClient, email: str, password: str = seckit.PASSWORD) -> Any:
    return client.post("/login", data={"email": email, "password": password})


def _retry_after(r: Any, window: float) -> int:
    wait = int(r.headers["Retry-After"])
    assert 1 <= wait <= window + 1, wait
    return wait


def test_an_accounts_failures_block_it_from_every_address_and_way_in(stack) -> None:
    """After 3 failures for one account from one address, the right password for it gets 429
    with Retry-After from another address too, through the API and the dashboard form alike,
    with the same answer as a wrong password; other accounts are unaffected."""
    w = stack.world
    app = _app(stack, login_max_failures_per_account=3, login_max_attempts_per_address=1000)
    try:
        near, far = _from(app, "192.0.2.10"), _from(app, "198.51.100.20")
        for _ in range(3):
            assert srvkit.login(near, w.clin_a.email, WRONG).status_code == 401
        right = srvkit.login(far, w.clin_a.email)
        wrong = srvkit.login(far, w.clin_a.email, WRONG)
        for r in (right, wrong):
            assert r.status_code == 429 and "too many login attempts" in r.json()["detail"]
        assert abs(_retry_after(right, WINDOW_S) - _retry_after(wrong, WINDOW_S)) <= 1
        assert "access_token" not in right.text
        page = _form(far, w.clin_a.email)
        assert page.status_code == 429 and "set-cookie" not in page.headers
        assert "too many login attempts" in page.text
        # case and blanks do not make another account
        assert srvkit.login(far, f"  {w.clin_a.email.upper()} ").status_code == 429
        assert srvkit.login(near, w.view_a.email).status_code == 200
        assert _form(far, w.clin_b.email).status_code == 303
    finally:
        app.state.engine.dispose()


def test_switching_between_api_and_dashboard_earns_no_extra_tries(stack) -> None:
    """Failures through the API and through the dashboard form count together: two of one and
    one of the other block the account (limit 3)."""
    w = stack.world
    app = _app(stack, login_max_failures_per_account=3, login_max_attempts_per_address=1000)
    try:
        c = _from(app, "192.0.2.30")
        assert srvkit.login(c, w.view_b.email, WRONG).status_code == 401
        assert _form(c, w.view_b.email, WRONG).status_code == 401
        assert srvkit.login(c, w.view_b.email, WRONG).status_code == 401
        assert _form(c, w.view_b.email).status_code == 429
        assert srvkit.login(c, w.view_b.email).status_code == 429
    finally:
        app.state.engine.dispose()


def test_one_address_is_limited_across_accounts_and_no_other_is(stack) -> None:
    """An address that made 4 attempts (successes count too) on several accounts, known or
    not, gets 429 with Retry-After for any account; another address logs in to the same
    account at once."""
    w = stack.world
    app = _app(stack, login_max_failures_per_account=1000, login_max_attempts_per_address=4)
    try:
        near, far = _from(app, "203.0.113.5"), _from(app, "203.0.113.6")
        assert srvkit.login(near, w.clin_b.email).status_code == 200
        assert srvkit.login(near, "nobody@clinic.example", WRONG).status_code == 401
        assert _form(near, w.view_a.email, WRONG).status_code == 401
        assert srvkit.login(near, w.admin.email, WRONG).status_code == 401
        r = srvkit.login(near, w.admin.email)
        assert r.status_code == 429
        _retry_after(r, 60.0)
        assert _form(near, w.clin_b.email).status_code == 429
        assert srvkit.login(far, w.admin.email).status_code == 200
    finally:
        app.state.engine.dispose()


def test_unknown_and_malformed_accounts_are_limited_like_real_ones(stack) -> None:
    """An email no account has, and a 10 000-character one, get 401 (never a 500) and are
    blocked after the same number of failures as a real account."""
    app = _app(stack, login_max_failures_per_account=2, login_max_attempts_per_address=1000)
    try:
        c = _from(app, "192.0.2.40")
        for email in ("ghost@clinic.example", "x" * 10_000 + "@clinic.example"):
            for _ in range(2):
                assert srvkit.login(c, email, WRONG).status_code == 401
            assert srvkit.login(c, email, WRONG).status_code == 429
    finally:
        app.state.engine.dispose()
