"""Login attempts are limited per account (failures) and per client address (all attempts):
429 with Retry-After, recorded in the audit log; a successful login resets the account.

Each test makes its own app with small limits on the test's database; the ``world`` rows
(seeded through the default app, same signing key) serve it too."""

from __future__ import annotations

import time

from srvkit import API, TestClient, audit_rows, login

WRONG = "not the password!"


def test_failures_for_one_account_are_blocked_after_the_limit(make_app, world) -> None:
    app = make_app(login_max_failures_per_account=3, login_max_attempts_per_address=100)
    with TestClient(app) as client:
        for _ in range(3):
            assert login(client, world.clin_a.email, WRONG).status_code == 401
        r = login(client, world.clin_a.email)  # even the right password, now
        assert r.status_code == 429, r.text
        wait = int(r.headers["Retry-After"])
        assert 1 <= wait <= 900 + 1
        assert "too many" in r.json()["detail"]
        # case and blanks do not make a new account
        assert login(client, "  CLIN.A@clinic.example", WRONG).status_code == 429
        # other accounts from the same address are not affected
        assert login(client, world.view_a.email).status_code == 200
        blocked = audit_rows(app.state.engine, "auth.login_blocked")
        assert [(e["actor_email"], e["reason"]) for e in blocked] == [
            (world.clin_a.email, "too many attempts")] * 2
        assert len(audit_rows(app.state.engine, "auth.login_failed")) == 3


def test_unknown_accounts_are_limited_too(make_app, world) -> None:
    app = make_app(login_max_failures_per_account=2, login_max_attempts_per_address=100)
    with TestClient(app) as client:
        for _ in range(2):
            assert login(client, "ghost@clinic.example", WRONG).status_code == 401
        assert login(client, "ghost@clinic.example", WRONG).status_code == 429


def test_a_successful_login_resets_the_account_counter(make_app, world) -> None:
    app = make_app(login_max_failures_per_account=2, login_max_attempts_per_address=100)
    with TestClient(app) as client:
        assert login(client, world.clin_a.email, WRONG).status_code == 401
        assert login(client, world.clin_a.email).status_code == 200
        # one more: 2 failures in the window, but only 1 since the success
        assert login(client, world.clin_a.email, WRONG).status_code == 401
        assert login(client, world.clin_a.email).status_code == 200


def test_all_attempts_from_one_address_are_limited(make_app, world) -> None:
    app = make_app(login_max_failures_per_account=100, login_max_attempts_per_address=3)
    with TestClient(app, client=("192.0.2.10", 50000)) as near, \
            TestClient(app, client=("192.0.2.20", 50000)) as far:
        assert login(near, world.clin_a.email).status_code == 200  # successes count too
        assert login(near, "someone@clinic.example", WRONG).status_code == 401
        assert login(near, "another@clinic.example", WRONG).status_code == 401
        r = login(near, world.view_a.email)
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
        # another address may still log in, with the same account
        assert login(far, world.view_a.email).status_code == 200
    blocked = audit_rows(app.state.engine, "auth.login_blocked")
    assert [(e["actor_email"], e["address"]) for e in blocked] == [
        (world.view_a.email, "192.0.2.10")]


def test_the_account_block_ends_with_the_window(make_app, world) -> None:
    app = make_app(login_max_failures_per_account=2, login_max_attempts_per_address=100,
                   login_window_s=2.0)  # long enough for two Argon2 checks on a busy machine
    with TestClient(app) as client:
        for _ in range(2):
            assert login(client, world.clin_a.email, WRONG).status_code == 401
        r = login(client, world.clin_a.email)
        assert r.status_code == 429 and r.headers["Retry-After"] in ("1", "2")
        time.sleep(2.1)
        assert login(client, world.clin_a.email).status_code == 200


def test_limits_are_per_app_not_per_request(make_app, world) -> None:
    """The counters live in the app: separate clients of one app share them."""
    app = make_app(login_max_failures_per_account=2, login_max_attempts_per_address=100)
    with TestClient(app) as a:
        assert login(a, "ghost@clinic.example", WRONG).status_code == 401
    with TestClient(app) as b:
        assert login(b, "ghost@clinic.example", WRONG).status_code == 401
        assert login(b, "ghost@clinic.example", WRONG).status_code == 429
        assert b.get(f"{API}/auth/me").status_code == 401
