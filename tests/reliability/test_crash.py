"""Crashes: a real `exotune serve` killed with SIGKILL while sessions run and a client
hammers profile saves, restarted, and its database checked, on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest
import relkit
import srvkit
from relkit import API, bearer
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.audit.models import AuditEntry
from server.core.db import make_engine
from server.core.migrate import upgrade
from server.profiles.models import ProfileVersion
from server.sessions.models import DeviceSession
from sim_device import model as M
from sim_device.settings import TuningProfile

TRIALS = 2  # kills per backend
SAVERS = 3  # clients saving as fast as the server answers, one patient each
SESSIONS = 2  # sessions running at each kill
RUN_S = (1.6, 2.6)  # how long a trial runs before the kill (uniform, seeded)
#: How far the recording may lag the device at a kill: the partial second in memory, plus
#: the last whole one the writer may not have committed yet on a busy machine.
LAG_S = 1.0 + 0.35


@dataclass
class Saver:
    """A client saving new versions of one patient's profile, one after another."""

    patient_id: int
    base: int
    ok: list[int] = field(default_factory=list)  # versions the server answered 201 for
    refused: dict[int, int] = field(default_factory=dict)  # other status codes
    cut_off: list[int] = field(default_factory=list)  # versions of saves a kill cut off

    def run(self, http: httpx.Client, token: str, spec: dict[str, Any],
            halt: threading.Event) -> None:
        n = 0
        while not halt.is_set() and n < 10_000:  # bounded; the kill ends it first
            n += 1
            spec["device"]["gain_bicep"] = 5.0 + (n % 100) / 10.0
            try:
                r = http.post(f"{API}/patients/{self.patient_id}/profiles",
                              headers=bearer(token),
                              json={"base_version": self.base, "reason": f"crash test {n}",
                                    "spec": spec})
            except httpx.HTTPError:
                self.cut_off.append(self.base + 1)  # the server died under it
                return
            if r.status_code == 201:
                self.base = r.json()["version"]
                self.ok.append(self.base)
            else:
                self.refused[r.status_code] = self.refused.get(r.status_code, 0) + 1


def _versions(engine: Any) -> tuple[dict[int, list[ProfileVersion]], list[AuditEntry]]:
    with Session(engine) as db:
        versions: dict[int, list[ProfileVersion]] = {}
        for v in db.scalars(select(ProfileVersion).order_by(ProfileVersion.patient_id,
                                                            ProfileVersion.version)):
            versions.setdefault(v.patient_id, []).append(v)
        audit = list(db.scalars(select(AuditEntry).order_by(AuditEntry.id)))
        db.expunge_all()
    return versions, audit


def check_versions(engine: Any, savers: list[Saver]) -> tuple[int, int]:
    """No partial version: each complete and valid with its audit entry, numbers contiguous
    per patient, no audit entry of a version that does not exist; every save a client saw
    succeed is there, and a version no client saw succeed is one whose save a kill cut off;
    each session has its start audited. (How many versions there are, how many cut-off saves
    landed.)"""
    versions, audit = _versions(engine)
    created = {}
    for e in audit:
        if e.action == "profile.create":
            assert e.target not in created, f"two audit entries for {e.target}"
            created[e.target] = e
    n = 0
    for patient, rows in versions.items():
        assert [v.version for v in rows] == list(range(1, len(rows) + 1)), (patient, [
            v.version for v in rows])
        for v in rows:
            n += 1
            TuningProfile.model_validate_json(v.spec)  # complete: it parses and validates
            assert v.reason and v.created_at is not None
            assert v.base_version == (v.version - 1 if v.version > 1 else None)
            entry = created.pop(f"patient:{patient}/profile:{v.version}", None)
            assert entry is not None, f"version {v.version} of patient {patient} unaudited"
            assert json.loads(entry.new)["version"] == v.version
    assert not created, f"audit entries of versions that do not exist: {sorted(created)}"
    starts = {e.target for e in audit if e.action == "session.start"}
    with Session(engine) as db:
        sessions = {f"session:{i}" for i in db.scalars(select(DeviceSession.id))}
    assert starts == sessions, (starts ^ sessions)  # each session with its start, no other
    landed = 0
    for s in savers:
        have = {v.version for v in versions.get(s.patient_id, [])}
        assert set(s.ok) <= have, (s.patient_id, sorted(set(s.ok) - have))
        unseen = have - set(s.ok) - {1}
        assert unseen <= set(s.cut_off), (s.patient_id, unseen, s.cut_off)
        landed += len(unseen)
    return n, landed


def _setup(serve: Any, backend: str, request: pytest.FixtureRequest) -> tuple[
        relkit.Serve, Any]:
    if backend == "sqlite":
        server = serve()  # the embedded default: SQLite in the data directory
        url = f"sqlite:///{server.data_dir / 'exotune.db'}"
    else:
        url = request.getfixturevalue("pg_schema")()
        engine = make_engine(url)
        upgrade(engine)  # a shared database is migrated before the server starts
        engine.dispose()
        server = serve(url)
    return server, make_engine(url)


def test_kill_9_during_sessions_and_saves_leaves_every_record_whole(
        backend: str, serve: Any, request: pytest.FixtureRequest,
        record_property: Any) -> None:
    """exotune serve is killed with SIGKILL while sessions run and clients save profiles:
    after each restart no partial or unaudited version exists, versions are contiguous and
    include every save a client saw succeed, the sessions read interrupted, and their
    recordings decode without a gap up to the last second."""
    rng = random.Random(7)
    server, engine = _setup(serve, backend, request)
    spec = srvkit.default_spec()
    lags: list[float] = []
    saves_ok = 0
    try:
        token = server.token()
        with server.client() as http:
            h = bearer(token)
            team = http.get(f"{API}/care-teams", headers=h).json()[0]["id"]
            demo = http.get(f"{API}/patients", headers=h).json()[0]["id"]
            savers = []
            for i in range(SAVERS):
                p = http.post(f"{API}/patients", headers=h,
                              json={"code": f"CR-{i:03d}", "team_id": team}).json()["id"]
                r = http.post(f"{API}/patients/{p}/profiles", headers=h, json={
                    "base_version": None, "reason": "first", "spec": spec})
                assert r.status_code == 201, r.text
                savers.append(Saver(p, 1))
        interrupted: list[int] = []
        for trial in range(TRIALS):
            with server.client() as http:
                sids = [relkit.start_session(http, token, demo, relkit.sim_device(
                    trial * SESSIONS + k + 1, ("vertical", "push")[k % 2]))
                    for k in range(SESSIONS)]
                halt = threading.Event()
                clients = [httpx.Client(base_url=server.base, timeout=15) for _ in savers]
                threads = [threading.Thread(target=s.run, args=(c, token, dict(spec), halt),
                                            daemon=True) for s, c in zip(savers, clients,
                                                                          strict=True)]
                for t in threads:
                    t.start()
                time.sleep(rng.uniform(*RUN_S))  # the moment of the crash: a random one
                t_dev = {s: relkit.session_state(http, token, s)["live"]["t"] for s in sids}
            server.kill9()
            halt.set()
            for t in threads:
                t.join(20)
            for c in clients:
                c.close()
            # the database as the dead server left it
            check_versions(engine, savers)
            saves_ok = sum(len(s.ok) for s in savers)
            for sid in sids:
                check = relkit.check_chunks(engine, sid, len(M.CHANNELS))  # every chunk decodes
                assert check.contiguous and set(check.samples) == {1000}, check.seqs
                lags.append(t_dev[sid] - check.t_end)
                assert lags[-1] <= LAG_S, (sid, t_dev[sid], check.t_end)
            interrupted += sids
            for s in savers:  # the next trial saves on what the database holds
                s.base = max(v.version for v in _versions(engine)[0][s.patient_id])
            server.start()
            token = server.token()
            with server.client() as http:
                for sid in interrupted:
                    state = relkit.session_state(http, token, sid)
                    assert state["status"] == "interrupted" and state["live"] is None, state
                # the API shows the versions the database holds
                for s in savers:
                    listed = http.get(f"{API}/patients/{s.patient_id}/profiles",
                                      headers=bearer(token)).json()
                    assert [v["version"] for v in listed] == list(range(1, s.base + 1))
            with Session(engine) as db:
                left = db.scalars(select(DeviceSession.status).where(
                    DeviceSession.id.in_(interrupted))).all()
            assert set(left) == {"interrupted"}, left
        n_versions, landed = check_versions(engine, savers)
    finally:
        engine.dispose()
    record_property("tries", TRIALS)
    record_property("held", f"{TRIALS} kills: {n_versions} versions whole and audited "
                            f"({saves_ok} saves seen to succeed; of "
                            f"{sum(len(s.cut_off) for s in savers)} cut off in flight "
                            f"{landed} landed), {len(interrupted)} sessions interrupted, "
                            f"recordings {max(lags):.2f} s behind the device at most; "
                            f"restarts took "
                            f"{', '.join(f'{t:.1f}' for t in server.starts)} s")

