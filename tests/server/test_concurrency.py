"""Two clinicians save on the same base version at the same moment: exactly one 201, one 409,
one new version, and the version that exists is the winner's (no lost update).

Each request runs in its own thread with its own database session and connection (a SQLite
file or PostgreSQL, never a shared in-memory database), started together at a barrier.
"""

from __future__ import annotations

import threading
from typing import Any

import pytest
from srvkit import API, TestClient, audit_rows, counts, default_spec

from server.profiles import service

ROUNDS = 4


def _race(app: Any, world: Any, pid: int, base: int, tag: int) -> list[tuple[float, Any]]:
    """Two saves on ``base``; returns (gain, response) of each."""
    barrier = threading.Barrier(2, timeout=30)
    results: list[tuple[float, Any]] = []
    lock = threading.Lock()

    def save(gain: float, headers: dict[str, str]) -> None:
        spec = default_spec()
        spec["device"]["gain_bicep"] = gain
        with TestClient(app) as client:  # one client (and event loop) per thread
            barrier.wait()
            r = client.post(f"{API}/patients/{pid}/profiles", headers=headers, json={
                "base_version": base, "reason": f"race {tag} at gain {gain}", "spec": spec})
        with lock:
            results.append((gain, r))

    threads = [threading.Thread(target=save, args=(2.0 + tag, world.clin_a.headers)),
               threading.Thread(target=save, args=(12.0 + tag, world.admin.headers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not any(t.is_alive() for t in threads), "a save hung"
    assert len(results) == 2
    return results


def _check_one_winner(client, world, engine, pid: int, base: int,
                      results: list[tuple[float, Any]]) -> None:
    statuses = sorted(r.status_code for _, r in results)
    assert statuses == [201, 409], [(r.status_code, r.text) for _, r in results]
    (gain, won), = [(g, r) for g, r in results if r.status_code == 201]
    assert won.json()["version"] == base + 1 and won.json()["base_version"] == base
    versions = client.get(f"{API}/patients/{pid}/profiles", headers=world.admin.headers).json()
    assert [v["version"] for v in versions] == list(range(1, base + 2))
    saved = client.get(f"{API}/patients/{pid}/profiles/{base + 1}",
                       headers=world.admin.headers).json()
    assert saved["spec"]["device"]["gain_bicep"] == gain  # the winner's, intact
    assert saved["spec"] == won.json()["spec"]
    creates = [e for e in audit_rows(engine, "profile.create") if e["patient_id"] == pid]
    assert [e["new"]["version"] for e in creates] == list(range(2, base + 2))


def test_two_saves_on_one_base_give_one_201_and_one_409(app, client, world, engine) -> None:
    pid = world.patient_a
    for n in range(ROUNDS):
        base = 1 + n
        results = _race(app, world, pid, base, n)
        _check_one_winner(client, world, engine, pid, base, results)
    assert counts(engine)["profile_versions"] == 2 + ROUNDS  # both seeded patients + winners


def test_both_pass_the_stale_check_and_the_database_still_admits_one(
        app, client, world, engine, monkeypatch: pytest.MonkeyPatch) -> None:
    """Force the worst interleaving: both requests have read the latest version (and found
    their base current) before either writes; only the unique (patient, version) pair stops
    the second."""
    checked = threading.Barrier(2, timeout=30)
    real_findings = service.findings

    def findings_after_both_read(profile: Any) -> Any:
        checked.wait()  # both have passed the base_version check by now
        return real_findings(profile)

    monkeypatch.setattr(service, "findings", findings_after_both_read)
    pid = world.patient_a
    for n in range(2):
        checked.reset()
        results = _race(app, world, pid, 1 + n, n)
        _check_one_winner(client, world, engine, pid, 1 + n, results)
        loser = next(r for _, r in results if r.status_code == 409)
        assert "saved first" in loser.json()["detail"], loser.text  # the constraint, not the check


def test_two_first_versions_at_once(app, client, world, engine) -> None:
    r = client.post(f"{API}/patients", headers=world.clin_a.headers,
                    json={"code": "P-RACE", "team_id": world.team_a})
    pid = r.json()["id"]
    barrier = threading.Barrier(2, timeout=30)
    out: list[Any] = []

    def first(headers: dict[str, str]) -> None:
        with TestClient(app) as c:
            barrier.wait()
            out.append(c.post(f"{API}/patients/{pid}/profiles", headers=headers, json={
                "base_version": None, "reason": "first fitting", "spec": default_spec()}))

    threads = [threading.Thread(target=first, args=(h,))
               for h in (world.clin_a.headers, world.admin.headers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(r.status_code for r in out) == [201, 409], [r.text for r in out]
    patient = client.get(f"{API}/patients/{pid}", headers=world.admin.headers).json()
    assert patient["active_version"] == 1
    activations = [e for e in audit_rows(engine, "profile.activate") if e["patient_id"] == pid]
    assert len(activations) == 1
