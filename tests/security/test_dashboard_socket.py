"""The dashboard's websocket, through the proxy and on viser's own port: who gets in, who sees
what, and where viser listens."""

from __future__ import annotations

import threading
import time

import jwt
import pytest
import seckit
import srvkit

from clinic_ui import mount
from clinic_ui.config import DashboardSettings
from clinic_ui.cookie import derive_key
from clinic_ui.tickets import AUDIENCE, HEADER
from server.app import create_app

API = seckit.API
#: What a viser client offers; the dashboard pins viser 1.1.1.
PROTOCOLS = [seckit.VISER_PROTOCOL]


@pytest.fixture(scope="module")
def client(stack):
    with stack.client() as c:
        yield c


def _through_proxy(stack: seckit.Stack, cookie: str | None, *, origin: str | None = None,
                   until: bytes | None = None, linger: float = 0.0,
                   timeout: float = 10.0) -> seckit.WsOutcome:
    headers = seckit.cookie_header(cookie) if cookie is not None else {}
    if origin is not None:
        headers["Origin"] = origin
    return seckit.ws_session(f"{stack.ws_url}/ui", headers=headers, subprotocols=PROTOCOLS,
                             send=[seckit.camera_message()],
                             until=(lambda data: until in data) if until else None,
                             linger=linger, timeout=timeout)


def _direct(stack: seckit.Stack, ticket: str | None, *, until: bytes | None = None,
            linger: float = 0.0, timeout: float = 10.0) -> seckit.WsOutcome:
    headers = {HEADER: ticket} if ticket is not None else {}
    return seckit.ws_session(f"ws://127.0.0.1:{stack.viser_port}/", headers=headers,
                             subprotocols=PROTOCOLS, send=[seckit.camera_message()],
                             until=(lambda data: until in data) if until else None,
                             linger=linger, timeout=timeout)


def _no_patient_data(outcome: seckit.WsOutcome, world: srvkit.World) -> None:
    for secret in (world.code_a, world.code_b, b"patient of team", world.clin_a.email):
        secret = secret.encode() if isinstance(secret, str) else secret
        assert secret not in outcome.data, secret


def test_the_proxy_refuses_the_websocket_without_a_live_login(stack, client,
                                                              record_property) -> None:
    """The dashboard websocket through the proxy is refused at the handshake without a cookie,
    with each forged, re-signed or ended cookie, and with a live one from another origin; a
    live cookie from the page's own origin gets viser's scene."""
    forged = seckit.forged_cookies(stack, client)
    tries = 0
    for name, value in {"no cookie": None, **forged}.items():
        out = _through_proxy(stack, value)
        tries += 1
        assert not out.opened and out.status == 403, (name, out)
    live = seckit.dashboard_login(client, stack.world.clin_a.email)
    for origin in ("https://evil.example", "http://127.0.0.1.evil.example",
                   f"http://localhost:{stack.served.port}"):
        out = _through_proxy(stack, live, origin=origin)
        tries += 1
        assert not out.opened and out.status == 403, (origin, out)
    ok = _through_proxy(stack, live, origin=f"http://127.0.0.1:{stack.served.port}",
                        until=stack.world.code_a.encode())
    assert ok.opened and stack.world.code_a.encode() in ok.data  # the positive control
    record_property("tries", tries + 1)


def test_another_teams_clinician_sees_none_of_their_patients(stack, client) -> None:
    """A clinician of team B logged in to the dashboard receives their own patient's code and
    nothing of team A's patient (code, notes) over the whole websocket stream."""
    w = stack.world
    cookie = seckit.dashboard_login(client, w.clin_b.email)
    out = _through_proxy(stack, cookie, until=w.code_b.encode(), linger=1.5, timeout=20)
    assert out.opened and w.code_b.encode() in out.data, "the dashboard was not built"
    assert w.code_a.encode() not in out.data and b"patient of team A" not in out.data


def _ticket(claims: dict, key: bytes) -> str:
    return jwt.encode(claims, key, algorithm="HS256")


def test_viser_directly_without_a_valid_ticket_is_refused(stack, record_property) -> None:
    """A websocket straight to viser's port is closed by the server, with no patient data, when
    it has no ticket, a forged, expired, replayed or mismatched one, or one for an ended login;
    one fresh ticket for a live login gets that user's dashboard."""
    w, ui = stack.world, stack.app.state.ui
    key = derive_key(seckit.SECRET, "ticket")
    login = ui.logins.open(w.clin_a.id, w.clin_a.email, "127.0.0.1")
    ended = ui.logins.open(w.clin_a.id, w.clin_a.email, "127.0.0.1")
    ui.logins.end(ended.sid, "logged out")
    now = int(time.time())
    claims = {"sid": login.sid, "sub": str(w.clin_a.id), "aud": AUDIENCE, "jti": "j1",
              "iat": now, "exp": now + 30}
    replayed = ui.tickets.issue(login.sid, w.clin_a.id)
    first = _direct(stack, replayed, until=w.code_a.encode())
    assert not first.refused and w.code_a.encode() in first.data  # the positive control
    tickets = {
        "no ticket": None,
        "garbage": "not-a-ticket",
        "signed with another key": _ticket(claims, derive_key("other-key-" + "y" * 30,
                                                              "ticket")),
        "signed with the API's key": _ticket(claims, seckit.SECRET.encode()),
        "an API token": w.clin_a.token,
        "expired": _ticket({**claims, "jti": "j2", "iat": now - 60, "exp": now - 30}, key),
        "another audience": _ticket({**claims, "jti": "j3", "aud": "exotune-api"}, key),
        "replayed": replayed,
        "for an ended login": ui.tickets.issue(ended.sid, w.clin_a.id),
        "another user than the login's": ui.tickets.issue(login.sid, w.admin.id),
        "for a login that never was": ui.tickets.issue("no-such-login", w.clin_a.id),
    }
    for name, ticket in tickets.items():
        out = _direct(stack, ticket, timeout=10)
        assert out.refused, (name, "left open", out.code, len(out.data))
        _no_patient_data(out, w)
    ui.logins.end(login.sid, "logged out")
    record_property("tries", len(tickets) + 1)


def test_deactivating_a_user_ends_their_dashboard_at_once(stack, client) -> None:
    """When an admin deactivates a clinician through the API, the clinician's open dashboard
    websocket is closed within seconds and their login is over (the page and its state say
    so), as the API refuses their token at once."""
    w = stack.world
    email = "leaving@clinic.example"
    acc = srvkit.add_user(stack.app.state.sessions, stack.settings, email, "clinician",
                          team_id=w.team_a)
    cookie = seckit.dashboard_login(client, email)
    result: dict[str, seckit.WsOutcome] = {}
    reader = threading.Thread(target=lambda: result.setdefault("ws", _through_proxy(
        stack, cookie, timeout=15)))
    reader.start()
    built = time.monotonic() + 20
    while not any(ws.ctx.viewer.user_id == acc.id for ws in stack.app.state.dashboard.workspaces()):
        assert time.monotonic() < built, "the dashboard was not built"
        time.sleep(0.05)
    r = client.patch(f"{API}/users/{acc.id}", headers=w.admin.headers,
                     json={"is_active": False})
    assert r.status_code == 200, r.text
    t0 = time.monotonic()
    reader.join(timeout=20)
    assert not reader.is_alive()
    out = result["ws"]
    assert out.opened and out.code == 4001, (out.code, out.reason)
    assert time.monotonic() - t0 < 5, "the websocket stayed open"
    assert client.get("/login/state", headers=seckit.cookie_header(cookie)).status_code == 401
    assert client.get("/ui/", headers=seckit.cookie_header(cookie)).status_code == 303
    assert client.get(f"{API}/auth/me", headers=acc.headers).status_code == 401


def _loopback_only(sockets: list[tuple[str, str, int]], port: int) -> None:
    mine = [s for s in sockets if s[2] == port]
    assert mine, f"nothing listens on {port}: {sockets}"
    assert all(family == "tcp" and addr == "127.0.0.1" for family, addr, _ in mine), mine


def test_viser_listens_on_loopback_only(stack, tmp_path) -> None:
    """viser's port is bound to 127.0.0.1 only (read from the kernel's socket table), also
    when the API itself is configured to listen on every address (as in a container)."""
    _loopback_only(seckit.listening(), stack.viser_port)
    settings = srvkit.make_settings(f"sqlite:///{tmp_path / 'wide.db'}", host="0.0.0.0",
                                    create_demo=False)
    app = create_app(settings, migrate=True)
    dashboard = mount(app, settings, ui=DashboardSettings())
    port = dashboard.start()  # the dashboard alone; the API is never served on 0.0.0.0 here
    try:
        _loopback_only(seckit.listening(), port)
    finally:
        dashboard.stop()
        app.state.engine.dispose()
