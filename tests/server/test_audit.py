"""The audit log: every login (success and failure), account change, patient change, profile
change and activation, with who, when (UTC), what, old -> new and why; and its filters."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import pytest
from srvkit import API, PASSWORD, audit_rows, default_spec, is_utc_json, login, names_field

from core_fuzzy import formats
from sim_device.settings import TuningProfile

P = f"{API}/patients"


def _last(client, world, **params) -> dict:
    r = client.get(f"{API}/audit", headers=world.admin.headers, params={"limit": 1, **params})
    assert r.status_code == 200, r.text
    (entry,) = r.json()
    return entry


def _recent(at: str, before: datetime) -> bool:
    t = datetime.fromisoformat(at)
    return t.tzinfo is not None and t.utcoffset() == timedelta(0) and (
        before - timedelta(seconds=1) <= t <= datetime.now(UTC) + timedelta(seconds=1))


def test_logins_are_recorded_with_utc_times(client, world, engine) -> None:
    before = datetime.now(UTC)
    assert login(client, world.clin_a.email).status_code == 200
    assert login(client, world.clin_a.email, "wrong password!").status_code == 401
    assert login(client, "Nobody@Clinic.Example", "wrong password!").status_code == 401
    rows = audit_rows(engine)
    assert [(e["action"], e["actor_id"], e["actor_email"], e["reason"]) for e in rows] == [
        ("auth.login", world.clin_a.id, world.clin_a.email, ""),
        ("auth.login_failed", world.clin_a.id, world.clin_a.email, "wrong credentials"),
        ("auth.login_failed", None, "nobody@clinic.example", "wrong credentials"),
    ]
    assert all(e["address"] == "testclient" for e in rows)
    for e in rows:  # timezone-aware in UTC, read back from either database
        assert e["at"].tzinfo is not None and e["at"].utcoffset() == timedelta(0)
        assert before - timedelta(seconds=1) <= e["at"] <= datetime.now(UTC)
    out = client.get(f"{API}/audit", headers=world.admin.headers).json()
    assert [e["action"] for e in out] == ["auth.login_failed", "auth.login_failed",
                                          "auth.login"]
    assert all(is_utc_json(e["at"]) and _recent(e["at"], before) for e in out)
    assert PASSWORD not in str(out) and "wrong password" not in str(out)


def test_a_login_of_a_deactivated_account_is_a_recorded_failure(client, world, engine) -> None:
    r = client.patch(f"{API}/users/{world.view_a.id}", headers=world.admin.headers,
                     json={"is_active": False})
    assert r.status_code == 200
    assert login(client, world.view_a.email).status_code == 401
    e = audit_rows(engine)[-1]
    assert (e["action"], e["actor_id"], e["reason"]) == (
        "auth.login_failed", world.view_a.id, "inactive account")


def test_account_changes_record_old_and_new_without_secrets(client, world, engine) -> None:
    h = world.admin.headers
    r = client.post(f"{API}/users", headers=h, json={
        "email": "sam@clinic.example", "full_name": "Sam", "role": "viewer",
        "password": "first password here"})
    uid = r.json()["id"]
    e = _last(client, world)
    assert (e["action"], e["actor_id"], e["actor_email"], e["target"]) == (
        "user.create", world.admin.id, world.admin.email, f"user:{uid}")
    assert e["old"] is None
    assert e["new"] == {"email": "sam@clinic.example", "role": "viewer", "full_name": "Sam"}

    client.patch(f"{API}/users/{uid}", headers=h, json={
        "role": "clinician", "is_active": False, "full_name": "Sam Lee",
        "password": "second password here"})
    e = _last(client, world)
    assert e["action"] == "user.update" and e["target"] == f"user:{uid}"
    assert e["old"]["role"] == "viewer" and e["new"]["role"] == "clinician"
    assert e["old"]["is_active"] is True and e["new"]["is_active"] is False
    assert e["old"]["full_name"] == "Sam" and e["new"]["full_name"] == "Sam Lee"
    assert "password" in e["new"]  # that it changed, not what it is
    text = str(client.get(f"{API}/audit", headers=h, params={"limit": 1000}).json())
    assert "first password here" not in text and "second password here" not in text
    assert "argon2" not in text
    # a no-op update writes nothing
    n = len(audit_rows(engine))
    assert client.patch(f"{API}/users/{uid}", headers=h, json={"role": "clinician"}).status_code \
        == 200
    assert len(audit_rows(engine)) == n


def test_team_changes_are_recorded(client, world, engine) -> None:
    h = world.admin.headers
    tid = client.post(f"{API}/care-teams", headers=h, json={"name": "Ward 7"}).json()["id"]
    client.post(f"{API}/care-teams/{tid}/members", headers=h, json={"user_id": world.clin_b.id})
    client.delete(f"{API}/care-teams/{tid}/members/{world.clin_b.id}", headers=h)
    rows = audit_rows(engine)
    assert [(e["action"], e["target"], e["old"], e["new"]) for e in rows] == [
        ("team.create", f"team:{tid}", None, {"name": "Ward 7"}),
        ("team.member_add", f"team:{tid}", None, {"user_id": world.clin_b.id}),
        ("team.member_remove", f"team:{tid}", {"user_id": world.clin_b.id}, None),
    ]
    assert all(e["actor_id"] == world.admin.id for e in rows)


def test_patient_changes_record_old_and_new(client, world, engine) -> None:
    h = world.clin_a.headers
    pid = client.post(P, headers=h, json={"code": "P-77", "team_id": world.team_a,
                                          "notes": "left"}).json()["id"]
    client.patch(f"{P}/{pid}", headers=h, json={"code": "P-78", "notes": "right"})
    client.patch(f"{P}/{pid}", headers=h, json={"notes": "right"})  # no change: no entry
    rows = audit_rows(engine)
    assert [(e["action"], e["patient_id"], e["actor_id"], e["old"], e["new"]) for e in rows] == [
        ("patient.create", pid, world.clin_a.id, None,
         {"code": "P-77", "team_id": world.team_a, "notes": "left"}),
        ("patient.update", pid, world.clin_a.id, {"code": "P-77", "notes": "left"},
         {"code": "P-78", "notes": "right"}),
    ]


def test_profile_changes_record_versions_changes_and_reasons(client, world, engine) -> None:
    h, pid = world.clin_a.headers, world.patient_a
    spec = default_spec()
    spec["device"]["gain_tricep"] = 7.5
    client.post(f"{P}/{pid}/profiles", headers=h, json={
        "base_version": 1, "reason": "opposing gain too high", "spec": spec})
    client.put(f"{P}/{pid}/profiles/active", headers=h,
               json={"version": 2, "reason": "use the lower gain"})
    fis = formats.dumps(TuningProfile().controllers.f_Ed, "fis")
    client.post(f"{P}/{pid}/profiles/import", headers=h, json={
        "base_version": 2, "reason": "tuned in MATLAB", "controller": "f_Ed", "format": "fis",
        "content": fis})
    rows = [e for e in audit_rows(engine) if e["action"].startswith("profile.")]
    assert [(e["action"], e["reason"]) for e in rows] == [
        ("profile.create", "opposing gain too high"),
        ("profile.activate", "use the lower gain"),
        ("profile.import", "tuned in MATLAB")]
    create, activate, imported = rows
    assert all(e["actor_id"] == world.clin_a.id and e["patient_id"] == pid for e in rows)
    assert create["old"] == {"version": 1} and create["new"]["version"] == 2
    assert create["new"]["changes"] == [{"path": "device.gain_tricep",
                                         "old": default_spec()["device"]["gain_tricep"],
                                         "new": 7.5}]
    assert activate["old"] == {"active_version": 1} and activate["new"] == {
        "active_version": 2}
    assert imported["old"] == {"version": 2} and imported["new"]["version"] == 3
    assert imported["new"]["changes"]  # the .fis carries no descriptions: they show


def test_filters_patient_user_action_time_and_paging(client, world) -> None:
    ha, hb = world.clin_a.headers, world.clin_b.headers
    t0 = datetime.now(UTC)
    for n in range(3):
        client.patch(f"{P}/{world.patient_a}", headers=ha, json={"notes": f"a{n}"})
    client.patch(f"{P}/{world.patient_b}", headers=hb, json={"notes": "b0"})
    login(client, world.view_a.email, "wrong password!")
    t1 = datetime.now(UTC)

    def get(**params) -> list[dict]:
        r = client.get(f"{API}/audit", headers=world.admin.headers, params=params)
        assert r.status_code == 200, r.text
        return r.json()

    everything = get()
    assert len(everything) == 5
    assert [e["new"]["notes"] for e in get(patient_id=world.patient_a)] == ["a2", "a1", "a0"]
    assert [e["patient_id"] for e in get(user_id=world.clin_b.id)] == [world.patient_b]
    assert [e["actor_id"] for e in get(action="auth.login_failed")] == [world.view_a.id]
    assert get(action="no.such.action") == []
    assert len(get(patient_id=world.patient_a, user_id=world.clin_a.id,
                   action="patient.update")) == 3
    assert get(patient_id=world.patient_a, user_id=world.clin_b.id) == []
    # time, given with an offset: Z, +00:00, or another zone meaning the same instant
    assert len(get(since=t0.isoformat().replace("+00:00", "Z"))) == 5
    assert len(get(until=t1.isoformat())) == 5
    assert get(since=(t1 + timedelta(hours=1)).isoformat()) == []
    assert get(until=(t0 - timedelta(hours=1)).isoformat()) == []
    plus2 = t0.astimezone(timezone(timedelta(hours=2)))  # the same instant in UTC+2
    assert plus2.isoformat().endswith("+02:00")
    assert len(get(since=plus2.isoformat())) == 5
    assert get(since=(t1 + timedelta(seconds=1)).astimezone(timezone(timedelta(hours=-5)))
               .isoformat()) == []
    middle = datetime.fromisoformat(everything[2]["at"])
    assert [e["id"] for e in get(since=middle.isoformat())] == [e["id"] for e in everything[:3]]
    assert [e["id"] for e in get(until=middle.isoformat())] == [e["id"] for e in everything[2:]]
    # paging: newest first, pages neither overlap nor skip
    pages = [get(limit=2, offset=o) for o in (0, 2, 4)]
    assert [len(p) for p in pages] == [2, 2, 1]
    assert [e["id"] for p in pages for e in p] == [e["id"] for e in everything]
    assert get(limit=2, offset=10) == []


@pytest.mark.parametrize(("params", "field"), [
    ({"limit": 0}, "limit"), ({"limit": 1001}, "limit"), ({"limit": "ten"}, "limit"),
    ({"offset": -1}, "offset"), ({"patient_id": 0}, "patient_id"), ({"user_id": "x"}, "user_id"),
    ({"since": "yesterday"}, "since"), ({"until": "2025-13-01T00:00:00Z"}, "until"),
    ({"action": "x" * 65}, "action"),
])
def test_bad_filters_are_422_naming_the_parameter(client, world, params, field) -> None:
    r = client.get(f"{API}/audit", headers=world.admin.headers, params=params)
    assert names_field(r, "query", field), r.text


def test_a_time_without_offset_is_refused_or_read_as_utc(raw_client, world) -> None:
    """'2030-01-01T00:00:00' names no instant; the server must say so (422) or read it as
    UTC -- not fail."""
    client = raw_client
    client.patch(f"{P}/{world.patient_a}", headers=world.clin_a.headers, json={"notes": "x"})
    for name in ("since", "until"):
        naive = "2000-01-01T00:00:00" if name == "since" else "2100-01-01T00:00:00"
        r = client.get(f"{API}/audit", headers=world.admin.headers, params={name: naive})
        assert r.status_code in (200, 422), (name, r.status_code, r.text)
        if r.status_code == 422:
            assert names_field(r, "query", name)
        else:
            assert len(r.json()) == 1
