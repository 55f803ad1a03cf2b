"""The permission matrix: every route of the app x (no token, bad tokens, wrong role, a patient
of another care team, the right role). The table below must name every route the app serves,
so a new route without a row here fails test_every_route_is_in_the_matrix."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jwt
import pytest
from sqlalchemy import text
from srvkit import (
    API,
    PASSWORD,
    SECRET,
    World,
    app_routes,
    default_spec,
    is_missing_reference,
    snapshot,
)

from server.core.security import create_token

#: Routes anyone may call: liveness, readiness, the login itself and the API documentation.
#: (The issue says "every route but /healthz and /readyz needs a token"; login cannot, and the
#: OpenAPI document and its viewers describe the API without any patient data.)
PUBLIC = {("GET", "/healthz"), ("GET", "/readyz"), ("POST", f"{API}/auth/login"),
          ("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/docs/oauth2-redirect"),
          ("GET", "/redoc")}

Request = tuple[str, dict[str, Any]]  # url, keyword arguments of client.request


@dataclass(frozen=True)
class Route:
    access: str  # "any" role, "editor" (clinician or admin) or "admin"
    ok: int  # the status of a successful call
    build: Callable[[World, int], Request]  # (world, patient id) -> the request
    scoped: bool = False  # about one patient: outside one's care teams it does not exist
    #: the id a 404 names, when it is not the patient's (a session's)
    named: Callable[[World, int], int] | None = None
    #: the state its patients' sessions must be in: None (no session), "running", "standby"
    session: str | None = None


#: patient id -> the id of a live session of that patient (started by the fixture below)
LIVE: dict[int, int] = {}


def _sid(w: World, pid: int) -> int:
    return LIVE.get(pid, GHOST)


def _session_route(access: str, ok: int, method_path: str, state: str = "running",
                   **kwargs: Any) -> Route:
    return Route(access, ok, lambda w, p: (f"{S}/{_sid(w, p)}{method_path}", kwargs), True,
                 named=_sid, session=state)


#: patient id -> the id of a finished experiment of that patient (inserted by the fixture)
DONE: dict[int, int] = {}


def _eid(w: World, pid: int) -> int:
    return DONE.get(pid, GHOST)


def _experiment_route(path: str) -> Route:
    return Route("any", 200, lambda w, p: (f"{E}/{_eid(w, p)}{path}", {}), True, named=_eid,
                 session="experiment")


def _start(w: World, pid: int) -> Request:
    return S, {"json": {"patient_id": pid, "device": {"kind": "sim", "task": "push"},
                        "tuner": False}}


def _profile(w: World, pid: int) -> Request:
    return f"{API}/patients/{pid}/profiles", {"json": {
        "base_version": 1, "reason": "a new version", "spec": default_spec()}}


def _import(w: World, pid: int) -> Request:
    from core_fuzzy import formats
    from sim_device.settings import TuningProfile

    text = formats.dumps(TuningProfile().controllers.f_Ed, "fis")
    return f"{API}/patients/{pid}/profiles/import", {"json": {
        "base_version": 1, "reason": "from MATLAB", "controller": "f_Ed", "format": "fis",
        "content": text}}


def _team_of(w: World, pid: int) -> int:
    return {w.patient_a: w.team_a, w.patient_b: w.team_b}.get(pid, GHOST)


#: An id no row has.
GHOST = 9999
P = f"{API}/patients"
S = f"{API}/sessions"
E = f"{API}/experiments"
ROUTES: dict[tuple[str, str], Route] = {
    ("GET", f"{API}/auth/me"): Route("any", 200, lambda w, p: (f"{API}/auth/me", {})),
    ("GET", f"{API}/users"): Route("admin", 200, lambda w, p: (f"{API}/users", {})),
    ("POST", f"{API}/users"): Route("admin", 201, lambda w, p: (f"{API}/users", {"json": {
        "email": "new@clinic.example", "role": "viewer", "password": PASSWORD}})),
    ("GET", f"{API}/users/{{user_id}}"): Route(
        "admin", 200, lambda w, p: (f"{API}/users/{w.view_a.id}", {})),
    ("PATCH", f"{API}/users/{{user_id}}"): Route(
        "admin", 200, lambda w, p: (f"{API}/users/{w.view_a.id}",
                                    {"json": {"full_name": "Changed"}})),
    ("GET", f"{API}/care-teams"): Route("any", 200, lambda w, p: (f"{API}/care-teams", {})),
    ("POST", f"{API}/care-teams"): Route(
        "admin", 201, lambda w, p: (f"{API}/care-teams", {"json": {"name": "Ward 9"}})),
    ("POST", f"{API}/care-teams/{{team_id}}/members"): Route(
        "admin", 200, lambda w, p: (f"{API}/care-teams/{w.team_a}/members",
                                    {"json": {"user_id": w.clin_b.id}})),
    ("DELETE", f"{API}/care-teams/{{team_id}}/members/{{user_id}}"): Route(
        "admin", 200, lambda w, p: (f"{API}/care-teams/{w.team_a}/members/{w.view_a.id}", {})),
    ("GET", P): Route("any", 200, lambda w, p: (P, {})),
    # scoped through the team in the body: another team's id is "no care team"
    ("POST", P): Route("editor", 201, lambda w, p: (P, {"json": {
        "code": f"NEW-{p}", "team_id": _team_of(w, p)}}), scoped=True),
    ("GET", f"{P}/{{patient_id}}"): Route("any", 200, lambda w, p: (f"{P}/{p}", {}), True),
    ("PATCH", f"{P}/{{patient_id}}"): Route(
        "editor", 200, lambda w, p: (f"{P}/{p}", {"json": {"notes": "changed"}}), True),
    ("GET", f"{P}/{{patient_id}}/profiles"): Route(
        "any", 200, lambda w, p: (f"{P}/{p}/profiles", {}), True),
    ("POST", f"{P}/{{patient_id}}/profiles"): Route("editor", 201, _profile, True),
    ("GET", f"{P}/{{patient_id}}/profiles/{{version}}"): Route(
        "any", 200, lambda w, p: (f"{P}/{p}/profiles/1", {}), True),
    ("GET", f"{P}/{{patient_id}}/profiles/{{version}}/diff/{{other}}"): Route(
        "any", 200, lambda w, p: (f"{P}/{p}/profiles/1/diff/1", {}), True),
    ("PUT", f"{P}/{{patient_id}}/profiles/active"): Route(
        "editor", 200, lambda w, p: (f"{P}/{p}/profiles/active",
                                     {"json": {"version": 1, "reason": "back to one"}}), True),
    ("GET", f"{P}/{{patient_id}}/profiles/{{version}}/controllers/{{filename}}"): Route(
        "any", 200, lambda w, p: (f"{P}/{p}/profiles/1/controllers/f_Ed.fis", {}), True),
    ("POST", f"{P}/{{patient_id}}/profiles/import"): Route("editor", 201, _import, True),
    ("GET", f"{API}/audit"): Route("admin", 200, lambda w, p: (f"{API}/audit", {})),
    # scoped through the patient in the body: another team's is "no patient"
    ("POST", S): Route("editor", 201, _start, True),
    ("GET", S): Route("any", 200, lambda w, p: (S, {})),
    ("GET", f"{S}/{{session_id}}"): _session_route("any", 200, ""),
    ("POST", f"{S}/{{session_id}}/stop"): _session_route("editor", 200, "/stop"),
    # anyone who sees a session may e-stop it: safety before roles
    ("POST", f"{S}/{{session_id}}/estop"): _session_route("any", 200, "/estop"),
    ("POST", f"{S}/{{session_id}}/resume"): _session_route("editor", 200, "/resume",
                                                           "standby"),
    ("PATCH", f"{S}/{{session_id}}/settings"): _session_route(
        "editor", 200, "/settings", json={"gain_bicep": 11.0, "reason": "matrix"}),
    ("POST", f"{S}/{{session_id}}/markers"): _session_route(
        "editor", 201, "/markers", json={"label": "matrix"}),
    ("POST", f"{S}/{{session_id}}/calibrate"): _session_route("editor", 202, "/calibrate"),
    ("GET", f"{S}/{{session_id}}/recording.csv"): _session_route("any", 200, "/recording.csv",
                                                                  "recorded"),
    ("GET", f"{S}/{{session_id}}/recording.edf"): _session_route("any", 200, "/recording.edf",
                                                                  "recorded"),
    ("GET", f"{API}/devices"): Route("editor", 200, lambda w, p: (f"{API}/devices", {
        "params": {"timeout": 0.2}})),
    ("POST", E): Route("editor", 202, lambda w, p: (E, {"json": {"patient_id": p}}), True),
    ("GET", E): Route("any", 200, lambda w, p: (E, {})),
    ("GET", f"{E}/{{experiment_id}}"): _experiment_route(""),
    ("GET", f"{E}/{{experiment_id}}/figure.png"): _experiment_route("/figure.png"),
}
GUARDED = sorted(ROUTES)
#: The roles that may not call a route, by its access.
DENIED = {"any": (), "editor": ("view_a",), "admin": ("clin_a", "view_a")}
#: The team-A member with the least rights who may call it.
ALLOWED = {"any": "view_a", "editor": "clin_a", "admin": "admin"}


@pytest.fixture(autouse=True)
def _sessions(request: pytest.FixtureRequest) -> Any:
    """For a session route, one live session per patient in the state the route needs,
    started before the test takes its snapshot of the database."""
    LIVE.clear()
    DONE.clear()
    callspec = getattr(request.node, "callspec", None)
    key = callspec.params.get("key") if callspec else None
    route = ROUTES.get(key) if key else None
    if route is None or route.session is None:
        yield
        return
    app = request.getfixturevalue("app")
    world: World = request.getfixturevalue("world")
    if route.session == "experiment":
        from server.experiments.models import Experiment

        with app.state.sessions() as db:
            for pid in (world.patient_a, world.patient_b):
                row = Experiment(patient_id=pid, profile_version=1, patients=0, seed=0,
                                 status="done", progress=1.0, error="", result="{}",
                                 figure=b"\x89PNG\r\n\x1a\n")
                db.add(row)
                db.flush()
                DONE[pid] = row.id
            db.commit()
        yield
        DONE.clear()
        return
    from server.sessions.schemas import SessionStart

    mgr = app.state.session_manager
    with app.state.sessions() as db:
        from server.sessions.models import DeviceSession
        from server.users.models import User

        admin = db.get(User, world.admin.id)
        for pid in (world.patient_a, world.patient_b):
            row = mgr.start(db, admin, SessionStart.model_validate(_start(world, pid)[1][
                "json"]), "")
            LIVE[pid] = row.id
            if route.session == "standby":
                mgr.get(row.id).estop(admin.id)
        if route.session == "recorded":  # a finished session with a few seconds recorded
            time.sleep(1.2)
            for pid in (world.patient_a, world.patient_b):
                mgr.stop(db, db.get(DeviceSession, LIVE[pid]), admin, "")
    # The recorders write their start / e-stop events from threads of their own: all of it
    # must be in before the test's snapshot, or the snapshot changes under the test.
    assert mgr.settle()
    yield
    LIVE.clear()


def ids(key: tuple[str, str]) -> str:
    return f"{key[0]} {key[1].removeprefix(API)}"


def call(client, key: tuple[str, str], world: World, headers: dict[str, str],
         patient: int | None = None) -> Any:
    url, kwargs = ROUTES[key].build(world, patient or world.patient_a)
    return client.request(key[0], url, headers=headers, **kwargs)


def test_every_route_is_in_the_matrix(app) -> None:
    served = app_routes(app)
    assert served - PUBLIC - set(ROUTES) == set(), "routes without a permission row"
    assert set(ROUTES) - served == set(), "rows for routes the app does not serve"
    assert set(ROUTES) & PUBLIC == set()


def test_public_routes_need_no_token(client) -> None:
    for method, path in sorted(PUBLIC - {("POST", f"{API}/auth/login")}):
        assert client.request(method, path).status_code == 200, path


def _bad_tokens(world: World) -> dict[str, dict[str, str]]:
    uid = world.admin.id
    other_key = create_token(uid, "another-key-" + "z" * 40, 60)
    expired = create_token(uid, SECRET, -1)
    refresh = create_token(uid, SECRET, 60, kind="refresh")
    no_sub = jwt.encode({"exp": 2**31, "typ": "access"}, SECRET, algorithm="HS256")
    bad_sub = jwt.encode({"sub": "admin", "exp": 2**31, "typ": "access"}, SECRET,
                         algorithm="HS256")
    ghost = create_token(GHOST, SECRET, 60)
    header, payload, _ = world.admin.token.split(".")
    none_alg = jwt.encode({"sub": str(uid), "exp": 2**31, "typ": "access"}, None,
                          algorithm="none")
    return {
        "garbage": {"Authorization": "Bearer not-a-token"},
        "empty bearer": {"Authorization": "Bearer "},
        "basic scheme": {"Authorization": "Basic YWRtaW46YWRtaW4="},
        "token without scheme": {"Authorization": world.admin.token},
        "signed with another key": {"Authorization": f"Bearer {other_key}"},
        "expired": {"Authorization": f"Bearer {expired}"},
        "refresh kind": {"Authorization": f"Bearer {refresh}"},
        "no subject": {"Authorization": f"Bearer {no_sub}"},
        "subject not an id": {"Authorization": f"Bearer {bad_sub}"},
        "unknown user": {"Authorization": f"Bearer {ghost}"},
        "tampered signature": {"Authorization": f"Bearer {header}.{payload}.AAAA"},
        "alg none": {"Authorization": f"Bearer {none_alg}"},
    }


@pytest.mark.parametrize("key", GUARDED, ids=ids)
def test_no_or_bad_token_is_401(client, world, engine, key) -> None:
    before = snapshot(engine)
    r = call(client, key, world, {})
    assert r.status_code == 401, r.text
    assert r.headers["WWW-Authenticate"] == "Bearer"
    for name, headers in _bad_tokens(world).items():
        r = call(client, key, world, headers)
        assert r.status_code == 401, (name, r.text)
    assert snapshot(engine) == before


def test_deactivated_users_token_is_401_everywhere(client, world, engine) -> None:
    with engine.begin() as conn:
        conn.execute(text("UPDATE users SET is_active = :f WHERE id = :i"),
                     {"f": False, "i": world.admin.id})
    for key in GUARDED:
        assert call(client, key, world, world.admin.headers).status_code == 401, key


@pytest.mark.parametrize("key", [k for k in GUARDED if DENIED[ROUTES[k].access]], ids=ids)
def test_wrong_role_is_403(client, world, engine, key) -> None:
    before = snapshot(engine)
    for who in DENIED[ROUTES[key].access]:
        r = call(client, key, world, world.accounts[who].headers)
        assert r.status_code == 403, (who, r.text)
        assert world.accounts[who].role in r.json()["detail"]
    assert snapshot(engine) == before


@pytest.mark.parametrize("key", [k for k in GUARDED if ROUTES[k].scoped], ids=ids)
def test_patient_of_another_care_team_is_404(client, world, engine, key) -> None:
    """Team B cannot tell team A's patient from one that does not exist."""
    route = ROUTES[key]
    outsiders = ["clin_b"] + (["view_b"] if route.access == "any" else [])
    before = snapshot(engine)
    for who in outsiders:
        h = world.accounts[who].headers
        r = call(client, key, world, h, patient=world.patient_a)
        if key == ("POST", P):  # the team in the body is not theirs
            assert is_missing_reference(r, "team_id"), (who, r.text)
            real = str(world.team_a)
        elif key in (("POST", S), ("POST", E)):  # the patient in the body is not theirs
            assert is_missing_reference(r, "patient_id"), (who, r.text)
            real = str(world.patient_a)
        else:
            assert r.status_code == 404, (who, r.text)
            real = str((route.named or (lambda w, p: p))(world, world.patient_a))
        assert world.code_a not in r.text and "patient of team A" not in r.text
        # exactly what an id nobody has gets
        ghost = call(client, key, world, h, patient=GHOST)
        assert ghost.status_code == r.status_code
        assert ghost.text.replace(str(GHOST), real) == r.text
    assert snapshot(engine) == before
    # ... and their own patient works for them
    r = call(client, key, world, world.clin_b.headers, patient=world.patient_b)
    assert r.status_code == route.ok, r.text


@pytest.mark.parametrize("key", GUARDED, ids=ids)
def test_allowed_role_succeeds(client, world, key) -> None:
    route = ROUTES[key]
    r = call(client, key, world, world.accounts[ALLOWED[route.access]].headers)
    assert r.status_code == route.ok, r.text
    if route.scoped:  # the admin sees every patient
        r = call(client, key, world, world.admin.headers, patient=world.patient_b)
        assert r.status_code == route.ok, r.text


def test_lists_only_show_ones_own_patients(client, world) -> None:
    for who, expect in (("clin_a", [world.patient_a]), ("view_b", [world.patient_b]),
                        ("admin", [world.patient_a, world.patient_b])):
        r = client.get(P, headers=world.accounts[who].headers)
        assert [p["id"] for p in r.json()] == expect, who
    lonely = client.get(P, headers=world.view_b.headers).text
    assert world.code_a not in lonely


def test_audit_is_not_readable_by_clinicians_even_filtered(client, world) -> None:
    r = client.get(f"{API}/audit", params={"patient_id": world.patient_a},
                   headers=world.clin_a.headers)
    assert r.status_code == 403
    assert "entries" not in r.text and json.loads(r.text).keys() == {"detail"}
