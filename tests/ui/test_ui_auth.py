"""The dashboard's login, cookie, tickets, proxy and identity hook, without a browser."""

from __future__ import annotations

import asyncio
import threading
import time
import warnings
from pathlib import Path

import msgspec
import pytest
import uikit
import viser
from sqlalchemy import select
from viser import _messages
from websockets.asyncio.client import connect

from clinic_ui import cookie, mount, viser_hook
from clinic_ui.config import DashboardSettings
from clinic_ui.logins import IDLE, LOGGED_OUT, LoginStore
from clinic_ui.tickets import HEADER, Tickets
from server.app import create_app
from server.audit.models import AuditEntry
from server.core.config import Settings

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*starlette.testclient.*")
    from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


# --- logins, cookie, tickets ----------------------------------------------------------------


def test_login_ends_after_idle_timeout_and_activity_postpones_it():
    clock = Clock()
    store = LoginStore(idle_s=60, clock=clock)
    ended: list[str] = []
    store.on_end(lambda login, reason: ended.append(reason))
    login = store.open(7, "a@b.c", "127.0.0.1")
    clock.now += 50
    assert store.touch(login.sid) is login
    clock.now += 50  # 100 s after opening, 50 s after the touch
    assert store.get(login.sid) is login
    clock.now += 11
    assert store.get(login.sid) is None
    assert ended == [IDLE]
    assert store.ended_reason(login.sid) == IDLE


def test_watchers_hear_the_end_once_and_late_watchers_at_once():
    store = LoginStore(idle_s=60)
    login = store.open(1, "a@b.c", "")
    heard: list[str] = []
    store.watch(login.sid, heard.append)
    store.end(login.sid, LOGGED_OUT)
    store.end(login.sid, LOGGED_OUT)
    store.watch(login.sid, heard.append)
    assert heard == [LOGGED_OUT, LOGGED_OUT]


def test_sweep_ends_every_idle_login():
    clock = Clock()
    store = LoginStore(idle_s=10, clock=clock)
    a, b = store.open(1, "a", ""), store.open(2, "b", "")
    clock.now += 5
    store.touch(b.sid)
    clock.now += 6
    assert store.sweep() == 1
    assert store.get(a.sid) is None and store.get(b.sid) is b


def test_cookie_signature_refuses_tampering():
    signer = cookie.CookieSigner(cookie.derive_key("k" * 40, "cookie"))
    value = signer.sign("abc")
    assert signer.unsign(value) == "abc"
    other = cookie.CookieSigner(cookie.derive_key("k" * 40, "ticket"))
    for bad in ("abd" + value[3:], value + "x", "abc", "", None, other.sign("abc")):
        assert signer.unsign(bad) is None


def test_tickets_redeem_once_and_expire():
    tickets = Tickets(b"t" * 32, ttl_s=2.0)  # exp is whole seconds: 0.5 s could be 0
    token = tickets.issue("sid-1", 3)
    ticket = tickets.redeem(token)
    assert ticket is not None and (ticket.sid, ticket.user_id) == ("sid-1", 3)
    assert tickets.redeem(token) is None  # single use
    late = tickets.issue("sid-1", 3)
    time.sleep(2.1)
    assert tickets.redeem(late) is None
    assert Tickets(b"x" * 32, 30).redeem(tickets.issue("s", 1)) is None  # another key
    assert tickets.redeem("not a ticket") is None and tickets.redeem(None) is None


# --- the identity hook on a real viser server -----------------------------------------------


def test_hook_reads_the_ticket_header_of_a_viser_client():
    viser_hook.check_viser_version()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    seen: list[str | None] = []
    done = threading.Event()

    @server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        seen.append(viser_hook.request_header(server, client, HEADER))
        done.set()

    async def connect_like_the_proxy() -> None:
        camera = _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.0, near=0.01,
            far=100.0, image_height=10, image_width=10, look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0))
        async with connect(f"ws://127.0.0.1:{server.get_port()}/", proxy=None,
                           subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                           additional_headers={HEADER: "the-ticket"}) as ws:
            await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
            await asyncio.to_thread(done.wait, 10)

    try:
        asyncio.run(connect_like_the_proxy())
    finally:
        server.stop()
    assert seen == ["the-ticket"]


# --- login routes and proxy through the app -------------------------------------------------


@pytest.fixture
def app(tmp_path: Path):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'a.db'}", secret_key=uikit.SECRET,
                        environment="production", create_demo=False,
                        login_max_failures_per_account=3)
    app = create_app(settings, migrate=True)
    uikit.seed(app)
    mount(app, settings, ui=DashboardSettings(idle_minutes=0.05))
    yield app
    app.state.engine.dispose()


def _login(client: TestClient, email: str = "ot@ui.test", password: str = uikit.PASSWORD):
    return client.post("/login", data={"email": email, "password": password},
                       follow_redirects=False)


def _audit(app, action: str) -> list[AuditEntry]:
    with app.state.sessions() as db:
        return list(db.scalars(select(AuditEntry).where(AuditEntry.action == action)))


def test_without_a_login_only_the_login_form(app):
    with TestClient(app) as client:
        root = client.get("/", follow_redirects=False)
        assert root.status_code == 303 and root.headers["location"] == "ui/"
        page = client.get("/ui/", follow_redirects=False)
        assert page.status_code == 303 and page.headers["location"] == "../login"
        form = client.get("/login")
        assert form.status_code == 200 and 'type="password"' in form.text
        assert "P-A1" not in form.text and "frame-ancestors 'none'" in \
            form.headers["content-security-policy"]
        with pytest.raises(WebSocketDisconnect) as refused, client.websocket_connect(
                "/ui", subprotocols=["viser-v1.1.1"]):
            pass
        assert refused.value.code == 1008


def test_login_sets_a_strict_httponly_cookie_and_is_audited(app):
    with TestClient(app) as client:
        response = _login(client)
        assert response.status_code == 303 and response.headers["location"] == "ui/"
        flags = response.headers["set-cookie"].lower()
        assert "httponly" in flags and "samesite=strict" in flags and "secure" not in flags
        page = client.get("/ui/")
        assert page.status_code == 200 and b"../login/state" in page.content
        assert page.headers["cache-control"] == "no-store"
        with client.websocket_connect("/ui", subprotocols=["viser-v1.1.1"]) as ws:
            assert ws.accepted_subprotocol == "viser-v1.1.1"
            assert ws.receive_bytes()  # viser's scene, through the proxy
            # The server ends the websocket (a logout) before the client leaves: leaving
            # first races the test client's cancel against the proxy's close handshake.
            client.post("/logout", follow_redirects=False)
            with pytest.raises(WebSocketDisconnect):
                _drain(ws)
    entries = _audit(app, "auth.login")
    assert [(e.actor_email, e.target) for e in entries] == [("ot@ui.test", "dashboard")]


def test_cookie_is_secure_over_https(app):
    with TestClient(app, base_url="https://exotune.test") as client:
        assert "secure" in _login(client).headers["set-cookie"].lower()


def test_wrong_password_is_refused_audited_and_rate_limited(app):
    with TestClient(app) as client:
        for _ in range(3):
            wrong = _login(client, password="not the password")
            assert wrong.status_code == 401 and "wrong email or password" in wrong.text
            assert "set-cookie" not in wrong.headers
        blocked = _login(client)  # the right password, but the account is locked a while
        assert blocked.status_code == 429 and "too many login attempts" in blocked.text
    assert len(_audit(app, "auth.login_failed")) == 3
    assert len(_audit(app, "auth.login_blocked")) == 1


def test_cross_site_login_post_is_refused(app):
    with TestClient(app) as client:
        response = client.post("/login", data={"email": "ot@ui.test",
                                               "password": uikit.PASSWORD},
                               headers={"Origin": "https://evil.example"},
                               follow_redirects=False)
        assert response.status_code == 403 and "set-cookie" not in response.headers


def _drain(ws) -> None:
    """Read until the server closes the websocket (viser sends its scene first)."""
    while True:
        ws.receive_bytes()


def test_logout_ends_the_login_and_its_websocket(app):
    with TestClient(app) as client:
        _login(client)
        with client.websocket_connect("/ui", subprotocols=["viser-v1.1.1"]) as ws:
            out = client.post("/logout", follow_redirects=False)
            assert out.status_code == 303 and out.headers["location"] == "login?ended=out"
            with pytest.raises(WebSocketDisconnect) as closed:
                _drain(ws)
            assert closed.value.code == 4001
        assert client.get("/ui/", follow_redirects=False).status_code == 303
        assert client.get("/login/state").json() == {"logged_in": False, "ended": "out"}
    assert [e.reason for e in _audit(app, "auth.logout")] == [LOGGED_OUT]


def test_idle_timeout_logs_out(app):
    with TestClient(app) as client:
        _login(client)
        assert client.get("/login/state").status_code == 200
        time.sleep(3.3)  # idle_minutes=0.05 is 3 s
        state = client.get("/login/state")
        assert state.status_code == 401 and state.json()["ended"] == "idle"
        assert client.get("/ui/", follow_redirects=False).headers["location"] == "../login"
    assert [e.reason for e in _audit(app, "auth.logout")] == [IDLE]
