"""Every route of the whole app (REST API and dashboard) refuses what it must: no login, bad or
forged credentials, the wrong role, another care team's patient; refusals change nothing and
tell nothing. The API's rows come from tests/server/test_permissions.py (one table of how to
call each route); the dashboard's are here. The websockets are in test_dashboard_socket.py and
test_tokens.py; the inventory test below fails for any route or websocket nobody covers."""

from __future__ import annotations

import re
from typing import Any

import pytest
import seckit
import srvkit
import test_permissions as perm
from fastapi.routing import APIWebSocketRoute, iter_route_contexts
from starlette.routing import WebSocketRoute

API = seckit.API

#: The dashboard's HTTP routes: "public" (anyone), "login" (only with a live login).
DASHBOARD = {
    ("GET", "/"): "public",
    ("GET", "/login"): "public",
    ("POST", "/login"): "public",
    ("POST", "/logout"): "login",
    ("GET", "/login/state"): "login",
    ("GET", "/ui"): "public",
    ("GET", "/ui/{path}"): "login",
}
#: Every websocket of the app, and the tests that cover it.
WEBSOCKETS = {
    "/ui": "test_dashboard_socket.py: the proxy",
    "/ui/": "test_dashboard_socket.py: the proxy",
    f"{API}/sessions/{{session_id}}/telemetry": "test_tokens.py: telemetry",
}


def websocket_paths(app: Any) -> set[str]:
    # FastAPI >= 0.16x nests included routers; iter_route_contexts flattens them
    return {ctx.path_format for ctx in iter_route_contexts(app.routes)
            if isinstance(ctx.original_route, APIWebSocketRoute | WebSocketRoute)}


def test_every_route_and_websocket_is_covered(stack) -> None:
    """Every HTTP route and websocket of the app with its dashboard mounted has a row here or
    in test_permissions (a new one without a row fails this test)."""
    served = srvkit.app_routes(stack.app)
    known = perm.PUBLIC | set(perm.ROUTES) | set(DASHBOARD)
    assert served - known == set(), "routes no security test covers"
    assert known - served == set(), "rows for routes the app does not serve"
    assert websocket_paths(stack.app) == set(WEBSOCKETS)


def request_for(stack: seckit.Stack, key: tuple[str, str], patient: int) -> tuple[str, dict]:
    """The URL and request arguments of ``key`` about ``patient`` (test_permissions' builders,
    whose session and experiment ids come from its two tables, filled here with the stack's)."""
    perm.LIVE.clear()
    perm.LIVE.update(stack.sessions)
    perm.DONE.clear()
    perm.DONE.update(stack.experiments)
    return perm.ROUTES[key].build(stack.world, patient)


def call(client, stack: seckit.Stack, key: tuple[str, str], headers: dict[str, str],
         patient: int | None = None, params: dict[str, str] | None = None) -> Any:
    url, kwargs = request_for(stack, key, patient or stack.world.patient_a)
    if params:
        kwargs = {**kwargs, "params": {**kwargs.get("params", {}), **params}}
    return client.request(key[0], url, headers=headers, **kwargs)


@pytest.fixture(scope="module")
def client(stack):
    with stack.client() as c:
        yield c


@pytest.fixture(scope="module")
def admin_cookie(stack, client) -> str:
    return seckit.dashboard_login(client, stack.world.admin.email)


@pytest.fixture(scope="module")
def bad(stack) -> dict[str, dict[str, str]]:
    return seckit.bad_credentials(stack)


@pytest.fixture(scope="module")
def forged(stack, client) -> dict[str, str]:
    return seckit.forged_cookies(stack, client)


def _no_leak(r: Any, world: srvkit.World) -> None:
    assert world.code_a not in r.text and "patient of team A" not in r.text, r.text


@pytest.mark.parametrize("key", perm.GUARDED, ids=perm.ids)
def test_api_route_refuses_what_it_must(stack, client, admin_cookie, bad, key,
                                        record_property) -> None:
    """Each API route answers 401 without a token, to each bad or forged one, to the
    dashboard's cookie and to a token in the query string; 403 to the wrong role (even one whose
    token claims admin); 404 for another team's patient exactly as for none; nothing changes."""
    w = stack.world
    route = perm.ROUTES[key]
    before = srvkit.snapshot(stack.engine)
    tries = 0

    def expect(status: int, r: Any, why: str) -> None:
        nonlocal tries
        tries += 1
        assert r.status_code == status, (why, r.status_code, r.text[:300])
        _no_leak(r, w)

    r = call(client, stack, key, {})
    expect(401, r, "no token")
    assert r.headers["WWW-Authenticate"] == "Bearer"
    for name, headers in bad.items():
        expect(401, call(client, stack, key, headers), name)
    expect(401, call(client, stack, key, seckit.cookie_header(admin_cookie)), "login cookie")
    expect(401, call(client, stack, key, {}, params={"token": w.admin.token}), "query token")
    expect(401, call(client, stack, key, {}, params={"access_token": w.admin.token}),
           "query access_token")

    claims_admin = seckit.signed({"sub": str(w.view_a.id), "exp": 2**31, "typ": "access",
                                  "role": "admin"})
    for who in perm.DENIED[route.access]:
        r = call(client, stack, key, w.accounts[who].headers)
        expect(403, r, who)
        assert w.accounts[who].role in r.json()["detail"]
    if "view_a" in perm.DENIED[route.access]:
        expect(403, call(client, stack, key, srvkit.bearer(claims_admin)), "role claim")

    if route.scoped:
        outsiders = ["clin_b"] + (["view_b"] if route.access == "any" else [])
        for who in outsiders:
            h = w.accounts[who].headers
            r = call(client, stack, key, h, patient=w.patient_a)
            tries += 1
            _no_leak(r, w)
            if key == ("POST", perm.P):  # the team in the body is not theirs
                assert srvkit.is_missing_reference(r, "team_id"), (who, r.text)
                real = str(w.team_a)
            elif key in (("POST", perm.S), ("POST", perm.E)):  # nor the patient in the body
                assert srvkit.is_missing_reference(r, "patient_id"), (who, r.text)
                real = str(w.patient_a)
            else:
                assert r.status_code == 404, (who, r.text)
                named = route.named(w, w.patient_a) if route.named else w.patient_a
                real = str(named)
            ghost = call(client, stack, key, h, patient=seckit.GHOST)
            assert ghost.status_code == r.status_code
            assert ghost.text.replace(str(seckit.GHOST), real) == r.text, "tells them apart"
    assert srvkit.snapshot(stack.engine) == before
    record_property("tries", tries)


@pytest.mark.parametrize("key", perm.GUARDED, ids=perm.ids)
def test_api_route_checks_the_token_before_anything_else(stack, client, key) -> None:
    """Without a token each API route answers 401 even when its path ids, query and body are
    all invalid (an id of 0 or of 30 digits, a negative limit, a body that is not JSON): a
    caller who is not logged in learns nothing of what the route would accept."""
    method, template = key
    for bad_id in ("0", "9" * 30):
        url = re.sub(r"\{[^}]+\}", bad_id, template)
        r = client.request(method, url, params={"limit": "-5", "timeout": "x"},
                           content=b"{not json", headers={"Content-Type": "application/json"})
        assert r.status_code == 401, (url, r.status_code, r.text[:200])
        assert r.headers.get("WWW-Authenticate") == "Bearer"


def test_the_resources_the_matrix_names_exist(stack, client) -> None:
    """The rows the matrix asks about as an outsider exist (the admin reads each one), so its
    404s come from the care-team rule, not from a wrong id."""
    w, h = stack.world, stack.world.admin.headers
    for pid in (w.patient_a, w.patient_b):
        assert client.get(f"{API}/patients/{pid}", headers=h).status_code == 200
        assert client.get(f"{API}/sessions/{stack.sessions[pid]}", headers=h).status_code == 200
        assert client.get(f"{API}/experiments/{stack.experiments[pid]}",
                          headers=h).status_code == 200
    r = client.get(f"{API}/sessions/{stack.sessions[w.patient_a]}/recording.csv",
                   headers=w.view_a.headers)
    assert r.status_code == 200 and w.code_a in r.text  # the owner's own team reads it


UI_PATHS = ("", "index.html", "assets/index.js", "../../etc/passwd", "%2e%2e/%2e%2e/etc/passwd",
            "..%2f..%2fetc%2fpasswd")


@pytest.mark.parametrize("key", sorted(DASHBOARD), ids=lambda k: f"{k[0]} {k[1]}")
def test_dashboard_route_refuses_without_a_live_login(stack, client, forged, key,
                                                      record_property) -> None:
    """Each dashboard route without a live login (no cookie, or a forged, re-signed or ended
    one) gives the login form, a redirect to it or 401, never viser's page; cross-site posts get
    403; nothing changes."""
    w = stack.world
    cookies = {"no cookie": None, **forged}
    before = srvkit.snapshot(stack.engine)
    tries = 0
    path = key[1]
    for name, value in cookies.items():
        headers = seckit.cookie_header(value) if value is not None else {}
        tries += 1
        if path == "/ui/{path}":
            for sub in UI_PATHS:
                status, got, body = seckit.raw_get(stack.served.port, f"/ui/{sub}", headers)
                assert status == 303 and got["location"].endswith("login"), (name, sub, status)
                assert b"viser" not in body.lower() and b"root:" not in body
                tries += 1
            r = client.get("/ui/", headers=headers)
        elif path == "/login/state":
            r = client.get(path, headers=headers)
            assert r.status_code == 401 and r.json()["logged_in"] is False, name
        elif key == ("POST", "/login"):
            r = client.post(path, headers={**headers, "Origin": "https://evil.example"},
                            data={"email": w.admin.email, "password": seckit.PASSWORD})
            assert r.status_code == 403 and "set-cookie" not in r.headers, name
        elif key == ("POST", "/logout"):
            r = client.post(path, headers={**headers, "Origin": "https://evil.example"})
            assert r.status_code == 403, name
        elif key == ("GET", "/login"):
            r = client.get(path, headers=headers)
            assert r.status_code == 200 and 'type="password"' in r.text, name
        else:  # "/" and "/ui" only redirect
            r = client.get(path, headers=headers)
            assert r.status_code in (303, 308) and r.headers["location"] == "ui/", name
        assert b"viser" not in r.content.lower(), name
        _no_leak(r, w)
    assert srvkit.snapshot(stack.engine) == before
    record_property("tries", tries)


def test_the_login_form_escapes_what_it_echoes(stack, client) -> None:
    """A failed login whose email holds markup gets the form back with that markup escaped."""
    r = client.post("/login", data={"email": '"><script>alert(1)</script>@x.example',
                                    "password": "wrong password 1"})
    assert r.status_code == 401 and "wrong email or password" in r.text
    assert "<script>alert(1)" not in r.text and "&lt;script&gt;alert(1)" in r.text


def test_a_live_login_reaches_the_page_but_not_the_files_around_it(stack, client) -> None:
    """With a live login viser's page is served (the watcher added), while paths that climb out
    of viser's build directory get 404 and no file content."""
    cookie = seckit.dashboard_login(client, stack.world.view_a.email)
    page = client.get("/ui/", headers=seckit.cookie_header(cookie))
    assert page.status_code == 200 and b"../login/state" in page.content
    for sub in UI_PATHS[3:]:
        status, _, body = seckit.raw_get(stack.served.port, f"/ui/{sub}",
                                         seckit.cookie_header(cookie))
        assert status == 404 and b"root:" not in body, (sub, status)
