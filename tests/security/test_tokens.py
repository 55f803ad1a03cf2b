"""Bearer tokens over their life: what a login issues, expiry (also for a token the server has
already verified once), users deactivated, deleted or demoted while their token lives, and the
telemetry websocket's tokens. Every API route's refusal of tampered tokens is in
test_access.py."""

from __future__ import annotations

import json
import time
from urllib.parse import quote

import jwt
import pytest
import seckit
import srvkit

API = seckit.API


@pytest.fixture(scope="module")
def client(stack):
    with stack.client() as c:
        yield c


def _reads(stack: seckit.Stack) -> list[str]:
    """Routes on each way a token is checked: get_current_user, an admin role check, the hot
    read path (its own query), a session's export."""
    w = stack.world
    return [f"{API}/auth/me", f"{API}/patients/{w.patient_a}/profiles/1",
            f"{API}/patients/{w.patient_a}", f"{API}/sessions/{stack.sessions[w.patient_a]}"]


def test_a_login_issues_a_token_with_an_id_and_times_only(stack, client) -> None:
    """The token a login returns names the user by id, expires after the configured minutes and
    carries nothing else (no email, name or role to leak or to trust)."""
    r = srvkit.login(client, stack.world.clin_a.email)
    assert r.status_code == 200, r.text
    token = r.json()["access_token"]
    header = jwt.get_unverified_header(token)
    claims = jwt.decode(token, options={"verify_signature": False})
    assert header == {"alg": "HS256", "typ": "JWT"}
    assert set(claims) == {"sub", "iat", "exp", "typ"}
    assert claims["sub"] == str(stack.world.clin_a.id) and claims["typ"] == "access"
    assert claims["exp"] - claims["iat"] == stack.settings.token_minutes * 60
    assert client.get(f"{API}/auth/me", headers=srvkit.bearer(token)).status_code == 200


def test_a_token_stops_working_at_its_expiry_even_once_verified(stack, client) -> None:
    """A token valid for three more seconds works on every kind of route (and is cached as
    verified), then gets 401 on each of them once its expiry has passed."""
    w = stack.world
    exp = int(time.time()) + 3
    token = seckit.signed({"sub": str(w.view_a.id), "iat": exp - 60, "exp": exp,
                           "typ": "access"})
    for url in _reads(stack):
        assert client.get(url, headers=srvkit.bearer(token)).status_code == 200, url
    time.sleep(max(0.0, exp - time.time()) + 0.2)
    for url in _reads(stack):
        r = client.get(url, headers=srvkit.bearer(token))
        assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer", url


def test_deactivated_and_deleted_users_lose_access_at_once(stack, client) -> None:
    """A user's working token gets 401 everywhere from the moment an admin deactivates them
    (and again when reactivated it works), and from the moment their row is deleted."""
    w = stack.world
    sessions, settings = stack.app.state.sessions, stack.settings
    acc = srvkit.add_user(sessions, settings, "short.stay@clinic.example", "viewer",
                          team_id=w.team_a)
    for url in _reads(stack):
        assert client.get(url, headers=acc.headers).status_code == 200, url
    r = client.patch(f"{API}/users/{acc.id}", headers=w.admin.headers, json={"is_active": False})
    assert r.status_code == 200
    for url in _reads(stack):
        assert client.get(url, headers=acc.headers).status_code == 401, url
    assert client.patch(f"{API}/users/{acc.id}", headers=w.admin.headers,
                        json={"is_active": True}).status_code == 200
    assert client.get(f"{API}/auth/me", headers=acc.headers).status_code == 200

    gone = srvkit.add_user(sessions, settings, "gone.soon@clinic.example", "viewer",
                           team_id=w.team_a)
    assert client.get(f"{API}/auth/me", headers=gone.headers).status_code == 200
    with stack.engine.begin() as conn:
        from sqlalchemy import text

        conn.execute(text("DELETE FROM care_team_members WHERE user_id = :i"), {"i": gone.id})
        conn.execute(text("DELETE FROM users WHERE id = :i"), {"i": gone.id})
    for url in _reads(stack):
        assert client.get(url, headers=gone.headers).status_code == 401, url


def test_the_role_comes_from_the_database_not_from_the_token(stack, client) -> None:
    """A clinician demoted to viewer is refused edits with their old token at once (403), and a
    viewer's validly signed token that claims the admin role is still a viewer's."""
    w = stack.world
    acc = srvkit.add_user(stack.app.state.sessions, stack.settings, "demoted@clinic.example",
                          "clinician", team_id=w.team_a)
    patch = {"notes": "patient of team A"}  # the notes they already have: nothing changes
    assert client.patch(f"{API}/patients/{w.patient_a}", headers=acc.headers,
                        json=patch).status_code == 200
    assert client.patch(f"{API}/users/{acc.id}", headers=w.admin.headers,
                        json={"role": "viewer"}).status_code == 200
    r = client.patch(f"{API}/patients/{w.patient_a}", headers=acc.headers, json=patch)
    assert r.status_code == 403 and "you are viewer" in r.json()["detail"]
    claims_admin = seckit.signed({"sub": str(w.view_a.id), "exp": int(time.time()) + 600,
                                  "typ": "access", "role": "admin", "is_admin": True})
    for url in (f"{API}/users", f"{API}/audit"):
        r = client.get(url, headers=srvkit.bearer(claims_admin))
        assert r.status_code == 403 and "you are viewer" in r.json()["detail"], url


@pytest.fixture(scope="module")
def live(stack, client):
    """A running simulated session of patient A (stopped at the end of the module)."""
    w = stack.world
    r = client.post(f"{API}/sessions", headers=w.clin_a.headers, json={
        "patient_id": w.patient_a, "tuner": False, "device": {"kind": "sim", "task": "push"}})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    yield sid
    client.post(f"{API}/sessions/{sid}/stop", headers=w.clin_a.headers)
    stack.app.state.session_manager.settle()


def _telemetry(stack: seckit.Stack, sid: int, *, token: str | None = None,
               headers: dict[str, str] | None = None) -> seckit.WsOutcome:
    query = f"?rate=20&token={quote(token, safe='')}" if token is not None else "?rate=20"
    return seckit.ws_session(f"{stack.ws_url}{API}/sessions/{sid}/telemetry{query}",
                             headers=headers, until=lambda data: b'"t"' in data, timeout=10)


def test_the_telemetry_websocket_refuses_bad_tokens_and_other_teams(stack, live,
                                                                   record_property) -> None:
    """The telemetry websocket of a running session is refused at the handshake without a
    token, with each bad or forged one (in the header or the query), and for another team's
    clinician exactly as for a session that does not exist; the own team's viewer gets frames."""
    w = stack.world
    ok = _telemetry(stack, live, token=w.view_a.token)
    assert ok.opened and b'"t"' in ok.data  # the positive control: frames arrive
    assert "theta_deg" in json.loads(ok.messages[0])
    tries = 1
    assert _telemetry(stack, live).status == 403
    for name, headers in seckit.bad_credentials(stack).items():
        out = _telemetry(stack, live, headers=headers)
        assert not out.opened and out.status == 403, (name, out)
        value = headers["Authorization"]
        if value.startswith("Bearer ") and value[7:]:  # the same token in the query string
            value = value[7:]
            out = _telemetry(stack, live, token=value)
            assert not out.opened and out.status == 403, (name, "query", out)
        tries += 2
    outsider = _telemetry(stack, live, token=w.clin_b.token)
    ghost = _telemetry(stack, seckit.GHOST, token=w.clin_b.token)
    assert not outsider.opened and (outsider.status, outsider.reason) == (ghost.status,
                                                                          ghost.reason)
    record_property("tries", tries + 3)
