"""The fast paths behind the 200 requests/s targets answer exactly what the straightforward
code did: the profile read and save answers are the ProfileOut the model serialises to, the
audit diff is the leaf-by-leaf one, a cached token expires on time, SQLite writers queue on
the in-process lock and always release it, the checks' child process finds what the checks
find here, and the read of a version in the authenticating dependency gives way to a second
read when FastAPI reads the path differently."""

from __future__ import annotations

import copy
import json
import random
import sqlite3
import threading
import time
from typing import Any

import jwt
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session
from srvkit import API, add_user, audit_rows, default_spec

from core_fuzzy.checks import check
from server.audit.models import AuditEntry
from server.core import security
from server.core.db import _serialised_connection
from server.patients.models import Patient
from server.profiles import service
from server.profiles.checker import Checker
from server.profiles.models import ProfileVersion
from server.profiles.schemas import ProfileOut
from sim_device.settings import TuningProfile

P = f"{API}/patients"


def _changed_controller(spec: dict[str, Any], sigma: float) -> dict[str, Any]:
    spec = copy.deepcopy(spec)
    spec["controllers"]["f_Ed"]["inputs"][1]["terms"][1]["mf"]["sigma"] = sigma
    return spec


def _model_answer(engine: Any, pid: int, version: int, warnings: Any = None) -> bytes:
    """The answer the route gave before: the ORM row as ProfileOut, serialised."""
    with Session(engine) as db:
        patient = db.get(Patient, pid)
        row = db.scalar(select(ProfileVersion).where(ProfileVersion.patient_id == pid,
                                                     ProfileVersion.version == version))
        out = service.full(row, patient, warnings)
    return ProfileOut.model_validate(out).model_dump_json(by_alias=True).encode()


def test_read_and_save_answer_the_serialised_model(client, world, engine) -> None:
    pid, h = world.patient_a, world.clin_a.headers
    r = client.get(f"{P}/{pid}/profiles/1", headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.content == _model_answer(engine, pid, 1)
    spec = _changed_controller(default_spec(), 3.25)
    r = client.post(f"{P}/{pid}/profiles", headers=h,
                    json={"base_version": 1, "reason": "wider term", "spec": spec})
    assert r.status_code == 201, r.text
    found = service.findings(TuningProfile.model_validate(spec))
    warnings = [f for f in found if f.severity == "warning"]
    assert warnings  # the paper's rule base has warnings: the list is not trivially empty
    assert r.content == _model_answer(engine, pid, 2, warnings)
    assert r.json()["spec"] == spec
    r = client.get(f"{P}/{pid}/profiles/2", headers=world.view_a.headers)
    assert r.content == _model_answer(engine, pid, 2)


def test_a_save_is_audited_leaf_by_leaf(client, world, engine) -> None:
    pid = world.patient_a
    spec = _changed_controller(default_spec(), 3.75)
    spec["device"]["gain_bicep"] = 7.5
    r = client.post(f"{P}/{pid}/profiles", headers=world.clin_a.headers,
                    json={"base_version": 1, "reason": "two changes", "spec": spec})
    assert r.status_code == 201, r.text
    (entry,) = audit_rows(engine, "profile.create")
    old, new = TuningProfile().model_dump(mode="json"), TuningProfile.model_validate(spec)
    assert entry["new"] == {"version": 2, "changes": [
        c.model_dump(mode="json") for c in service.diff(old, new.model_dump(mode="json"))]}
    assert [c["path"] for c in entry["new"]["changes"]] == [
        "controllers.f_Ed.inputs[1].terms[1].mf.sigma", "device.gain_bicep"]
    assert (entry["old"], entry["reason"], entry["actor_id"]) == (
        {"version": 1}, "two changes", world.clin_a.id)
    # Every column as server.audit.service.record writes it (PostgreSQL writes the entry in
    # the version's own INSERT statement, SQLite with record_now).
    assert (entry["actor_email"], entry["patient_id"], entry["target"], entry["address"]) == (
        world.clin_a.email, pid, f"patient:{pid}/profile:2", "testclient")
    with Session(engine) as db:
        text = db.scalar(select(AuditEntry.new).where(AuditEntry.id == entry["id"]))
        created = db.scalar(select(ProfileVersion.created_at).where(
            ProfileVersion.patient_id == pid, ProfileVersion.version == 2))
    assert text == json.dumps(entry["new"], sort_keys=True, default=str)
    assert entry["at"].tzinfo is not None and abs(entry["at"] - created).total_seconds() < 5


def test_a_save_of_a_first_version_activates_it_in_the_same_transaction(client, world,
                                                                        engine) -> None:
    r = client.post(f"{API}/patients", headers=world.admin.headers,
                    json={"code": "FIRST-1", "team_id": world.team_a})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = client.post(f"{P}/{pid}/profiles", headers=world.clin_a.headers,
                    json={"base_version": None, "reason": "first", "spec": default_spec()})
    assert r.status_code == 201 and r.json()["active"] is True, r.text
    with Session(engine) as db:
        patient = db.get(Patient, pid)
        assert patient is not None and patient.active_version == 1
    assert [e["target"] for e in audit_rows(engine) if e["patient_id"] == pid][-2:] == [
        f"patient:{pid}/profile:1", f"patient:{pid}"]


def _reference_diff(old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """The diff as it was: flatten both, compare every path."""
    a, b = service.flatten(old), service.flatten(new)
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _mutate(doc: Any, rng: random.Random) -> Any:
    """``doc`` with a few random edits: leaves changed (also to equal-comparing values and
    other kinds), keys dropped and added, lists grown, shrunk and emptied."""
    if isinstance(doc, dict):
        out = {}
        for k, v in doc.items():
            roll = rng.random()
            if roll < 0.03:
                continue
            out[k] = _mutate(v, rng) if roll < 0.5 else v
        if rng.random() < 0.03:
            out[f"extra{rng.randrange(3)}"] = rng.choice([None, 1, [], {}, {"x": [1, 2]}])
        return out
    if isinstance(doc, list):
        out_list = [_mutate(v, rng) if rng.random() < 0.5 else v for v in doc]
        roll = rng.random()
        if roll < 0.05:
            out_list = out_list[:-1]
        elif roll < 0.1:
            out_list.append(rng.choice([0, "t", {"a": 1}, []]))
        elif roll < 0.12:
            out_list = []
        return out_list
    if rng.random() < 0.2:
        return rng.choice([None, 0, 1, 1.0, True, False, "x", [], {}, [1], {"k": None},
                           doc if not isinstance(doc, float) else doc + 1.0])
    return doc


def test_the_diff_is_the_leaf_by_leaf_one() -> None:
    base = TuningProfile().model_dump(mode="json", by_alias=True)
    rng = random.Random(4)
    for _ in range(400):
        a = _mutate(base, rng)
        b = _mutate(a if rng.random() < 0.7 else base, rng)
        assert service.changes(a, b) == _reference_diff(a, b)
        assert service.changes(b, a) == _reference_diff(b, a)
    assert service.changes(base, copy.deepcopy(base)) == []
    assert service.changes({"a": []}, {"a": None}) == [("a", [], None)]
    assert service.changes({"a": None}, {}) == []  # absent reads as None, as before


def test_a_cached_token_expires_on_time_and_keeps_to_its_key() -> None:
    key = "k" * 40
    exp = int(time.time()) + 2
    token = jwt.encode({"sub": "7", "iat": exp - 2, "exp": exp, "typ": "access"}, key,
                       algorithm=security.ALGORITHM)
    assert security.decode_token(token, key) == 7
    assert security.decode_token(token, key) == 7  # from the cache
    assert security.decode_token(token, "other" * 10) is None
    assert security.decode_token(token, key, kind="refresh") is None
    time.sleep(max(0.0, exp - time.time()) + 0.05)
    assert security.decode_token(token, key) is None  # PyJWT's rule: gone once exp <= now
    assert security.decode_token(token, key) is None


def test_sqlite_writers_take_the_lock_for_the_transaction_and_always_release_it(
        tmp_path) -> None:
    lock = threading.Lock()
    factory = _serialised_connection(lock)
    conn = sqlite3.connect(tmp_path / "x.db", factory=factory, check_same_thread=False)
    conn.execute("CREATE TABLE t (a INTEGER UNIQUE)")
    assert not lock.locked()  # DDL outside a transaction ends its own
    cur = conn.cursor()
    assert cur.execute("SELECT 1").fetchall() == [(1,)] and not lock.locked()
    cur.execute("INSERT INTO t VALUES (1)")
    assert lock.locked()
    conn.commit()
    assert not lock.locked()
    with pytest.raises(sqlite3.IntegrityError):
        cur.execute("INSERT INTO t VALUES (1)")
    assert lock.locked()  # the failed insert's transaction is still open
    conn.rollback()
    assert not lock.locked()
    with pytest.raises(sqlite3.OperationalError):
        cur.execute("INSERT INTO nowhere VALUES (1)")
    assert not lock.locked()
    cur.execute("UPDATE t SET a = 2")
    conn.close()
    assert not lock.locked()

    # Writers on other connections wait their turn instead of failing or polling.
    done: list[int] = []

    def writer(n: int) -> None:
        c = sqlite3.connect(tmp_path / "x.db", factory=factory, timeout=0.001,
                            check_same_thread=False)
        for i in range(20):
            c.cursor().execute("INSERT INTO t VALUES (?)", (1000 * n + i + 10,))
            time.sleep(0.0005)  # inside the transaction: others must wait
            c.commit()
        c.close()
        done.append(n)

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(done) == list(range(6))  # with a 1 ms busy timeout, SQLite alone would fail


def test_concurrent_saves_of_many_patients_all_land(client, world, app) -> None:
    codes = []
    for i in range(8):
        r = client.post(P, headers=world.clin_a.headers,
                        json={"code": f"P-C{i}", "team_id": world.team_a})
        pid = r.json()["id"]
        r = client.post(f"{P}/{pid}/profiles", headers=world.clin_a.headers,
                        json={"base_version": None, "reason": "first", "spec": default_spec()})
        assert r.status_code == 201, r.text
        codes.append(pid)
    results: list[int] = []

    def saves(pid: int) -> None:
        from srvkit import TestClient

        with TestClient(app) as c:
            for n in range(5):
                spec = default_spec()
                spec["device"]["gain_tricep"] = 2.0 + n
                r = c.post(f"{P}/{pid}/profiles", headers=world.clin_a.headers,
                           json={"base_version": n + 1, "reason": "again", "spec": spec})
                results.append(r.status_code)

    threads = [threading.Thread(target=saves, args=(pid,)) for pid in codes]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert results == [201] * 40


def test_the_checks_child_finds_what_the_checks_find_here() -> None:
    checker = Checker()
    specs = [TuningProfile.model_validate(_changed_controller(default_spec(), 2.5 + i / 7))
             .controllers.f_Ed for i in range(4)]
    assert checker.check(specs[0]) == check(specs[0])  # before the child is up: here
    _wait_ready(checker)
    assert checker._remote(specs[1].model_dump_json()) == check(specs[1])
    assert checker.check(specs[1]) == check(specs[1])
    assert checker._process is not None
    checker._process.kill()
    checker._process.wait(10)
    assert checker.check(specs[2]) == check(specs[2])  # it is gone: checked here again
    assert not checker.ready
    _wait_ready(checker)
    assert checker._remote(specs[3].model_dump_json()) == check(specs[3])
    checker._stop()


def _wait_ready(checker: Checker) -> None:
    checker.warm()
    deadline = time.monotonic() + 120
    while not checker.ready and time.monotonic() < deadline:
        time.sleep(0.1)
    assert checker.ready, "the child did not start"


@pytest.mark.parametrize("written", ["+{}", "0{}", "%20{}"])
def test_a_path_the_dependency_cannot_read_is_read_once_validated(client, world, written,
                                                                  engine) -> None:
    pid = world.patient_a
    r = client.get(f"{P}/{written.format(pid)}/profiles/1", headers=world.clin_a.headers)
    assert r.status_code == 200, r.text
    assert r.content == _model_answer(engine, pid, 1)
    r = client.get(f"{P}/{written.format(world.patient_b)}/profiles/1",
                   headers=world.clin_a.headers)
    assert r.status_code == 404


@pytest.mark.parametrize("written", ["+{}", "0{}", "%20{}"])
def test_a_save_whose_path_the_dependency_cannot_read_is_read_once_validated(
        client, world, written) -> None:
    body = {"base_version": 1, "reason": "odd path", "spec": default_spec()}
    r = client.post(f"{P}/{written.format(world.patient_a)}/profiles",
                    headers=world.clin_a.headers, json=body)
    assert r.status_code == 201 and r.json()["version"] == 2, r.text
    r = client.get(f"{P}/{world.patient_a}/profiles/2", headers=world.clin_a.headers)
    assert r.status_code == 200 and r.json()["reason"] == "odd path"
    r = client.post(f"{P}/{written.format(world.patient_b)}/profiles",
                    headers=world.clin_a.headers, json=body)
    assert r.status_code == 404


def test_an_inactive_user_gets_401_before_any_422(client, world, app) -> None:
    gone = add_user(app.state.sessions, app.state.settings, "gone@clinic.example",
                    "clinician", world.team_a, active=False)
    for method, url, body in (
            ("GET", f"{P}/{world.patient_a}/profiles/1", None),
            ("GET", f"{P}/not-a-number/profiles/1", None),
            ("POST", f"{P}/{world.patient_a}/profiles", {"spec": "nonsense"}),
            ("POST", f"{P}/not-a-number/profiles", {"spec": "nonsense"})):
        r = client.request(method, url, headers=gone.headers, json=body)
        assert r.status_code == 401, (method, url, r.text)
    r = client.post(f"{P}/{world.patient_a}/profiles", headers=world.view_a.headers,
                    json={"spec": "nonsense"})
    assert r.status_code == 403, r.text  # the role before the body
