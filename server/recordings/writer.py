"""Recording a session as it runs: 1-second float32 chunks and events, written off the loop."""

from __future__ import annotations

import atexit
import json
import logging
import math
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import exc as sa_exc
from sqlalchemy import insert, select
from sqlalchemy.orm import Session

from server.recordings.models import RecordingChunk, SessionEvent

log = logging.getLogger(__name__)

#: Payload layout of every chunk: little-endian float32, row-major (samples, channels).
PAYLOAD_DTYPE = np.dtype("<f4")
#: Kind of the event the writer adds when it had to drop chunks.
GAP_EVENT = "recording_gap"
MAX_KIND = 32  # SessionEvent.kind and RecordingChunk.stream are String(32)
# Errors worth retrying: the database is away or busy (SQLite's "database is locked" is an
# OperationalError), not refusing this data. Anything else (a missing session row, a
# duplicate seq from a second writer) fails every later chunk the same way.
_TRANSIENT = (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.TimeoutError)


class RecordingWriteError(RuntimeError):
    """Writing the recording to the database failed (the cause is ``__cause__``)."""


class RecordingDataLost(RecordingWriteError):
    """Recorded data will never reach the database (dropped or abandoned)."""


@dataclass(frozen=True)
class Chunk:
    """One chunk: ``data`` is float32 (samples, channels); ``t0`` the first sample's ``t``."""

    seq: int
    t0: float
    data: np.ndarray


class Chunker:
    """Cuts a stream of rows into chunks of exactly ``samples_per_chunk`` rows, whatever the
    lengths of the pieces it is given; the partial last chunk comes out of :meth:`cut`."""

    def __init__(self, n_channels: int, samples_per_chunk: int, t_col: int) -> None:
        if n_channels < 1 or samples_per_chunk < 1 or not 0 <= t_col < n_channels:
            raise ValueError(f"bad chunker shape: {n_channels} channels, "
                             f"{samples_per_chunk} samples per chunk, t column {t_col}")
        self.n_channels = n_channels
        self.samples_per_chunk = samples_per_chunk
        self.t_col = t_col
        self.next_seq = 0
        self._buf = np.empty((samples_per_chunk, n_channels), dtype=PAYLOAD_DTYPE)
        self._fill = 0
        self._t0 = 0.0

    @property
    def buffered(self) -> int:
        """Rows held in memory, not yet in a chunk."""
        return self._fill

    def push(self, rows: np.ndarray) -> list[Chunk]:
        """Buffer ``rows`` (k, n_channels) and return the chunks they completed (oldest
        first). The caller has checked the shape."""
        out: list[Chunk] = []
        n = rows.shape[0]
        i = 0
        per = self.samples_per_chunk
        while i < n:
            if self._fill == 0:
                # t0 from the float64 input: the float32 payload's t loses sub-ms precision
                # after ~2 h of device time.
                self._t0 = float(rows[i, self.t_col])
            take = min(n - i, per - self._fill)
            self._buf[self._fill:self._fill + take] = rows[i:i + take]
            self._fill += take
            i += take
            if self._fill == per:
                out.append(self._emit(self._buf))
                self._buf = np.empty((per, self.n_channels), dtype=PAYLOAD_DTYPE)
        return out

    def cut(self) -> Chunk | None:
        """The buffered rows as a (short) chunk, or None when nothing is buffered."""
        if self._fill == 0:
            return None
        return self._emit(self._buf[:self._fill].copy())

    def _emit(self, data: np.ndarray) -> Chunk:
        chunk = Chunk(self.next_seq, self._t0, data)
        self.next_seq += 1
        self._fill = 0
        return chunk


@dataclass(frozen=True)
class WriterStats:
    """Counters of one writer; ``*_dropped`` above zero means data is missing."""

    samples_appended: int
    chunks_written: int
    samples_written: int
    events_written: int
    chunks_dropped: int
    samples_dropped: int
    events_dropped: int
    pending_chunks: int
    pending_events: int
    peak_pending_chunks: int
    failures: int  # failed database attempts (each retried or, if fatal, ending the writing)
    writer_cpu_s: float  # CPU time the writer thread spent writing
    failing: bool = False  # the last attempt failed and is being retried (the database away)
    fatal: bool = False  # the writing ended for good


@dataclass
class _EventItem:
    t: float
    at: datetime
    kind: str
    data: str
    user_id: int | None


@dataclass
class _Gap:
    first_seq: int
    last_seq: int
    t0: float
    samples: int


class _State:
    """What the device loop side and the writer thread share (never the writer object
    itself, so dropping the writer lets its finalizer run)."""

    def __init__(self, stream: str, max_chunks: int, max_events: int,
                 on_error: Callable[[RecordingWriteError], None] | None) -> None:
        self.stream = stream
        self.cond = threading.Condition()
        # append / event / flush / close callers; re-entrant so on_error may call event()
        self.producer = threading.RLock()
        self.items: deque[Chunk | _EventItem] = deque()
        self.max_chunks = max_chunks
        self.max_events = max_events
        self.on_error = on_error
        self.enqueued = 0  # items ever queued; ``resolved`` counts those written or lost
        self.resolved = 0
        self.pending_chunks = 0
        self.pending_events = 0
        self.peak_pending = 0
        self.stopping = False
        self.abandon = False
        self.fatal = False
        self.finished = False
        self.gap: _Gap | None = None
        self.error: RecordingWriteError | None = None
        self.samples_appended = 0
        self.chunks_written = 0
        self.samples_written = 0
        self.events_written = 0
        self.chunks_dropped = 0
        self.samples_dropped = 0
        self.events_dropped = 0
        self.failures = 0
        self.failing = False
        self.cpu_s = 0.0
        self.chunker: Chunker | None = None
        self.thread: threading.Thread | None = None

    def report(self, error: RecordingWriteError) -> None:
        """Record and pass on an error; a failing callback is logged, never raised."""
        if self.error is None:
            self.error = error
        log.error("%s", error, exc_info=error.__cause__ or error)
        if self.on_error is not None:
            try:
                self.on_error(error)
            except Exception:
                log.exception("recording on_error callback failed")

    def stats(self) -> WriterStats:
        with self.cond:
            return WriterStats(self.samples_appended, self.chunks_written, self.samples_written,
                               self.events_written, self.chunks_dropped, self.samples_dropped,
                               self.events_dropped, self.pending_chunks, self.pending_events,
                               self.peak_pending, self.failures, self.cpu_s, self.failing,
                               self.fatal)


# Writers alive in this process: at interpreter exit their queues are written out (the
# threads are daemons, so exit would otherwise cut them off mid-queue).
_LIVE: set[_State] = set()
_EXIT_JOIN_S = 10.0


def _finish(state: _State, join_s: float) -> None:
    """Queue the partial chunk and stop the thread once its queue is written (used when the
    writer is dropped without close, and at interpreter exit)."""
    got = state.producer.acquire(timeout=1.0)
    try:
        if not state.finished:
            state.finished = True
            if state.chunker is not None:
                partial = state.chunker.cut()
                if partial is not None:
                    _enqueue_chunk(state, partial)
            _close_gap(state)
            with state.cond:
                state.stopping = True
                state.cond.notify_all()
    finally:
        if got:
            state.producer.release()
    thread = state.thread
    if join_s > 0 and thread is not None and thread is not threading.current_thread():
        thread.join(join_s)


@atexit.register
def _finish_all_at_exit() -> None:
    for state in list(_LIVE):
        _finish(state, _EXIT_JOIN_S)


def _enqueue_chunk(state: _State, chunk: Chunk) -> None:
    lost: RecordingDataLost | None = None
    with state.cond:
        if state.fatal or state.abandon or state.pending_chunks >= state.max_chunks:
            n = chunk.data.shape[0]
            state.chunks_dropped += 1
            state.samples_dropped += n
            if state.gap is None:
                state.gap = _Gap(chunk.seq, chunk.seq, chunk.t0, n)
                why = ("the writer has failed" if state.fatal or state.abandon else
                       f"{state.pending_chunks} chunks are already waiting for the database")
                lost = RecordingDataLost(f"recording chunk {chunk.seq} (t0={chunk.t0:.3f} s) "
                                         f"dropped: {why}")
            else:
                state.gap.last_seq = chunk.seq
                state.gap.samples += n
        else:
            if state.gap is not None:
                _queue_gap_locked(state)
            state.items.append(chunk)
            state.pending_chunks += 1
            state.peak_pending = max(state.peak_pending, state.pending_chunks)
            state.enqueued += 1
            state.cond.notify()
    if lost is not None:
        state.report(lost)


def _queue_gap_locked(state: _State) -> None:
    """Queue the event describing the open gap (outside the event bound: there is at most one
    per run of dropped chunks)."""
    gap = state.gap
    assert gap is not None
    state.gap = None
    data = {"stream": state.stream, "first_seq": gap.first_seq, "last_seq": gap.last_seq,
            "samples": gap.samples, "reason": "database too slow: queue full"}
    state.items.append(_EventItem(gap.t0, datetime.now(UTC), GAP_EVENT,
                                  json.dumps(data, sort_keys=True), None))
    state.pending_events += 1
    state.enqueued += 1
    state.cond.notify()


def _close_gap(state: _State) -> None:
    with state.cond:
        if state.gap is not None and not state.fatal:
            _queue_gap_locked(state)


class RecordingWriter:
    """Records one stream of a device session.

    ``append`` and ``event`` are for the device loop: they only copy into memory, never wait
    for the database and never raise for database trouble. Full 1-second chunks
    (``rate_hz`` samples, little-endian float32, row-major) and events go to a background
    thread that commits each chunk in its own transaction, so a crash loses at most the
    partial second in memory (plus what the database has not yet committed). ``flush`` and
    ``close`` wait for that thread; they are for starting/stopping code.

    When the database is so slow that ``max_pending_s`` seconds of chunks are waiting, new
    chunks are dropped rather than blocking the loop or growing without bound. A drop is never
    silent: it is reported to ``on_error`` at once, counted in :attr:`stats`, its sequence
    numbers stay unused (a hole the reader reports), and a ``recording_gap`` event naming them
    is written once the database keeps up; ``flush`` and ``close`` then return False.
    Failures the database may recover from (connection lost, busy) are retried with backoff
    (up to ``retry_max_s`` apart); any other (the session row is missing, a second writer
    took the seq) ends the writing, and everything after it is counted as dropped.

    ``on_error`` gets a :class:`RecordingWriteError` from the writer thread when the database
    fails (once per run of failures) and a :class:`RecordingDataLost` when data is lost (from
    the thread calling ``append`` for a drop); it must be quick. The first error stays in
    :attr:`error`. A writer dropped without ``close`` (or left open at interpreter exit)
    still writes what it holds.
    """

    def __init__(self, sessionmaker: Callable[[], Session], session_id: int,
                 channels: Sequence[str], rate_hz: float, stream: str = "device", *,
                 max_pending_s: float = 30.0, max_pending_events: int = 10_000,
                 on_error: Callable[[RecordingWriteError], None] | None = None,
                 retry_max_s: float = 2.0) -> None:
        if isinstance(session_id, bool) or not isinstance(session_id, int) or session_id < 1:
            raise ValueError(f"session_id must be a positive integer, got {session_id!r}")
        names = tuple(channels)
        if not names or not all(isinstance(c, str) and c for c in names):
            raise ValueError(f"channels must be non-empty names, got {names!r}")
        if len(set(names)) != len(names):
            dup = sorted({c for c in names if names.count(c) > 1})
            raise ValueError(f"channels must be unique; repeated: {dup}")
        if "t" not in names:
            raise ValueError("channels must include 't' (device time, s): each chunk's t0 is "
                             "its first sample's t")
        rate = float(rate_hz)
        if not (math.isfinite(rate) and rate >= 1 and rate.is_integer()):
            raise ValueError("rate_hz must be a whole number of samples per second >= 1 "
                             f"(1-second chunks of rate_hz samples each), got {rate_hz!r}")
        if not isinstance(stream, str) or not 0 < len(stream) <= MAX_KIND \
                or not stream.isprintable():
            raise ValueError(f"stream must be a name of 1 to {MAX_KIND} characters, "
                             f"got {stream!r}")
        if not (math.isfinite(max_pending_s) and max_pending_s >= 1):
            raise ValueError(f"max_pending_s must be at least 1 s, got {max_pending_s!r}")
        if max_pending_events < 1:
            raise ValueError(f"max_pending_events must be >= 1, got {max_pending_events!r}")
        if not (math.isfinite(retry_max_s) and retry_max_s > 0):
            raise ValueError(f"retry_max_s must be positive, got {retry_max_s!r}")
        self.session_id = session_id
        self.channels = names
        self.rate_hz = rate
        self.stream = stream
        self.samples_per_chunk = int(rate)
        self._t_col = names.index("t")
        self._state = state = _State(stream, max(1, math.ceil(max_pending_s)),
                                     max_pending_events, on_error)
        state.chunker = Chunker(len(names), self.samples_per_chunk, self._t_col)
        self._closed = False
        self._complete: bool | None = None
        state.thread = threading.Thread(
            target=_run, args=(state, sessionmaker, session_id, stream, len(names),
                               retry_max_s),
            name=f"recording-{session_id}-{stream}", daemon=True)
        _LIVE.add(state)
        state.thread.start()
        self._finalizer = weakref.finalize(self, _finish, state, 0.0)
        self._finalizer.atexit = False  # _finish_all_at_exit covers exit, with a join

    # --- the device loop ---------------------------------------------------------------------

    def append(self, rows: np.ndarray) -> None:
        """Record ``rows`` (k, len(channels)), k >= 0, real numbers (stored as float32).
        Raises ValueError for rows of the wrong shape or type, or a non-finite ``t``."""
        a = np.asarray(rows)
        if a.ndim != 2 or a.shape[1] != len(self.channels):
            raise ValueError(f"rows must have shape (k, {len(self.channels)}) for channels "
                             f"{self.channels[:3]}..., got {a.shape}")
        if a.dtype.kind not in "fiu":
            raise ValueError(f"rows must be real numbers, got dtype {a.dtype}")
        if a.shape[0] == 0:
            return
        t = a[:, self._t_col]
        if not np.isfinite(t).all():
            bad = int(np.flatnonzero(~np.isfinite(t))[0])
            raise ValueError(f"row {bad} has a non-finite t ({t[bad]!r}): device time must be "
                             "finite")
        state = self._state
        with state.producer:
            self._check_open()
            chunker = state.chunker
            assert chunker is not None
            chunks = chunker.push(a)
            state.samples_appended += a.shape[0]  # only ever written under state.producer
            for chunk in chunks:
                _enqueue_chunk(state, chunk)

    def event(self, kind: str, t: float, data: dict[str, Any] | None = None,
              user_id: int | None = None) -> None:
        """Record a session event at device time ``t`` (its wall-clock time is now).
        ``data`` must be JSON-serialisable; raises ValueError otherwise."""
        if not isinstance(kind, str) or not 0 < len(kind) <= MAX_KIND \
                or not kind.isprintable():
            raise ValueError(f"event kind must be a printable name of 1 to {MAX_KIND} "
                             f"characters, got {kind!r}")
        if isinstance(t, bool) or not isinstance(t, int | float | np.floating | np.integer) \
                or not math.isfinite(t):
            raise ValueError(f"event t must be a finite device time in s, got {t!r}")
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ValueError(f"event data must be a dict, got {type(data).__name__}")
        try:
            text = json.dumps(data, sort_keys=True, allow_nan=False, default=_numpy_json)
        except (TypeError, ValueError) as e:
            raise ValueError(f"event data for {kind!r} is not JSON-serialisable: {e}") from None
        if user_id is not None and (isinstance(user_id, bool) or not isinstance(user_id, int)):
            raise ValueError(f"user_id must be an integer or None, got {user_id!r}")
        item = _EventItem(float(t), datetime.now(UTC), kind, text, user_id)
        state = self._state
        lost: RecordingDataLost | None = None
        with state.producer:
            self._check_open()
            with state.cond:
                if state.fatal or state.pending_events >= state.max_events:
                    state.events_dropped += 1
                    lost = RecordingDataLost(
                        f"session event {kind!r} at t={item.t:.3f} s dropped: "
                        + ("the writer has failed" if state.fatal else
                           f"{state.pending_events} events are already waiting"))
                else:
                    state.items.append(item)
                    state.pending_events += 1
                    state.enqueued += 1
                    state.cond.notify()
        if lost is not None:
            state.report(lost)

    # --- starting / stopping code ------------------------------------------------------------

    def flush(self, timeout: float | None = 30.0) -> bool:
        """Write the buffered rows as a (short) chunk and wait until everything recorded so
        far is committed. True when it all is in the database; False when something was lost
        or ``timeout`` passed first (see :attr:`error` and :attr:`stats`)."""
        state = self._state
        with state.producer:
            self._check_open()
            chunker = state.chunker
            assert chunker is not None
            partial = chunker.cut()
            if partial is not None:
                _enqueue_chunk(state, partial)
            _close_gap(state)
        return self._wait(timeout)

    def close(self, timeout: float | None = 30.0) -> bool:
        """Flush, then stop the writer thread. Idempotent: later calls return the first
        result. Anything not written within ``timeout`` is abandoned and reported as lost."""
        if self._closed:
            assert self._complete is not None
            return self._complete
        deadline = None if timeout is None else time.monotonic() + timeout
        complete = self.flush(timeout)
        state = self._state
        with state.producer:
            self._closed = True
            state.finished = True
            self._finalizer.detach()
            with state.cond:
                state.stopping = True
                state.cond.notify_all()
        thread = state.thread
        assert thread is not None
        thread.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        if thread.is_alive():
            with state.cond:
                state.abandon = True
                state.cond.notify_all()
                lost_chunks, lost_events = state.pending_chunks, state.pending_events
            state.report(RecordingDataLost(
                f"recording of session {self.session_id} closed with {lost_chunks} chunks and "
                f"{lost_events} events not written (the database did not answer in time)"))
            complete = False
        with state.cond:
            complete = complete and not state.fatal and state.chunks_dropped == 0 \
                and state.events_dropped == 0 and state.pending_chunks == 0
        self._complete = complete
        return complete

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- state -------------------------------------------------------------------------------

    @property
    def error(self) -> RecordingWriteError | None:
        """The first error the writer met (None while all is well)."""
        return self._state.error

    @property
    def stats(self) -> WriterStats:
        return self._state.stats()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the recording writer of session {self.session_id} "
                               f"(stream {self.stream!r}) is closed")

    def _wait(self, timeout: float | None) -> bool:
        state = self._state
        with state.cond:
            target = state.enqueued
            ok = state.cond.wait_for(lambda: state.resolved >= target or state.abandon,
                                     timeout)
            return bool(ok) and not state.fatal and state.chunks_dropped == 0 \
                and state.events_dropped == 0 and state.resolved >= target


def _numpy_json(value: object) -> object:
    """numpy scalars and arrays in event data, as the plain numbers they hold."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


# --- the writer thread ---------------------------------------------------------------------


def _run(state: _State, sessions: Callable[[], Session], session_id: int, stream: str,
         n_channels: int, retry_max_s: float) -> None:
    backoff = 0.05
    failing = False
    try:
        while True:
            with state.cond:
                state.cond.wait_for(lambda: bool(state.items) or state.stopping)
                if state.abandon or not state.items:
                    return
                first = state.items[0]
                if isinstance(first, Chunk):
                    batch: list[Chunk | _EventItem] = [first]
                else:  # every event waiting at the front, in one transaction
                    batch = []
                    for item in state.items:
                        if not isinstance(item, _EventItem):
                            break
                        batch.append(item)
            started = time.thread_time()
            try:
                # After a failure the batch may have been committed all the same (the
                # connection broke after the database took the COMMIT): the retry skips what
                # is stored, instead of failing for good on a duplicate seq.
                _write(sessions, session_id, stream, n_channels, batch, verify=failing)
            except Exception as e:
                with state.cond:
                    state.failures += 1
                    state.cpu_s += time.thread_time() - started
                if not isinstance(e, _TRANSIENT):
                    _fail(state, session_id, e)
                    return
                if not failing:
                    failing = True
                    with state.cond:
                        state.failing = True
                    err = RecordingWriteError(
                        f"writing the recording of session {session_id} failed; retrying "
                        f"(chunks wait in memory, up to {state.max_chunks} s): {_reason(e)}")
                    err.__cause__ = e
                    state.report(err)
                with state.cond:
                    state.cond.wait_for(lambda: state.abandon, backoff)
                    if state.abandon:
                        return
                backoff = min(backoff * 2, retry_max_s)
                continue
            if failing:
                failing = False
                log.warning("recording of session %d: the database answers again", session_id)
            backoff = 0.05
            with state.cond:
                state.failing = False
                state.cpu_s += time.thread_time() - started
                for item in batch:
                    state.items.popleft()
                    state.resolved += 1
                    if isinstance(item, Chunk):
                        state.pending_chunks -= 1
                        state.chunks_written += 1
                        state.samples_written += item.data.shape[0]
                    else:
                        state.pending_events -= 1
                        state.events_written += 1
                state.cond.notify_all()
    finally:
        _LIVE.discard(state)
        with state.cond:
            state.cond.notify_all()


def _write(sessions: Callable[[], Session], session_id: int, stream: str, n_channels: int,
           batch: list[Chunk | _EventItem], verify: bool = False) -> None:
    """Insert ``batch`` in one transaction. ``verify``: first leave out what an earlier try
    stored already (a chunk with this seq and the same payload; an event with the same time,
    kind and data); a different chunk under this seq still fails as a duplicate."""
    with sessions() as db:
        for item in batch:
            if verify and _stored(db, session_id, stream, item):
                continue
            if isinstance(item, Chunk):
                db.execute(insert(RecordingChunk).values(
                    session_id=session_id, stream=stream, seq=item.seq, t0=item.t0,
                    samples=item.data.shape[0], channels=n_channels,
                    payload=item.data.astype(PAYLOAD_DTYPE, copy=False).tobytes()))
            else:
                db.execute(insert(SessionEvent).values(
                    session_id=session_id, t=item.t, at=item.at, kind=item.kind,
                    data=item.data, user_id=item.user_id))
        db.commit()


def _reason(e: Exception) -> str:
    """The database's own message, without the SQL and parameters SQLAlchemy adds (a
    chunk's payload among them)."""
    orig = getattr(e, "orig", None)
    return str(orig).strip() if orig is not None else str(e)


def _stored(db: Session, session_id: int, stream: str, item: Chunk | _EventItem) -> bool:
    if isinstance(item, Chunk):
        payload = db.scalar(select(RecordingChunk.payload).where(
            RecordingChunk.session_id == session_id, RecordingChunk.stream == stream,
            RecordingChunk.seq == item.seq))
        return payload is not None and bytes(payload) == item.data.astype(
            PAYLOAD_DTYPE, copy=False).tobytes()
    return db.scalar(select(SessionEvent.id).where(
        SessionEvent.session_id == session_id, SessionEvent.kind == item.kind,
        SessionEvent.t == item.t, SessionEvent.at == item.at,
        SessionEvent.data == item.data).limit(1)) is not None


def _fail(state: _State, session_id: int, e: Exception) -> None:
    """A fatal database error: nothing more can be written; count what is lost."""
    with state.cond:
        state.fatal = True
        lost_chunks = lost_events = 0
        while state.items:
            item = state.items.popleft()
            state.resolved += 1
            if isinstance(item, Chunk):
                lost_chunks += 1
                state.pending_chunks -= 1
                state.chunks_dropped += 1
                state.samples_dropped += item.data.shape[0]
            else:
                lost_events += 1
                state.pending_events -= 1
                state.events_dropped += 1
        state.cond.notify_all()
    err = RecordingDataLost(f"writing the recording of session {session_id} failed for good "
                            f"({lost_chunks} chunks and {lost_events} events lost, later ones "
                            f"will be dropped): {_reason(e)}")
    err.__cause__ = e
    state.report(err)
