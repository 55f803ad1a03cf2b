"""Recordings: the writer (chunking, crash safety, database failures, drops), the reader, and
the CSV and EDF+ exports, on SQLite and PostgreSQL.

Each backend gets a private migrated database for this module (a SQLite file; a PostgreSQL
schema dropped at the end), and each test its own device session in it: writer threads and
the crash tests' subprocesses then never race the shared app database's per-test emptying.
"""

from __future__ import annotations

import gc
import itertools
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from edfio import read_edf
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import exc as sa_exc
from sqlalchemy import func, select, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from server.core.db import make_engine, make_sessionmaker
from server.core.migrate import upgrade
from server.patients.models import Patient
from server.recordings.export import (
    CHANNEL_INFO,
    EDF_CHANNELS,
    UNITS,
    export_edf,
    export_filename,
    iter_csv,
    plan_edf,
    read_csv,
)
from server.recordings.models import RecordingChunk
from server.recordings.reader import (
    ChunkInfo,
    RecordedEvent,
    Recording,
    RecordingCorrupt,
    RecordingGapError,
    RecordingNotFound,
    read_recording,
)
from server.recordings.writer import (
    Chunker,
    RecordingDataLost,
    RecordingWriteError,
    RecordingWriter,
)
from server.sessions.models import DeviceSession
from server.users.models import CareTeam, User
from sim_device.model import CHANNELS

ROOT = Path(__file__).resolve().parents[2]
PG_URL = os.environ.get("EXOTUNE_TEST_POSTGRES_URL", "").strip()
RATE = 1000
C = len(CHANNELS)
T = CHANNELS.index("t")
PATIENT_CODE = "PA-007"
PATIENT_NOTES = "Jane Q. Public, born 1961"  # must never reach an export


@dataclass
class Store:
    backend: str
    url: str
    engine: Engine
    sessions: sessionmaker[Session]
    patient_id: int
    user_id: int

    def new_session(self, channels: tuple[str, ...] = CHANNELS, rate: float = RATE) -> int:
        with self.sessions() as db:
            s = DeviceSession(patient_id=self.patient_id, profile_version=1,
                              started_by=self.user_id, device_kind="sim", device="{}",
                              tuner=True, status="running", channels=json.dumps(list(channels)),
                              rate_hz=float(rate), started_at=datetime.now(UTC), end_reason="")
            db.add(s)
            db.commit()
            return s.id

    def chunk_rows(self, session_id: int, stream: str = "device") -> int:
        with self.sessions() as db:
            return db.scalar(select(func.coalesce(func.sum(RecordingChunk.samples), 0))
                             .where(RecordingChunk.session_id == session_id,
                                    RecordingChunk.stream == stream))

    def read(self, session_id: int, **kw: Any) -> Recording:
        with self.sessions() as db:
            return read_recording(db, session_id, **kw)


@pytest.fixture(scope="module", params=[
    "sqlite",
    pytest.param("postgresql", marks=pytest.mark.skipif(
        not PG_URL, reason="EXOTUNE_TEST_POSTGRES_URL is not set")),
])
def store(request: pytest.FixtureRequest,
          tmp_path_factory: pytest.TempPathFactory) -> Iterator[Store]:
    if request.param == "sqlite":
        path = tmp_path_factory.mktemp("recordings") / "rec.db"
        shutil.copyfile(request.getfixturevalue("sqlite_template"), path)
        url = f"sqlite:///{path}"
        engine = make_engine(url)
    else:
        schemas = request.getfixturevalue("pg_schemas")
        url = schemas.new(f"rec{secrets.token_hex(3)}")
        engine = make_engine(url)
        upgrade(engine)
    sessions = make_sessionmaker(engine)
    now = datetime.now(UTC)
    with sessions() as db:
        team = CareTeam(name="Recording team", created_at=now)
        user = User(email="rec@clinic.example", full_name="Dr Rec", role="clinician",
                    password_hash="-", is_active=True, created_at=now)
        db.add_all([team, user])
        db.flush()
        patient = Patient(code=PATIENT_CODE, team_id=team.id, notes=PATIENT_NOTES,
                          created_at=now)
        db.add(patient)
        db.commit()
        s = Store(request.param, url, engine, sessions, patient.id, user.id)
    try:
        yield s
    finally:
        engine.dispose()
        if request.param == "postgresql":
            request.getfixturevalue("pg_schemas").drop(url)


def rows_of(n: int, seed: int = 0, t_start: float = 0.001) -> np.ndarray:
    """n random float64 rows whose t channel runs at 1 kHz."""
    data = np.random.default_rng(seed).standard_normal((n, C)) * 10
    data[:, T] = t_start + np.arange(n) / RATE
    return data


def append_in_pieces(w: RecordingWriter, data: np.ndarray, seed: int = 1,
                     max_piece: int = 37) -> None:
    rng = np.random.default_rng(seed)
    i = 0
    while i < len(data):
        k = int(rng.integers(0, max_piece))  # 0 included: empty reads happen
        w.append(data[i:i + k])
        i += k


def wait_for(cond: Any, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).view(np.uint32)


class Flaky:
    """A sessionmaker whose database can be 'down' (connect fails) or lose commits."""

    def __init__(self, sessions: sessionmaker[Session]) -> None:
        self.sessions = sessions
        self.down = False
        self.failed_commits = 0
        self.lose_commits = 0
        self.lock = threading.Lock()

    def __call__(self) -> Session:
        if self.down:
            raise sa_exc.OperationalError("connect", {}, ConnectionRefusedError(
                "database is down (test)"))
        db = self.sessions()
        with self.lock:
            if self.lose_commits:
                self.lose_commits -= 1
                self.failed_commits += 1

                def commit() -> None:
                    raise sa_exc.OperationalError("COMMIT", {}, ConnectionResetError(
                        "connection lost during commit (test)"))

                db.commit = commit  # type: ignore[method-assign]
        return db


# --- the chunker ----------------------------------------------------------------------------


def _chunks_of(pieces: list[np.ndarray], per: int) -> list[tuple[int, float, bytes]]:
    ch = Chunker(3, per, 0)
    out = []
    for p in pieces:
        out += [(c.seq, c.t0, c.data.tobytes()) for c in ch.push(p)]
    last = ch.cut()
    if last is not None:
        out.append((last.seq, last.t0, last.data.tobytes()))
    return out


@settings(max_examples=200, deadline=None)
@given(n=st.integers(0, 60), per=st.integers(1, 9),
       cuts=st.lists(st.integers(0, 60), max_size=30), seed=st.integers(0, 2**16))
def test_any_split_of_the_input_gives_the_same_chunks(n: int, per: int, cuts: list[int],
                                                       seed: int) -> None:
    data = np.random.default_rng(seed).standard_normal((n, 3))
    data[:, 0] = np.arange(n) * 0.1 + 1e-7  # t: float64 detail the float32 payload loses
    bounds = sorted({0, n, *(c for c in cuts if c <= n)})
    pieces = [data[a:b] for a, b in itertools.pairwise(bounds)]
    pieces.insert(len(pieces) // 2, data[:0])
    whole = _chunks_of([data], per)
    assert _chunks_of(pieces, per) == whole
    assert [s for s, _, _ in whole] == list(range(len(whole)))
    assert b"".join(b for _, _, b in whole) == data.astype("<f4").tobytes()
    for seq, t0, _ in whole:
        assert t0 == data[seq * per, 0]  # the float64 t, not its float32 image
    sizes = [len(b) // 12 for _, _, b in whole]
    assert all(s == per for s in sizes[:-1]) and (not sizes or 1 <= sizes[-1] <= per)


# --- writing and reading --------------------------------------------------------------------


def test_pieces_make_exact_one_second_chunks_read_back_bit_exact(store: Store) -> None:
    sid = store.new_session()
    data = rows_of(3500)
    w = RecordingWriter(store.sessions, sid, CHANNELS, RATE)
    append_in_pieces(w, data[:1234])
    w.event("marker", float(data[1233, T]), {"note": 'start, "quoted", Ünïcode'},
            user_id=store.user_id)
    append_in_pieces(w, data[1234:], seed=2)
    w.event("gains", 3.2, {"gain_b": np.float32(12.5), "gain_t": 8.0, "reason": "manual",
                           "range": np.array([0.2, 20])})
    # three full seconds are written without any flush; the half second waits in memory
    assert wait_for(lambda: w.stats.chunks_written == 3 and w.stats.events_written == 2)
    assert store.chunk_rows(sid) == 3000
    assert w.flush() is True
    assert w.close() is True and w.close() is True  # idempotent
    st_ = w.stats
    assert (st_.samples_appended, st_.samples_written, st_.chunks_written) == (3500, 3500, 4)
    assert st_.chunks_dropped == st_.events_dropped == st_.failures == 0 and w.error is None

    rec = store.read(sid)
    assert rec.channels == CHANNELS and rec.rate_hz == RATE and rec.data.dtype == np.float32
    assert np.array_equal(bits(rec.data), bits(data))
    assert [(c.seq, c.start, c.samples) for c in rec.chunks] == [
        (0, 0, 1000), (1, 1000, 1000), (2, 2000, 1000), (3, 3000, 500)]
    assert [c.t0 for c in rec.chunks] == [data[i, T] for i in (0, 1000, 2000, 3000)]
    assert rec.t0 == data[0, T] and rec.gaps == () and rec.patient_code == PATIENT_CODE
    assert [(e.kind, e.t, e.user_id) for e in rec.events] == [
        ("marker", data[1233, T], store.user_id), ("gains", 3.2, None)]
    assert rec.events[0].data == {"note": 'start, "quoted", Ünïcode'}
    assert rec.events[1].data == {"gain_b": 12.5, "gain_t": 8.0, "reason": "manual",
                                  "range": [0.2, 20.0]}
    assert rec.events[0].at.tzinfo is not None
    with store.sessions() as db:
        payload = db.scalar(select(RecordingChunk.payload)
                            .where(RecordingChunk.session_id == sid, RecordingChunk.seq == 1))
    assert payload == data[1000:2000].astype("<f4").tobytes()  # little-endian, row-major


def test_streams_are_separate_and_an_empty_recording_reads_back(store: Store) -> None:
    sid = store.new_session()
    with RecordingWriter(store.sessions, sid, CHANNELS, RATE) as a, \
            RecordingWriter(store.sessions, sid, CHANNELS, RATE, stream="replay") as b:
        a.append(rows_of(1500, seed=3))
        b.append(rows_of(700, seed=4))
    assert store.read(sid).n_samples == 1500
    assert np.array_equal(bits(store.read(sid, stream="replay").data), bits(rows_of(700, 4)))
    empty = store.new_session()
    w = RecordingWriter(store.sessions, empty, CHANNELS, RATE)
    w.append(np.empty((0, C)))
    assert w.close() is True
    rec = store.read(empty)
    assert rec.data.shape == (0, C) and rec.t0 is None and rec.chunks == ()
    with pytest.raises(ValueError, match="no recorded samples"):
        export_edf(rec)
    back = read_csv(iter_csv(rec))
    assert back.data.shape == (0, C) and back.channels == CHANNELS


CRASH_SCRIPT = textwrap.dedent("""
    import os, signal, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from server.core.db import make_engine, make_sessionmaker
    from server.recordings.writer import RecordingWriter
    from sim_device.model import CHANNELS
    mode, url, sid = sys.argv[1], sys.argv[2], int(sys.argv[3])
    data = np.random.default_rng(7).standard_normal((3500, len(CHANNELS)))
    data[:, CHANNELS.index("t")] = 0.001 + np.arange(3500) / 1000
    w = RecordingWriter(make_sessionmaker(make_engine(url)), sid, CHANNELS, 1000)
    start = time.monotonic()
    for i in range(0, 3500, 10):  # 10 ms pieces, in real time when crashing
        w.append(data[i:i + 10])
        if mode == "kill":
            time.sleep(max(0.0, start + (i + 10) / 1000 - time.monotonic()))
    if mode == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    # mode "exit": leave without close; the interpreter's exit writes what is queued
""")


@pytest.mark.parametrize("mode", ["kill", "exit"])
def test_a_crash_loses_at_most_the_last_second(store: Store, mode: str) -> None:
    sid = store.new_session()
    proc = subprocess.run(
        [sys.executable, "-c", CRASH_SCRIPT.format(root=str(ROOT)), mode, store.url,
         str(sid)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    expected = np.random.default_rng(7).standard_normal((3500, C))
    expected[:, T] = 0.001 + np.arange(3500) / 1000
    rec = store.read(sid)
    if mode == "kill":
        assert proc.returncode == -signal.SIGKILL, proc.stderr
        # 3.5 s appended, the 3 full seconds committed, the partial half second gone
        assert rec.n_samples == 3000 and rec.gaps == ()
    else:
        assert proc.returncode == 0, proc.stderr
        assert rec.n_samples == 3500
    assert np.array_equal(bits(rec.data), bits(expected[:rec.n_samples]))


def test_a_dropped_writer_still_writes_everything(store: Store) -> None:
    sid = store.new_session()
    data = rows_of(1500, seed=5)
    w = RecordingWriter(store.sessions, sid, CHANNELS, RATE)
    w.append(data)
    thread = w._state.thread
    assert thread is not None
    del w
    gc.collect()
    assert wait_for(lambda: not thread.is_alive())
    assert np.array_equal(bits(store.read(sid).data), bits(data))


def test_chunks_and_events_are_insert_only(store: Store) -> None:
    sid = store.new_session()
    with RecordingWriter(store.sessions, sid, CHANNELS, RATE) as w:
        w.append(rows_of(1200, seed=6))
        w.event("marker", 0.5, {"n": 1})
    before = store.read(sid)
    for sql in (f"UPDATE recording_chunks SET t0 = 99 WHERE session_id = {sid}",
                f"UPDATE recording_chunks SET payload = payload WHERE session_id = {sid}",
                f"DELETE FROM recording_chunks WHERE session_id = {sid}",
                f"UPDATE session_events SET kind = 'forged' WHERE session_id = {sid}",
                f"DELETE FROM session_events WHERE session_id = {sid}"):
        with pytest.raises(sa_exc.DBAPIError, match="never modified"):
            _execute(store.engine, sql)
    after = store.read(sid)
    assert np.array_equal(bits(after.data), bits(before.data))
    assert [c.t0 for c in after.chunks] == [c.t0 for c in before.chunks]
    assert after.events == before.events


def _execute(engine: Engine, sql: str) -> None:
    with engine.connect() as conn:
        conn.execute(text(sql))
        conn.commit()


def test_a_database_failure_is_reported_retried_and_nothing_is_lost(store: Store) -> None:
    sid = store.new_session()
    flaky = Flaky(store.sessions)
    errors: list[RecordingWriteError] = []
    w = RecordingWriter(flaky, sid, CHANNELS, RATE, on_error=errors.append, retry_max_s=0.05)
    data = rows_of(4300, seed=8)
    w.append(data[:1000])
    assert wait_for(lambda: w.stats.chunks_written == 1)
    flaky.down = True
    started = time.perf_counter()
    append_in_pieces(w, data[1000:3600], seed=9)  # the device loop goes on, undisturbed
    w.event("marker", 2.0, {"while": "down"})
    spent = time.perf_counter() - started
    assert wait_for(lambda: errors and w.stats.failures >= 2)
    assert spent < 1.0  # nothing waited for the database
    assert isinstance(errors[0], RecordingWriteError)
    assert not isinstance(errors[0], RecordingDataLost)
    assert "retrying" in str(errors[0]) and "database is down" in str(errors[0])
    assert w.error is errors[0] and isinstance(w.error.__cause__, sa_exc.OperationalError)
    assert len(errors) == 1  # one report per run of failures, not one per retry
    s = w.stats
    assert s.chunks_written == 1 and s.pending_chunks == 2 and s.pending_events == 1
    assert store.chunk_rows(sid) == 1000
    flaky.down = False
    flaky.lose_commits = 1  # and the first commit after it fails mid-transaction
    w.append(data[3600:])
    assert w.close() is True
    assert flaky.failed_commits == 1
    rec = store.read(sid)
    assert np.array_equal(bits(rec.data), bits(data)) and rec.gaps == ()
    assert [e.kind for e in rec.events] == ["marker"]


def test_when_the_queue_is_full_chunks_are_dropped_loudly(store: Store) -> None:
    sid = store.new_session()
    flaky = Flaky(store.sessions)
    errors: list[RecordingWriteError] = []
    w = RecordingWriter(flaky, sid, CHANNELS, RATE, max_pending_s=2, on_error=errors.append,
                        retry_max_s=0.05)
    data = rows_of(6500, seed=10)
    flaky.down = True
    append_in_pieces(w, data[:5000], seed=11)  # chunks 0, 1 wait; 2, 3, 4 have no room
    lost = [e for e in errors if isinstance(e, RecordingDataLost)]
    assert len(lost) == 1 and "chunk 2 " in str(lost[0]) and "dropped" in str(lost[0])
    s = w.stats
    assert (s.chunks_dropped, s.samples_dropped, s.pending_chunks) == (3, 3000, 2)
    flaky.down = False
    # the writer needs its next retry to catch up; until then new chunks would be dropped too
    assert wait_for(lambda: w.stats.pending_chunks == 0)
    append_in_pieces(w, data[5000:], seed=12)
    assert w.close() is False  # something was lost, and close says so
    with pytest.raises(RecordingGapError, match=r"chunks 2-4 missing .*3000 samples lost") \
            as info:
        store.read(sid)
    (gap,) = info.value.gaps
    assert (gap.first_seq, gap.last_seq, gap.samples) == (2, 4, 3000)
    assert gap.after_t == pytest.approx(data[2000, T]) and gap.before_t == data[5000, T]
    rec = store.read(sid, allow_gaps=True)
    kept = np.concatenate([data[:2000], data[5000:]])
    assert np.array_equal(bits(rec.data), bits(kept)) and rec.gaps == (gap,)
    assert [e.kind for e in rec.events] == ["recording_gap"]
    # the exports carry the gap: CSV lists it, EDF keeps the time axis and annotates it
    assert read_csv(iter_csv(rec)).gaps == (gap,)
    edf = read_edf(export_edf(rec))
    assert edf.duration == 7.0
    (note,) = [a for a in edf.annotations if a.text.startswith("recording gap")]
    assert note.onset == pytest.approx(2.0) and note.duration == pytest.approx(3.0)
    angle = edf.get_signal("Elbow angle").data
    step = plan_edf(rec)[EDF_CHANNELS.index("theta_deg")].step
    assert np.abs(angle[5000:6500] - data[5000:, CHANNELS.index("theta_deg")]).max() < step


def test_a_tail_gap_is_recorded_when_the_database_comes_back(store: Store) -> None:
    sid = store.new_session()
    flaky = Flaky(store.sessions)
    w = RecordingWriter(flaky, sid, CHANNELS, RATE, max_pending_s=1, retry_max_s=0.05)
    flaky.down = True
    w.append(rows_of(3000, seed=13))  # chunk 0 waits, 1 and 2 are dropped: nothing after
    flaky.down = False
    assert w.close() is False
    with pytest.raises(RecordingGapError, match="chunks 1-2 missing"):
        store.read(sid)
    (gap,) = store.read(sid, allow_gaps=True).gaps
    assert gap.before_t is None and gap.samples == 2000


def test_a_fatal_database_error_stops_writing_and_says_what_is_lost(store: Store) -> None:
    errors: list[RecordingWriteError] = []
    w = RecordingWriter(store.sessions, 10**6, CHANNELS, RATE, on_error=errors.append)
    w.append(rows_of(2500))  # no such session row: the database refuses every chunk
    assert wait_for(lambda: bool(errors))
    assert isinstance(errors[0], RecordingDataLost) and "failed for good" in str(errors[0])
    assert isinstance(errors[0].__cause__, sa_exc.IntegrityError)
    w.append(rows_of(1000, t_start=2.501))  # the loop is not disturbed
    w.event("marker", 3.0)
    assert w.close() is False
    s = w.stats
    assert s.chunks_written == 0 and s.chunks_dropped == 4 and s.samples_dropped == 3500
    assert s.events_dropped == 1


def test_bad_input_is_refused_with_a_clear_error(store: Store) -> None:
    sid = store.new_session()
    sm = store.sessions
    for kwargs, message in (
            ({"channels": ("theta_deg",)}, "must include 't'"),
            ({"channels": ("t", "a", "a")}, "repeated: \\['a'\\]"),
            ({"channels": ()}, "non-empty"),
            ({"rate_hz": 100.5}, "whole number"),
            ({"rate_hz": 0}, "whole number"),
            ({"stream": ""}, "stream"),
            ({"stream": "x" * 33}, "stream"),
            ({"max_pending_s": 0.5}, "max_pending_s")):
        args = {"channels": CHANNELS, "rate_hz": RATE, **kwargs}
        with pytest.raises(ValueError, match=message):
            RecordingWriter(sm, sid, **args)
    with pytest.raises(ValueError, match="session_id"):
        RecordingWriter(sm, 0, CHANNELS, RATE)
    w = RecordingWriter(sm, sid, CHANNELS, RATE)
    with pytest.raises(ValueError, match=rf"shape \(k, {C}\).*\(3, 4\)"):
        w.append(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"shape"):
        w.append(np.zeros(C))
    with pytest.raises(ValueError, match="real numbers"):
        w.append(np.full((2, C), "x"))
    bad_t = rows_of(5)
    bad_t[3, T] = np.nan
    with pytest.raises(ValueError, match="row 3 has a non-finite t"):
        w.append(bad_t)
    for args, message in ((("", 1.0), "event kind"), (("k" * 33, 1.0), "event kind"),
                          (("marker", float("inf")), "finite"),
                          (("marker", 1.0, {"x": {1, 2}}), "JSON"),
                          (("marker", 1.0, {"x": float("nan")}), "JSON"),
                          (("marker", 1.0, [1]), "dict")):
        with pytest.raises(ValueError, match=message):
            w.event(*args)
    w.append(rows_of(10))  # still fine after refusals
    assert w.close() is True
    with pytest.raises(RuntimeError, match="closed"):
        w.append(rows_of(1))
    assert store.read(sid).n_samples == 10


def test_reader_errors_name_what_is_wrong(store: Store) -> None:
    with store.sessions() as db, pytest.raises(RecordingNotFound, match="no device session"):
        read_recording(db, 10**6)
    sid = store.new_session()
    with store.sessions() as db:
        db.add(RecordingChunk(session_id=sid, stream="device", seq=0, t0=0.0, samples=2,
                              channels=C - 1, payload=b"\0" * (2 * (C - 1) * 4)))
        db.commit()
        with pytest.raises(RecordingCorrupt, match=f"chunk 0 has {C - 1} channels"):
            read_recording(db, sid)
    sid = store.new_session()
    with store.sessions() as db:
        for seq in (0, 3):
            db.add(RecordingChunk(session_id=sid, stream="device", seq=seq, t0=float(seq),
                                  samples=1000, channels=C, payload=b"\0" * (1000 * C * 4)))
        db.commit()
        with pytest.raises(RecordingGapError,
                           match=r"chunks 1-2 missing \(after t=1.000 s, before t=3.000 s\)"):
            read_recording(db, sid)


def test_recording_costs_well_under_two_percent_of_a_core(store: Store,
                                                          sim_rows: np.ndarray) -> None:
    """1 kHz, 26 channels, 10 ms pieces: CPU on the loop side plus the writer thread."""
    sid = store.new_session()
    w = RecordingWriter(store.sessions, sid, CHANNELS, RATE)
    loop = 0.0
    for i in range(0, len(sim_rows), 10):
        t = time.thread_time()
        w.append(sim_rows[i:i + 10])
        loop += time.thread_time() - t
        if i % 1000 == 0:
            time.sleep(0.005)  # let the writer run beside the loop, as in a real session
    assert w.close() is True
    seconds = len(sim_rows) / RATE
    share = (loop + w.stats.writer_cpu_s) / seconds
    print(f"\n{store.backend}: recording 26 ch at 1 kHz costs {100 * share:.3f} % of a core "
          f"(loop {1e3 * loop / seconds:.2f} ms/s, writer "
          f"{1e3 * w.stats.writer_cpu_s / seconds:.2f} ms/s)")
    assert share < 0.02
    assert np.array_equal(bits(store.read(sid).data), bits(sim_rows))


@pytest.fixture(scope="module")
def sim_rows() -> np.ndarray:
    """20 s of the simulated device's telemetry (the real ranges of every channel)."""
    from sim_device.device import SimulatedDevice

    dev = SimulatedDevice("vertical", seed=3)
    return np.concatenate([dev.advance(1000) for _ in range(20)])


# --- exports --------------------------------------------------------------------------------


def _recording(data: np.ndarray, events: tuple = (), channels: tuple[str, ...] = CHANNELS,
               started: datetime | None = None) -> Recording:
    """A Recording as read_recording builds it, for exports without a database."""
    data32 = np.asarray(data, dtype=np.float32)
    per = RATE
    chunks = tuple(ChunkInfo(i // per, float(data[i, channels.index("t")]), i,
                             min(per, len(data) - i)) for i in range(0, len(data), per))
    return Recording(session_id=42, stream="device", patient_code=PATIENT_CODE,
                     started_at=started or datetime(2025, 3, 4, 9, 30, 15, 250000, tzinfo=UTC),
                     channels=channels, rate_hz=float(RATE), data=data32,
                     t0=float(data[0, channels.index("t")]) if len(data) else None,
                     chunks=chunks, gaps=(), events=events)


def test_every_simulated_channel_has_a_unit() -> None:
    assert set(UNITS) == set(CHANNELS) == set(CHANNEL_INFO)
    assert UNITS["t"] == "s" and UNITS["theta_deg"] == "deg" and UNITS["omega_dps"] == "deg/s"
    assert UNITS["pressure_b_v"] == "V" and UNITS["effort_b"] == "%"
    assert all(len(u) <= 8 for u in UNITS.values())  # they are EDF physical dimensions too


def test_csv_round_trip_is_exact(store: Store, tmp_path: Path) -> None:
    sid = store.new_session()
    data = rows_of(2300, seed=14)
    with RecordingWriter(store.sessions, sid, CHANNELS, RATE) as w:
        w.append(data)
        w.event("settings", 0.7, {"mode": "dual", "thresholds": [10, 20], "note": 'a,"b"\n'},
                user_id=store.user_id)
        w.event("estop", 1.9)
    rec = store.read(sid)
    pieces = list(iter_csv(rec, rows_per_block=500))
    assert len(pieces) == 1 + 5  # the header block, then blocks for a StreamingResponse
    text_ = "".join(pieces)
    assert PATIENT_NOTES not in text_ and "Jane" not in text_
    path = tmp_path / export_filename(rec, "csv")
    path.write_text(text_, encoding="utf-8")
    for source in (path, str(path), text_, iter(pieces)):
        back = read_csv(source)
        assert np.array_equal(bits(back.data), bits(rec.data))
        assert back.channels == CHANNELS and back.units == UNITS
        assert back.events == rec.events and back.gaps == ()
        assert back.meta["patient_code"] == PATIENT_CODE and back.rate_hz == RATE
        assert datetime.fromisoformat(back.meta["started_at"]) == rec.started_at
        assert float(back.meta["t0"]) == rec.t0
    lines = text_.splitlines()
    header = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    assert lines[header] == ",".join(CHANNELS)
    assert "# channel,t,s,device time" in lines[:header]
    assert len(lines) == header + 1 + 2300


def test_csv_prints_every_float32_exactly() -> None:
    rng = np.random.default_rng(15)
    raw = rng.integers(0, 2**32, size=(4000, 3), dtype=np.uint64).astype(np.uint32)
    with np.errstate(invalid="ignore"):  # signalling NaN bit patterns turn quiet
        data = raw.view(np.float32).astype(np.float64)
    data[:8, 1:] = [[0.0, -0.0], [np.nan, np.inf], [-np.inf, 1e-45], [3.4028235e38, 0.1],
                    [1 / 3, -2.5], [1e-38, 10.0], [0.2, 20.0], [123456.789, 1e-7]]
    data[:, 0] = np.arange(4000) / RATE
    rec = _recording(data, channels=("t", "a", "b"))
    back = read_csv(iter_csv(rec))
    finite = np.isfinite(rec.data)
    assert np.array_equal(bits(back.data)[finite], bits(rec.data)[finite])
    assert np.array_equal(np.isnan(back.data), np.isnan(rec.data))
    assert np.array_equal(back.data[~np.isnan(rec.data)], rec.data[~np.isnan(rec.data)])
    assert back.units == {"t": "s", "a": "", "b": ""}


def test_read_csv_names_what_is_wrong(tmp_path: Path) -> None:
    text_ = "".join(iter_csv(_recording(rows_of(20))))
    lines = text_.splitlines(keepends=True)
    with pytest.raises(ValueError, match=r"header says 20 samples.*19 rows"):
        read_csv("".join(lines[:-1]))
    bad = [*lines[:-1], lines[-1].replace(",", ",x", 1)]
    with pytest.raises(ValueError, match=rf"line {len(lines)}: 'x.*' is not a number"):
        read_csv("".join(bad))
    short = [*lines[:-1], lines[-1].rsplit(",", 1)[0] + "\n"]
    with pytest.raises(ValueError, match=rf"line {len(lines)}: {C - 1} values, expected {C}"):
        read_csv("".join(short))
    with pytest.raises(ValueError, match="line 1: not an exotune-recording"):
        read_csv(["t,a\n1,2\n"])
    forged = [lines[0], "# meta,session_id\n", *lines[1:]]
    with pytest.raises(ValueError, match="line 2: unknown header record 'meta'"):
        read_csv("".join(forged))


def test_edf_has_the_signals_annotations_and_patient_code_only(sim_rows: np.ndarray) -> None:
    data = sim_rows[:3500].copy()
    t0 = data[0, T]
    events = (
        _event(t0 + 0.25, "gains", {"gain_b": 12.0, "gain_t": 9.5}, user_id=3),
        _event(t0 + 1.5, "settings", {"mode": "bicep", "thresholds": [10, 40]}),
        _event(t0 + 2.75, "marker", {"label": "rep 3 start"}),
        _event(t0 + 3.4, "estop", {}),
    )
    nan_at = 1700
    data[nan_at:nan_at + 5, CHANNELS.index("pressure_b_v")] = np.nan
    rec = _recording(data, events)
    edf = read_edf(export_edf(rec))
    plans = plan_edf(rec)
    assert edf.labels == ("EMG biceps", "EMG triceps", "EMG env biceps", "EMG env triceps",
                          "Effort biceps", "Effort triceps", "Pressure biceps",
                          "Pressure triceps", "Elbow angle", "Elbow target",
                          "Elbow velocity", "Gain biceps", "Gain triceps", "Intention")
    assert [p.channel for p in plans] == list(EDF_CHANNELS)
    assert edf.duration == 4.0 and edf.data_record_duration == 1.0  # whole 1 s records
    for plan, sig in zip(plans, edf.signals, strict=True):
        assert sig.sampling_frequency == RATE
        assert sig.physical_dimension == UNITS[plan.channel]
        assert (sig.physical_min, sig.physical_max) == (plan.physical_min, plan.physical_max)
        assert (sig.digital_min, sig.digital_max) == (-32767, 32767)
        got = sig.data[:3500]
        want = rec.column(plan.channel).astype(np.float64)
        ok = np.isfinite(want)
        assert np.abs(got[ok] - want[ok]).max() <= plan.max_error * (1 + 1e-6)
        empty = np.concatenate([got[~ok], sig.data[3500:]])  # non-finite, then the padding
        assert np.abs(empty - plan.physical_min).max() < plan.step / 100
    assert plans[EDF_CHANNELS.index("emg_raw_b")].max_error < 1e-4  # MVC; noise floor 0.01
    assert plans[EDF_CHANNELS.index("theta_deg")].max_error < 2e-3  # deg
    notes = {a.text: a for a in edf.annotations}
    for e in events:
        text_ = e.kind + (" " + json.dumps(e.data, sort_keys=True, separators=(",", ":"))
                          if e.data else "") + (f" user={e.user_id}" if e.user_id else "")
        assert notes[text_].onset == pytest.approx(e.t - t0, abs=1e-9)
    gap = notes["Pressure biceps: non-finite values (written as the physical minimum)"]
    assert gap.onset == pytest.approx(nan_at / RATE) and gap.duration == pytest.approx(0.005)
    end = notes["no data: the recording ends"]
    assert end.onset == pytest.approx(3.5) and end.duration == pytest.approx(0.5)
    assert edf.patient.code == PATIENT_CODE and edf.patient.name == "X"
    assert edf.local_patient_identification == f"{PATIENT_CODE} X X X"
    assert edf.startdatetime == rec.started_at.replace(tzinfo=None)
    assert "exotune-session-42" in edf.local_recording_identification
    blob = export_edf(rec)
    assert PATIENT_NOTES.encode() not in blob and b"Jane" not in blob


def test_edf_ranges_fit_the_data_and_channels_can_be_chosen() -> None:
    data = rows_of(2000, seed=16)
    data[:, CHANNELS.index("theta_deg")] = np.linspace(-43.7, 187.2, 2000)
    volts = 0.0039 * np.sin(np.arange(2000) / 7)  # a device whose sEMG is in volts
    data[:, CHANNELS.index("emg_raw_b")] = volts
    data[:, CHANNELS.index("gain_b")] = 10.0
    data[:, CHANNELS.index("gain_t")] = 25.0  # constant, outside the fallback range
    data[:, CHANNELS.index("i_h")] = np.nan
    rec = _recording(data)
    plans = {p.channel: p for p in plan_edf(rec)}
    ranges = {c: (p.physical_min, p.physical_max) for c, p in plans.items()}
    assert ranges["theta_deg"] == (-44.0, 190.0)
    assert ranges["emg_raw_b"] == (-0.0039, 0.0039) and plans["emg_raw_b"].step < 1.2e-7
    assert ranges["gain_b"] == (0.0, 20.0) and ranges["i_h"] == (0.0, 1.0)
    assert ranges["gain_t"][0] < 25.0 < ranges["gain_t"][1]
    edf = read_edf(export_edf(rec))
    emg = edf.get_signal("EMG biceps").data
    assert np.abs(emg - rec.column("emg_raw_b")).max() <= plans["emg_raw_b"].max_error * 1.001
    assert np.all(edf.get_signal("Gain biceps").data == 10.0)
    assert np.abs(edf.get_signal("Intention").data).max() < 1e-9  # its physical minimum
    assert [a for a in edf.annotations if a.text.startswith("Intention: non-finite")]
    (plan,) = plan_edf(rec, ["theta_deg"])
    edf = read_edf(export_edf(rec, channels=["theta_deg", "force_cuff_n"]))
    assert edf.labels == ("Elbow angle", "force_cuff_n")
    got = edf.get_signal("Elbow angle").data
    assert np.abs(got - rec.column("theta_deg")).max() <= plan.max_error * (1 + 1e-6)
    assert edf.duration == 2.0 and not [a for a in edf.annotations if "no data" in a.text]
    with pytest.raises(ValueError, match="no channel 'nope'"):
        export_edf(rec, channels=["nope"])
    with pytest.raises(ValueError, match="time axis"):
        plan_edf(rec, ["t"])


def _event(t: float, kind: str, data: dict, user_id: int | None = None) -> RecordedEvent:
    return RecordedEvent(t, datetime(2025, 3, 4, 9, 30, 16, tzinfo=UTC), kind, data, user_id)
