"""Profile versions: numbering from base versions, 409 on a stale base, the first version
active, diffs, activation, controller export and re-import, immutability."""

from __future__ import annotations

import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError
from srvkit import API, app_routes, audit_rows, default_spec, is_missing_reference, snapshot

import core_fuzzy as cf
from core_fuzzy import formats
from sim_device.settings import TuningProfile

P = f"{API}/patients"


def new_patient(client, world, code: str = "P-NEW") -> int:
    r = client.post(P, headers=world.clin_a.headers, json={"code": code,
                                                          "team_id": world.team_a})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def save(client, world, pid: int, base: int | None, spec: dict | None = None,
         reason: str = "tuning after session") -> object:
    return client.post(f"{P}/{pid}/profiles", headers=world.clin_a.headers, json={
        "base_version": base, "reason": reason, "spec": spec or default_spec()})


def test_versions_count_up_from_their_base_and_the_first_is_active(client, world,
                                                                   engine) -> None:
    pid = new_patient(client, world)
    assert client.get(f"{P}/{pid}/profiles", headers=world.clin_a.headers).json() == []
    r = save(client, world, pid, 1)  # there is no version 1 yet
    assert r.status_code == 409
    r = save(client, world, pid, None, reason="first fitting")
    assert r.status_code == 201, r.text
    first = r.json()
    assert (first["version"], first["base_version"], first["active"]) == (1, None, True)
    patient = client.get(f"{P}/{pid}", headers=world.clin_a.headers).json()
    assert patient["active_version"] == 1
    for n in (2, 3):
        spec = default_spec()
        spec["device"]["gain_tricep"] = float(n)
        r = save(client, world, pid, n - 1, spec)
        assert r.status_code == 201, r.text
        assert (r.json()["version"], r.json()["base_version"], r.json()["active"]) == (
            n, n - 1, False)
    listed = client.get(f"{P}/{pid}/profiles", headers=world.clin_a.headers).json()
    assert [(v["version"], v["base_version"], v["active"]) for v in listed] == [
        (1, None, True), (2, 1, False), (3, 2, False)]
    assert [v["reason"] for v in listed] == ["first fitting", "tuning after session",
                                              "tuning after session"]
    assert client.get(f"{P}/{pid}", headers=world.clin_a.headers).json()["active_version"] == 1
    activations = audit_rows(engine, "profile.activate")
    assert [(a["patient_id"], a["old"], a["new"], a["reason"]) for a in activations] == [
        (pid, {"active_version": None}, {"active_version": 1}, "first version of the patient")]


@pytest.mark.parametrize("base", [None, 1, 3, 99])
def test_a_stale_or_future_base_version_is_409_and_saves_nothing(client, world, engine,
                                                                 base) -> None:
    assert save(client, world, world.patient_a, 1).status_code == 201  # latest is now 2
    before = snapshot(engine)
    r = save(client, world, world.patient_a, base)
    assert r.status_code == 409, r.text
    assert "latest version" in r.json()["detail"] and "2" in r.json()["detail"]
    assert snapshot(engine) == before


def test_read_returns_exactly_what_was_saved(client, world) -> None:
    spec = default_spec()
    spec["device"].update(mode="bicep", movement_type="exponential", k_p=2.25)
    spec["tuner"].update(enabled=False, max_change=1.5, gain_floor=1.0, gain_ceiling=15.0)
    spec["controllers"]["f_Ed"]["rules"][0]["weight"] = 0.75
    r = save(client, world, world.patient_a, 1, spec)
    assert r.status_code == 201, r.text
    got = client.get(f"{P}/{world.patient_a}/profiles/2", headers=world.view_a.headers).json()
    assert got["spec"] == spec and got["version"] == 2 and got["author_id"] == world.clin_a.id
    assert client.get(f"{P}/{world.patient_a}/profiles/3",
                      headers=world.view_a.headers).status_code == 404


def test_warnings_come_back_with_the_saved_version(client, world) -> None:
    spec = default_spec()
    rules = spec["controllers"]["f_Ed"]["rules"]
    rules.append(dict(rules[0]))  # a duplicate rule: a warning, not an error
    r = save(client, world, world.patient_a, 1, spec)
    assert r.status_code == 201, r.text
    dup = [w for w in r.json()["warnings"] if w["check"] == "duplicate"]
    assert dup == [{"controller": "f_Ed", "severity": "warning", "check": "duplicate",
                    "message": dup[0]["message"], "rule": 7, "variable": None, "term": None}]


def test_diff_lists_every_changed_path_both_ways(client, world) -> None:
    spec = default_spec()
    spec["device"]["gain_bicep"] = 4.5
    spec["tuner"]["period_s"] = 0.2
    spec["controllers"]["f_Eo"]["rules"][2]["then"] = "small_decrease"
    spec["controllers"]["f_Ed"]["inputs"][0]["terms"][1]["mf"]["sigma"] = 0.25
    assert save(client, world, world.patient_a, 1, spec).status_code == 201
    base = f"{P}/{world.patient_a}/profiles"
    d = client.get(f"{base}/1/diff/2", headers=world.view_a.headers).json()
    old = default_spec()
    assert d["from_version"] == 1 and d["to_version"] == 2
    assert {c["path"]: (c["old"], c["new"]) for c in d["changes"]} == {
        "controllers.f_Ed.inputs[0].terms[1].mf.sigma": (
            old["controllers"]["f_Ed"]["inputs"][0]["terms"][1]["mf"]["sigma"], 0.25),
        "controllers.f_Eo.rules[2].then": (old["controllers"]["f_Eo"]["rules"][2]["then"],
                                           "small_decrease"),
        "device.gain_bicep": (old["device"]["gain_bicep"], 4.5),
        "tuner.period_s": (old["tuner"]["period_s"], 0.2),
    }
    back = client.get(f"{base}/2/diff/1", headers=world.view_a.headers).json()
    assert [(c["path"], c["old"], c["new"]) for c in back["changes"]] == [
        (c["path"], c["new"], c["old"]) for c in d["changes"]]
    same = client.get(f"{base}/2/diff/2", headers=world.view_a.headers).json()
    assert same["changes"] == []
    assert client.get(f"{base}/1/diff/9", headers=world.view_a.headers).status_code == 404


def test_activation_switches_the_active_version(client, world, engine) -> None:
    assert save(client, world, world.patient_a, 1).status_code == 201
    base = f"{P}/{world.patient_a}/profiles"
    r = client.put(f"{base}/active", headers=world.clin_a.headers,
                   json={"version": 2, "reason": "better at rest"})
    assert r.status_code == 200 and r.json()["active_version"] == 2
    assert [v["active"] for v in client.get(base, headers=world.clin_a.headers).json()] == [
        False, True]
    assert client.get(f"{base}/2", headers=world.clin_a.headers).json()["active"] is True
    entry = audit_rows(engine, "profile.activate")[-1]
    assert (entry["actor_id"], entry["old"], entry["new"], entry["reason"]) == (
        world.clin_a.id, {"active_version": 1}, {"active_version": 2}, "better at rest")

    before = snapshot(engine)
    r = client.put(f"{base}/active", headers=world.clin_a.headers,
                   json={"version": 7, "reason": "does not exist"})
    assert is_missing_reference(r, "version")
    assert snapshot(engine) == before


def _structure(spec: cf.ControllerSpec) -> dict:
    """What a controller computes, without the prose the formats may not carry."""
    d = spec.model_dump(mode="json", by_alias=True)
    for v in d["inputs"]:
        v.pop("description")
    d["output"].pop("description")
    for k in ("description", "no_fire", "name"):
        d.pop(k)
    return d


@pytest.mark.parametrize("fmt", ["fis", "fcl", "fll"])
@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_export_and_reimport_gives_the_same_controller(client, world, engine, name,
                                                       fmt) -> None:
    base = f"{P}/{world.patient_a}/profiles"
    r = client.get(f"{base}/1/controllers/{name}.{fmt}", headers=world.view_a.headers)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    assert r.headers["content-disposition"] == (
        f'attachment; filename="{world.code_a}_v1_{name}.{fmt}"')
    original = getattr(TuningProfile().controllers, name)
    parsed = formats.loads(r.text, fmt)
    assert _structure(parsed) == _structure(original)

    r = client.post(f"{base}/import", headers=world.clin_a.headers, json={
        "base_version": 1, "reason": f"round trip through .{fmt}", "controller": name,
        "format": fmt, "content": r.text})
    assert r.status_code == 201, r.text
    v2 = r.json()
    assert (v2["version"], v2["base_version"], v2["active"]) == (2, 1, False)
    assert _structure(cf.ControllerSpec.model_validate(v2["spec"]["controllers"][name])) == (
        _structure(original))
    other = "f_Eo" if name == "f_Ed" else "f_Ed"
    assert v2["spec"]["controllers"][other] == default_spec()["controllers"][other]
    assert v2["spec"]["device"] == default_spec()["device"]
    # the same answers at a few points
    a, b = cf.compile_spec(original), cf.compile_spec(
        cf.ControllerSpec.model_validate(v2["spec"]["controllers"][name]))
    lo, hi = original.inputs[1].range
    for x in (0.0, 0.3, 0.77, 1.0):
        for y in (lo, (lo + hi) / 2, hi * 0.9):
            assert b.evaluate(x, y) == pytest.approx(a.evaluate(x, y), abs=1e-12)
    entry = audit_rows(engine, "profile.import")[-1]
    assert entry["new"]["version"] == 2 and entry["old"] == {"version": 1}
    assert entry["reason"] == f"round trip through .{fmt}"


def test_import_on_a_patient_without_versions(client, world) -> None:
    pid = new_patient(client, world)
    text_ = formats.dumps(TuningProfile().controllers.f_Eo, "fcl")
    r = client.post(f"{P}/{pid}/profiles/import", headers=world.clin_a.headers, json={
        "base_version": None, "reason": "first fitting from FCL", "controller": "f_Eo",
        "format": "fcl", "content": text_})
    assert r.status_code == 201, r.text
    assert (r.json()["version"], r.json()["active"]) == (1, True)
    r = client.post(f"{P}/{pid}/profiles/import", headers=world.clin_a.headers, json={
        "base_version": None, "reason": "again from FCL", "controller": "f_Eo",
        "format": "fcl", "content": text_})
    assert r.status_code == 409


def test_export_of_missing_things(client, world) -> None:
    base = f"{P}/{world.patient_a}/profiles"
    h = world.view_a.headers
    assert client.get(f"{base}/5/controllers/f_Ed.fis", headers=h).status_code == 404
    for bad in ("f_Ed.mat", "f_Ex.fis", "f_Ed", "..%2Fsecret"):
        assert client.get(f"{base}/1/controllers/{bad}", headers=h).status_code in (404, 422)


def test_there_is_no_route_that_changes_or_deletes_a_version(client, world, app) -> None:
    profile_routes = {(m, p) for m, p in app_routes(app)
                      if p.startswith(f"{P}/{{patient_id}}/profiles")}
    writes = {(m, p) for m, p in profile_routes if m != "GET"}
    assert writes == {("POST", f"{P}/{{patient_id}}/profiles"),
                      ("POST", f"{P}/{{patient_id}}/profiles/import"),
                      ("PUT", f"{P}/{{patient_id}}/profiles/active")}
    for method in ("PUT", "PATCH", "DELETE"):
        r = client.request(method, f"{P}/{world.patient_a}/profiles/1",
                           headers=world.admin.headers, json={"reason": "overwrite"})
        assert r.status_code == 405, method


@pytest.mark.parametrize("statement", [
    "UPDATE profile_versions SET reason = 'rewritten'",
    "UPDATE profile_versions SET spec = '{}' WHERE version = 1",
    "DELETE FROM profile_versions",
    "UPDATE audit_log SET actor_email = 'someone else'",
    "DELETE FROM audit_log",
])
def test_the_database_refuses_to_change_versions_and_audit_entries(client, world, engine,
                                                                   statement) -> None:
    client.patch(f"{P}/{world.patient_a}", headers=world.clin_a.headers,
                 json={"notes": "so that the audit log has an entry"})
    before = snapshot(engine)
    assert before["audit_log"] and before["profile_versions"]
    with pytest.raises(DBAPIError, match=r"insert-only|never modified or deleted"), \
            engine.begin() as conn:
        conn.execute(text(statement))
    assert snapshot(engine) == before


def test_deleting_a_patient_with_versions_is_refused_by_the_database(world, engine) -> None:
    before = snapshot(engine)
    with pytest.raises(DBAPIError), engine.begin() as conn:
        conn.execute(text("DELETE FROM patients WHERE id = :p"), {"p": world.patient_a})
    assert snapshot(engine) == before
