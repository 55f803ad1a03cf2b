"""Every route on its happy path, with the shapes of its responses; the conflicts (409) and
missing things (404) next to them."""

from __future__ import annotations

from datetime import datetime

from srvkit import (
    API,
    PASSWORD,
    app_routes,
    default_spec,
    is_missing_reference,
    is_utc_json,
    login,
)

USER_KEYS = {"id", "email", "full_name", "role", "is_active", "created_at", "team_ids"}
TEAM_KEYS = {"id", "name", "created_at", "member_ids"}
PATIENT_KEYS = {"id", "code", "team_id", "notes", "active_version", "created_at"}


def test_health_and_readiness(client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready"}


def test_login_returns_a_bearer_token_and_me_describes_the_user(client, world) -> None:
    r = login(client, "  Clin.A@Clinic.Example ")  # trimmed and case-insensitive
    assert r.status_code == 200, r.text
    body = r.json()
    assert set(body) == {"access_token", "token_type"} and body["token_type"] == "bearer"
    me = client.get(f"{API}/auth/me", headers={"Authorization": f"Bearer {body['access_token']}"})
    assert me.status_code == 200
    out = me.json()
    assert set(out) == USER_KEYS
    assert out["id"] == world.clin_a.id and out["email"] == "clin.a@clinic.example"
    assert out["role"] == "clinician" and out["is_active"] is True
    assert out["team_ids"] == [world.team_a]
    assert is_utc_json(out["created_at"])


def test_wrong_password_and_unknown_email_look_the_same(client, world) -> None:
    a = login(client, world.clin_a.email, "not the password")
    b = login(client, "nobody@clinic.example", "not the password")
    assert a.status_code == b.status_code == 401
    assert a.json() == b.json() == {"detail": "wrong email or password"}
    assert a.headers["WWW-Authenticate"] == b.headers["WWW-Authenticate"] == "Bearer"


def test_users_create_list_read_update(client, world, engine) -> None:
    h = world.admin.headers
    r = client.post(f"{API}/users", headers=h, json={
        "email": "New.Person@Clinic.Example", "full_name": "New Person", "role": "viewer",
        "password": "a long enough password"})
    assert r.status_code == 201, r.text
    new = r.json()
    assert set(new) == USER_KEYS
    assert new["email"] == "new.person@clinic.example" and new["role"] == "viewer"
    assert new["is_active"] is True and new["team_ids"] == []
    assert "password" not in r.text and "argon2" not in r.text

    listed = client.get(f"{API}/users", headers=h).json()
    assert [u["id"] for u in listed] == sorted(u["id"] for u in listed)
    assert {u["email"] for u in listed} >= {world.admin.email, new["email"]}
    assert all(set(u) == USER_KEYS for u in listed)
    assert client.get(f"{API}/users/{new['id']}", headers=h).json() == new

    r = client.patch(f"{API}/users/{new['id']}", headers=h, json={
        "full_name": "Renamed", "role": "clinician", "password": "another long password"})
    assert r.status_code == 200, r.text
    assert r.json() == {**new, "full_name": "Renamed", "role": "clinician"}
    assert login(client, new["email"], "another long password").status_code == 200

    r = client.patch(f"{API}/users/{new['id']}", headers=h, json={"is_active": False})
    assert r.status_code == 200 and r.json()["is_active"] is False
    assert client.patch(f"{API}/users/{new['id']}", headers=h, json={}).status_code == 200


def test_user_conflicts_and_missing(client, world) -> None:
    h = world.admin.headers
    r = client.post(f"{API}/users", headers=h, json={
        "email": world.clin_a.email.upper(), "role": "viewer", "password": PASSWORD})
    assert r.status_code == 409 and "exists" in r.json()["detail"]
    assert client.get(f"{API}/users/9999", headers=h).status_code == 404
    assert client.patch(f"{API}/users/9999", headers=h, json={}).status_code == 404
    # an admin cannot lock themselves out
    for change in ({"role": "viewer"}, {"is_active": False}):
        r = client.patch(f"{API}/users/{world.admin.id}", headers=h, json=change)
        assert r.status_code == 409, change
    me = client.get(f"{API}/auth/me", headers=h).json()
    assert me["role"] == "admin" and me["is_active"] is True


def test_a_deactivated_user_is_locked_out(client, world) -> None:
    r = client.patch(f"{API}/users/{world.clin_a.id}", headers=world.admin.headers,
                     json={"is_active": False})
    assert r.status_code == 200
    assert client.get(f"{API}/auth/me", headers=world.clin_a.headers).status_code == 401
    r = login(client, world.clin_a.email)
    assert r.status_code == 401


def test_care_teams_and_members(client, world) -> None:
    h = world.admin.headers
    teams = client.get(f"{API}/care-teams", headers=h).json()
    assert [t["name"] for t in teams] == ["Team A", "Team B"]
    assert all(set(t) == TEAM_KEYS and is_utc_json(t["created_at"]) for t in teams)
    assert teams[0]["member_ids"] == sorted([world.clin_a.id, world.view_a.id])
    # non-admins see only their own teams
    mine = client.get(f"{API}/care-teams", headers=world.view_b.headers).json()
    assert [t["id"] for t in mine] == [world.team_b]

    r = client.post(f"{API}/care-teams", headers=h, json={"name": "Ward 3"})
    assert r.status_code == 201, r.text
    team = r.json()
    assert set(team) == TEAM_KEYS and team["name"] == "Ward 3" and team["member_ids"] == []
    assert client.post(f"{API}/care-teams", headers=h, json={"name": "Ward 3"}).status_code == 409

    url = f"{API}/care-teams/{team['id']}/members"
    r = client.post(url, headers=h, json={"user_id": world.clin_b.id})
    assert r.status_code == 200 and r.json()["member_ids"] == [world.clin_b.id]
    r = client.post(url, headers=h, json={"user_id": world.clin_b.id})  # again: no change
    assert r.status_code == 200 and r.json()["member_ids"] == [world.clin_b.id]
    me = client.get(f"{API}/auth/me", headers=world.clin_b.headers).json()
    assert me["team_ids"] == [world.team_b, team["id"]]

    r = client.delete(f"{url}/{world.clin_b.id}", headers=h)
    assert r.status_code == 200 and r.json()["member_ids"] == []
    assert client.delete(f"{url}/{world.clin_b.id}", headers=h).status_code == 404
    assert is_missing_reference(client.post(url, headers=h, json={"user_id": 9999}), "user_id")
    assert client.post(f"{API}/care-teams/9999/members", headers=h,
                       json={"user_id": world.clin_b.id}).status_code == 404
    assert client.delete(f"{API}/care-teams/9999/members/1", headers=h).status_code == 404


def test_patients_create_list_read_update(client, world) -> None:
    h = world.clin_a.headers
    listed = client.get(f"{API}/patients", headers=h).json()
    assert [p["id"] for p in listed] == [world.patient_a]
    assert all(set(p) == PATIENT_KEYS for p in listed)
    everyone = client.get(f"{API}/patients", headers=world.admin.headers).json()
    assert [p["id"] for p in everyone] == [world.patient_a, world.patient_b]

    r = client.post(f"{API}/patients", headers=h, json={
        "code": "P-0042", "team_id": world.team_a, "notes": "left arm"})
    assert r.status_code == 201, r.text
    p = r.json()
    assert set(p) == PATIENT_KEYS
    assert p["code"] == "P-0042" and p["team_id"] == world.team_a and p["notes"] == "left arm"
    assert p["active_version"] is None and is_utc_json(p["created_at"])
    assert client.get(f"{API}/patients/{p['id']}", headers=world.view_a.headers).json() == p
    assert client.get(f"{API}/patients/{p['id']}/profiles", headers=h).json() == []

    r = client.patch(f"{API}/patients/{p['id']}", headers=h, json={"notes": "right arm"})
    assert r.status_code == 200 and r.json() == {**p, "notes": "right arm"}
    r = client.patch(f"{API}/patients/{p['id']}", headers=h, json={"code": "P-0043"})
    assert r.status_code == 200 and r.json()["code"] == "P-0043"

    # codes are unique, across teams too
    r = client.patch(f"{API}/patients/{p['id']}", headers=h, json={"code": world.code_b})
    assert r.status_code == 409
    r = client.post(f"{API}/patients", headers=h, json={"code": "P-0043",
                                                       "team_id": world.team_a})
    assert r.status_code == 409
    assert client.get(f"{API}/patients/9999", headers=h).status_code == 404
    r = client.post(f"{API}/patients", headers=world.admin.headers,
                    json={"code": "P-9", "team_id": 9999})
    assert is_missing_reference(r, "team_id")


def test_profile_routes_happy_path(client, world) -> None:
    h, pid = world.clin_a.headers, world.patient_a
    base = f"{API}/patients/{pid}/profiles"
    versions = client.get(base, headers=world.view_a.headers).json()
    assert len(versions) == 1
    assert set(versions[0]) == {"version", "base_version", "author_id", "reason", "created_at",
                                "active"}
    spec = default_spec()
    spec["device"]["gain_bicep"] = 3.5
    r = client.post(base, headers=h, json={"base_version": 1, "reason": "arm lags at start",
                                           "spec": spec})
    assert r.status_code == 201, r.text
    v2 = r.json()
    assert set(v2) == {"version", "base_version", "author_id", "reason", "created_at", "active",
                       "spec", "warnings"}
    assert v2["version"] == 2 and v2["base_version"] == 1 and v2["author_id"] == world.clin_a.id
    assert v2["active"] is False and v2["spec"] == spec and is_utc_json(v2["created_at"])
    assert isinstance(v2["warnings"], list)
    read = client.get(f"{base}/2", headers=world.view_a.headers).json()
    assert read == {**v2, "warnings": []}

    d = client.get(f"{base}/1/diff/2", headers=h).json()
    assert d == {"from_version": 1, "to_version": 2, "changes": [
        {"path": "device.gain_bicep", "old": default_spec()["device"]["gain_bicep"],
         "new": 3.5}]}

    r = client.put(f"{base}/active", headers=h, json={"version": 2, "reason": "try it today"})
    assert r.status_code == 200 and r.json()["active_version"] == 2 and r.json()["id"] == pid
    flags = {v["version"]: v["active"] for v in client.get(base, headers=h).json()}
    assert flags == {1: False, 2: True}

    r = client.get(f"{base}/2/controllers/f_Eo.fll", headers=world.view_a.headers)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert r.headers["content-disposition"] == 'attachment; filename="PA-001_v2_f_Eo.fll"'
    r = client.post(f"{base}/import", headers=h, json={
        "base_version": 2, "reason": "from fuzzylite", "controller": "f_Eo", "format": "fll",
        "content": r.text})
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 3 and r.json()["base_version"] == 2


def test_audit_route_lists_entries_newest_first(client, world) -> None:
    client.patch(f"{API}/patients/{world.patient_a}", headers=world.clin_a.headers,
                 json={"notes": "one"})
    client.patch(f"{API}/patients/{world.patient_a}", headers=world.clin_a.headers,
                 json={"notes": "two"})
    r = client.get(f"{API}/audit", headers=world.admin.headers)
    assert r.status_code == 200
    entries = r.json()
    assert [e["new"] for e in entries] == [{"notes": "two"}, {"notes": "one"}]
    assert set(entries[0]) == {"id", "at", "actor_id", "actor_email", "action", "patient_id",
                               "target", "old", "new", "reason", "address"}
    assert entries[0]["id"] > entries[1]["id"]
    assert datetime.fromisoformat(entries[0]["at"]) >= datetime.fromisoformat(entries[1]["at"])


def test_openapi_documents_every_api_route(client, app) -> None:
    doc = client.get("/openapi.json").json()
    documented = {(m.upper(), p) for p, ops in doc["paths"].items() for m in ops}
    api = {r for r in app_routes(app) if r[1].startswith(API) or r[1] in ("/healthz", "/readyz")}
    assert api == documented


def test_padded_names_are_never_stored_padded(client, world, engine) -> None:
    """Emails, team names and patient codes with surrounding blanks are trimmed or refused
    (422 naming the field); a padded copy must never reach the database."""
    h = world.admin.headers
    cases = [
        (f"{API}/users", {"email": " pad@clinic.example ", "role": "viewer",
                          "password": PASSWORD}, "email", "pad@clinic.example"),
        (f"{API}/care-teams", {"name": " Padded "}, "name", "Padded"),
        (f"{API}/patients", {"code": " PAD-1 ", "team_id": world.team_a}, "code", "PAD-1"),
    ]
    for url, body, field, trimmed in cases:
        r = client.post(url, headers=h, json=body)
        if r.status_code == 201:
            assert r.json()[field] == trimmed
        else:
            assert r.status_code == 422, r.text
            assert ["body", field] in [e["loc"] for e in r.json()["detail"]]
