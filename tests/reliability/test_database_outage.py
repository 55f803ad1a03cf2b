"""A database that goes away and comes back while sessions run: PostgreSQL cut off by a TCP
proxy (connections reset, a host that does not answer, the answer to a COMMIT lost), and
SQLite's equivalent, the disk under the database full."""

from __future__ import annotations

import contextlib
import errno
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import httpx
import pytest
import relkit
import srvkit
from relkit import API, S, bearer, wait_until
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.app import create_app
from server.audit.models import AuditEntry
from server.core.db import PG_CONNECT_TIMEOUT_S, make_engine
from server.recordings.models import SessionEvent
from server.recordings.reader import read_recording
from server.recordings.writer import GAP_EVENT
from server.sessions.models import DeviceSession
from sim_device import model as M

SESSIONS = 3
OUTAGE_S = 3.0
#: Share of its 10 ms chunks a loop must complete while the database is away (it never
#: waits for the database; a busy 2-core VM still loses a few chunks to stalls).
RUNNING_SHARE = 0.8
TMPFS_SIZE = "48m"


class Outage(Protocol):
    #: whether reads fail too while the database is away (a full disk still reads)
    reads_fail: bool
    what: str

    def cut(self) -> None: ...
    def restore(self) -> None: ...


class Cutoff:
    """PostgreSQL unreachable: the proxy in front of it resets every connection."""

    reads_fail = True
    what = "PostgreSQL cut off (connections reset)"

    def __init__(self, proxy: relkit.TcpProxy) -> None:
        self.proxy = proxy

    def cut(self) -> None:
        self.proxy.cut()

    def restore(self) -> None:
        self.proxy.restore()


class DiskFull:
    """SQLite's database going away: the disk under it refuses writes (a tmpfs of fixed
    size, filled by a file)."""

    reads_fail = False
    what = "SQLite's disk full"

    def __init__(self, mount: Path, db: Path) -> None:
        self.mount, self.db = mount, db
        self.filler = mount / "filler"

    def cut(self) -> None:
        # Empty the write-ahead log first: a commit then needs new blocks at once, instead of
        # reusing the log's old space for a while.
        with contextlib.closing(sqlite3.connect(self.db, timeout=5)) as c:
            wait_until(lambda: c.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] == 0,
                       5.0, "the WAL checkpointed", step=0.05)
        with open(self.filler, "wb", buffering=0) as f:
            for block in (1 << 20, 4096, 512):
                try:
                    for _ in range(1 << 16):  # bounded: more than the tmpfs holds
                        f.write(b"\0" * block)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
        assert self.filler.stat().st_size > 0

    def restore(self) -> None:
        self.filler.unlink(missing_ok=True)


@dataclass
class OutageRig:
    app: Any
    server: relkit.InProcessServer
    http: httpx.Client
    world: srvkit.World
    outage: Outage
    direct: Any  # an engine on the database that does not go through the outage
    sids: list[int] = field(default_factory=list)

    @property
    def token(self) -> str:
        return self.world.clin_a.token

    def live(self, sid: int) -> Any:
        live = self.app.state.session_manager.get(sid)
        assert live is not None
        return live

    def chunks_ran(self) -> dict[int, tuple[int, int]]:
        """(chunks, resyncs) of each loop, read in this process (the API needs the
        database)."""
        return {s: (self.live(s).snapshot().timing["chunks"],
                    self.live(s).snapshot().timing["resyncs"]) for s in self.sids}

    def save(self, base_version: int) -> httpx.Response:
        return self.http.post(f"{API}/patients/{self.world.patient_a}/profiles",
                              headers=bearer(self.token),
                              json={"base_version": base_version, "reason": "outage test",
                                    "spec": srvkit.default_spec()})


def _mount_tmpfs(where: Path) -> None:
    where.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE},mode=0700", "tmpfs",
                        str(where)], check=True, capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"a disk that fills up needs a small tmpfs, and mounting one failed "
                    f"(root or CAP_SYS_ADMIN is needed): {exc}")


def _umount(where: Path) -> None:
    for _ in range(20):  # bounded: a straggling file handle keeps it busy for a moment
        if subprocess.run(["umount", str(where)], capture_output=True, timeout=10).returncode \
                == 0:
            return
        time.sleep(0.1)
    subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10)


@pytest.fixture
def outage_rig(backend: str, tmp_path: Path, request: pytest.FixtureRequest
               ) -> Iterator[OutageRig]:
    """SESSIONS simulated sessions running on a server (in this process, on loopback) whose
    database can be taken away: through a proxy (PostgreSQL), on a small disk (SQLite)."""
    mount: Path | None = None
    outage: Outage
    if backend == "sqlite":
        mount = tmp_path / "disk"
        _mount_tmpfs(mount)
        url = direct_url = f"sqlite:///{mount / 'outage.db'}"
        outage = DiskFull(mount, mount / "outage.db")
    else:
        direct_url = request.getfixturevalue("pg_schema")()
        url, proxy = request.getfixturevalue("via_proxy")(direct_url)
        outage = Cutoff(proxy)
    app = server = http = direct = None
    try:
        app = create_app(srvkit.make_settings(url), migrate=True)
        world = srvkit.seed(app.state.sessions, app.state.settings)
        server = relkit.InProcessServer(app)
        server.start()
        http = httpx.Client(base_url=server.base, timeout=20)
        direct = make_engine(direct_url)
        rig = OutageRig(app, server, http, world, outage, direct)
        for i in range(SESSIONS):
            rig.sids.append(relkit.start_session(http, rig.token, world.patient_a,
                                                 relkit.sim_device(i + 1)))
        yield rig
    finally:
        outage.restore()  # a failed test may have left it away: let the sessions end
        if http is not None:
            http.close()
        if server is not None:
            server.stop()
        for engine in (app.state.engine if app is not None else None, direct):
            if engine is not None:
                engine.dispose()
        if mount is not None:
            _umount(mount)


def _audit(engine: Any, action: str, sid: int) -> Any:
    with Session(engine) as db:
        return db.scalar(select(AuditEntry).where(AuditEntry.action == action,
                                                  AuditEntry.target == f"session:{sid}"))


def _row_status(engine: Any, sid: int) -> str | None:
    with Session(engine) as db:
        return db.scalar(select(DeviceSession.status).where(DeviceSession.id == sid))


def _assert_unavailable(r: httpx.Response) -> str:
    assert r.status_code == 503, (r.status_code, r.text[:500])
    detail = relkit.problem(r)
    assert "database" in detail and "try again" in detail, detail
    assert r.headers.get("retry-after", "").isdigit(), r.headers
    return detail


def test_the_database_goes_away_and_comes_back(outage_rig: OutageRig,
                                               record_property: Any) -> None:
    """The database goes away for three seconds while three sessions run: the loops keep
    their pace, telemetry flows, an e-stop still stops, the API answers 503 with a problem
    body (never a 500) and recovers, and every second recorded meanwhile and the e-stop's
    audit entry are written once the database is back."""
    rig = outage_rig
    wait_until(lambda: all(relkit.chunk_count(rig.direct, s) >= 1 for s in rig.sids), 5.0,
               "a first second of every session stored")
    sub = relkit.Subscriber(rig.server.base, rig.sids[0], rig.token)
    sub.start()
    assert sub.connected.wait(10), sub.error
    r = rig.save(1)
    assert r.status_code == 201, r.text
    ran0 = rig.chunks_ran()
    stored0 = {s: relkit.chunk_count(rig.direct, s) for s in rig.sids}
    rig.outage.cut()
    t_cut = time.monotonic()
    codes: dict[int, int] = {}
    details: set[str] = set()
    # the recorders meet the outage with their next chunk (one a second per session)
    wait_until(lambda: all(rig.live(s).recorder.stats.failing for s in rig.sids), 2.5,
               "every recorder found the database away", step=0.02)
    # an e-stop does not wait for the database: the device is in standby when it answers
    stopped = rig.sids[-1]
    r = rig.http.post(f"{S}/{stopped}/estop", headers=bearer(rig.world.view_a.token))
    assert r.status_code == 202 and "e-stop applied" in relkit.problem(r), r.text
    assert rig.live(stopped).snapshot().standby_reason == "estop"
    assert rig.live(stopped).snapshot().mode == "standby"
    # a new telemetry subscriber is turned away cleanly when who may subscribe cannot be read
    if rig.outage.reads_fail:
        with pytest.raises(InvalidStatus) as refused:
            connect(relkit.Subscriber(rig.server.base, rig.sids[0], rig.token).url,
                    open_timeout=10).close()
        assert refused.value.response.status_code == 403, refused.value
    while time.monotonic() - t_cut < OUTAGE_S:  # bounded by the outage's length
        h = bearer(rig.token)
        for r in (rig.http.get(f"{API}/patients", headers=h),
                  rig.http.get(f"{S}/{rig.sids[1]}", headers=h), rig.save(2)):
            codes[r.status_code] = codes.get(r.status_code, 0) + 1
            if r.status_code == 503:
                details.add(_assert_unavailable(r))
            else:
                assert r.status_code == 200 and not rig.outage.reads_fail, (r.status_code,
                                                                             r.text[:300])
        time.sleep(0.1)
    t_restore = time.monotonic()
    ran1 = rig.chunks_ran()
    frames_away = sub.between(t_cut, t_restore)
    rig.outage.restore()
    # the loops never waited for the database
    away = t_restore - t_cut
    shares = [(ran1[s][0] - ran0[s][0]) / (away / 0.010) for s in rig.sids]
    assert min(shares) >= RUNNING_SHARE, shares
    assert all(ran1[s][1] == ran0[s][1] for s in rig.sids), (ran0, ran1)  # no stall resync
    assert frames_away >= 0.6 * 50 * away, frames_away  # telemetry at 50 Hz went on
    assert codes.get(500, 0) == 0 and codes.get(503, 0) > 0, codes
    # the API comes back
    h = bearer(rig.token)
    wait_until(lambda: rig.http.get(f"{API}/patients", headers=h).status_code == 200, 10.0,
               "the API answers again")
    back = time.monotonic() - t_restore
    for _ in range(10):
        assert rig.http.get(f"{API}/patients", headers=h).status_code == 200
    r = rig.save(2)
    assert r.status_code == 201, r.text
    # what the recorders held is written, in order, with nothing missing
    wait_until(lambda: all(not (st := rig.live(s).recorder.stats).failing and
                           st.pending_chunks == 0 for s in rig.sids), 10.0,
               "the recorders caught up")
    held = max(rig.live(s).recorder.stats.peak_pending_chunks for s in rig.sids)
    for s in rig.sids:
        state = relkit.session_state(rig.http, rig.token, s)
        assert state["live"]["faults"] == [] and state["status"] == (
            "standby" if s == stopped else "running"), state
        assert state["live"]["recording_error"] is None, state["live"]["recording_error"]
        assert relkit.chunk_count(rig.direct, s) >= stored0[s] + int(away), s
    assert relkit.session_state(rig.http, rig.token, stopped)["live"]["standby_reason"] == \
        "estop"
    # the e-stop's audit entry followed, at the time of the e-stop, by its viewer
    entry = wait_until(lambda: _audit(rig.direct, "session.estop", stopped), 10.0,
                       "the e-stop audited once the database was back", step=0.05)
    assert entry.actor_email == rig.world.view_a.email and "unavailable" in entry.reason
    assert t_cut - 1.0 < entry.at.timestamp() - (time.time() - time.monotonic()) < t_restore
    # and the session's row, which the database could not take then, reads standby now
    wait_until(lambda: _row_status(rig.direct, stopped) == "standby", 15.0,
               "the e-stopped session's row written once the database was back", step=0.05)
    assert {_row_status(rig.direct, s) for s in rig.sids if s != stopped} == {"running"}
    for s in rig.sids:
        assert rig.http.post(f"{S}/{s}/stop", headers=h).status_code == 200
    sub.stop()
    assert sub.error is None and sub.ended, sub.error
    for s in rig.sids:
        check = relkit.check_chunks(rig.direct, s, len(M.CHANNELS))  # t continuous, decodes
        assert check.contiguous and all(n == 1000 for n in check.samples[:-1]), check.seqs
        with rig.direct.connect() as conn:
            gaps = conn.execute(select(func.count()).select_from(SessionEvent).where(
                SessionEvent.session_id == s, SessionEvent.kind == GAP_EVENT)).scalar_one()
        assert gaps == 0
    record_property("held", f"{rig.outage.what} {away:.1f} s: API {codes}, back "
                            f"{back:.2f} s after; loops ran >= {min(shares):.0%} of their "
                            f"chunks, {frames_away / away:.0f} frames/s; up to {held} "
                            f"seconds per session held and written; no gap; 503 said "
                            f"{' / '.join(sorted(details))!r}")


@pytest.mark.parametrize("backend", ["postgresql"], indirect=True)  # over the network only
def test_a_lost_answer_to_a_commit_neither_loses_nor_doubles_a_second(
        outage_rig: OutageRig, record_property: Any) -> None:
    """PostgreSQL commits a recording chunk and the connection breaks before its answer
    arrives: the recorder's retry finds it stored and goes on, with no second lost or
    written twice."""
    rig = outage_rig
    assert isinstance(rig.outage, Cutoff)
    rig.outage.proxy.lose_next_commit_answer()
    wait_until(rig.outage.proxy.commit_answer_lost.is_set, 5.0,
               "a chunk's COMMIT answered by the database and lost", step=0.02)
    failing = wait_until(lambda: [s for s in rig.sids if rig.live(s).recorder.stats.failures],
                         5.0, "the recorder saw the broken connection")
    stored = {s: relkit.chunk_count(rig.direct, s) for s in rig.sids}
    wait_until(lambda: all(relkit.chunk_count(rig.direct, s) >= stored[s] + 2
                           for s in rig.sids), 8.0, "every recording grew on")
    for s in rig.sids:
        st = rig.live(s).recorder.stats
        assert not st.fatal and st.chunks_dropped == 0, (s, st)
        assert rig.live(s).snapshot().recording_error is None
    h = bearer(rig.token)
    for s in rig.sids:
        assert rig.http.post(f"{S}/{s}/stop", headers=h).status_code == 200
    for s in rig.sids:
        check = relkit.check_chunks(rig.direct, s, len(M.CHANNELS))
        assert check.contiguous, check.seqs
        with rig.app.state.sessions() as db:
            rec = read_recording(db, s)  # no gap
        assert rec.n_samples == sum(check.samples)
    record_property("held", f"session {failing[0]} retried its chunk, found it stored; "
                            "no gap, no duplicate, no recording error")


def test_a_database_host_that_does_not_answer_is_a_prompt_503(
        request: pytest.FixtureRequest, record_property: Any) -> None:
    """PostgreSQL's host stops answering (new connections hang): an API request gets a 503
    within the connect timeout instead of hanging, and the API recovers once it answers."""
    url, proxy = request.getfixturevalue("via_proxy")(request.getfixturevalue("pg_schema")())
    app = create_app(srvkit.make_settings(url), migrate=True)
    world = srvkit.seed(app.state.sessions, app.state.settings)
    server = relkit.InProcessServer(app)
    server.start()
    try:
        with httpx.Client(base_url=server.base, timeout=PG_CONNECT_TIMEOUT_S + 10) as http:
            h = world.admin.headers
            assert http.get(f"{API}/patients", headers=h).status_code == 200
            proxy.cut(hang=True)
            t0 = time.monotonic()
            r = http.get(f"{API}/patients", headers=h)
            took = time.monotonic() - t0
            _assert_unavailable(r)
            assert took <= PG_CONNECT_TIMEOUT_S + 2.0, took
            proxy.restore()
            wait_until(lambda: http.get(f"{API}/patients", headers=h).status_code == 200, 10.0,
                       "the API answers again")
    finally:
        server.stop()
        app.state.engine.dispose()
    record_property("held", f"503 after {took:.1f} s (connect timeout "
                            f"{PG_CONNECT_TIMEOUT_S} s), then 200 again")



def test_connections_dropped_around_requests_are_clean_503s(
        request: pytest.FixtureRequest, record_property: Any) -> None:
    """PostgreSQL's connections are reset again and again just after requests were answered:
    every request gets its 200 or a 503 with a problem body, and no client connection is
    broken by a session closing on a dead connection."""
    url, proxy = request.getfixturevalue("via_proxy")(request.getfixturevalue("pg_schema")())
    app = create_app(srvkit.make_settings(url), migrate=True)
    world = srvkit.seed(app.state.sessions, app.state.settings)
    server = relkit.InProcessServer(app)
    server.start()
    tries = 20
    codes: dict[int, int] = {}
    try:
        # A session that began a transaction closes quietly when its connection has died
        # (its rollback has nothing left to undo); raising there, in a request's teardown
        # after the response was sent, broke the client's connection.
        with app.state.sessions() as db:
            db.execute(select(func.count()).select_from(SessionEvent))
            proxy.cut()
        proxy.restore()
        with httpx.Client(base_url=server.base, timeout=15) as http:
            h = world.admin.headers
            for _ in range(tries):
                for r in (http.get(f"{API}/patients", headers=h),):
                    codes[r.status_code] = codes.get(r.status_code, 0) + 1
                proxy.cut()  # while the last request's session may still be closing
                r = http.get(f"{API}/patients", headers=h)  # the same keep-alive connection
                codes[r.status_code] = codes.get(r.status_code, 0) + 1
                if r.status_code != 200:
                    _assert_unavailable(r)
                proxy.restore()
                wait_until(lambda: http.get(f"{API}/patients", headers=h).status_code == 200,
                           10.0, "the API answers again")
    finally:
        proxy.restore()
        server.stop()
        app.state.engine.dispose()
    assert set(codes) <= {200, 503}, codes
    record_property("tries", tries)
    record_property("held", f"responses {codes}, no connection broken")
