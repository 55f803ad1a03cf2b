"""The database: declarative base with a naming convention, engine and sessions."""

from __future__ import annotations

import logging
import os
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse
from sqlalchemy import DateTime, MetaData, create_engine, event
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import Connection, Dialect, Engine, make_url
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

log = logging.getLogger(__name__)

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp that always comes back timezone-aware in UTC (SQLite keeps no zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("timestamps must be timezone-aware")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None,
                             dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


#: Statements that take SQLite's write lock, by their first word (a ``WITH ... INSERT`` would
#: be missed and merely wait the slow way, in SQLite's busy handler; this code sends none).
_WRITE = re.compile(r"\s*(?:INSERT|UPDATE|DELETE|REPLACE|CREATE|DROP|ALTER)\b", re.IGNORECASE)
#: One in-process writer lock per SQLite file, shared by every engine on it in this process.
_write_locks: dict[str, threading.Lock] = {}
_write_locks_guard = threading.Lock()
#: As long as a connection waits for the SQLite lock (busy_timeout, below) before "database is
#: locked".
SQLITE_LOCK_TIMEOUT_S = 30.0


def _write_lock(path: str) -> threading.Lock:
    key = os.path.realpath(path)
    with _write_locks_guard:
        return _write_locks.setdefault(key, threading.Lock())


def _serialised_connection(lock: threading.Lock) -> type[sqlite3.Connection]:
    """A sqlite3 connection class whose writes wait on ``lock`` in this process.

    SQLite allows one writer per file. A second writer in WAL mode gets SQLITE_BUSY and its
    busy handler sleeps and polls (1, 2, 5, ... up to 100 ms between tries), so under a steady
    stream of saves a waiting writer sleeps far longer than the holder needs and latency goes
    to seconds. Taking an in-process lock first, from the first write statement to the commit
    or rollback -- exactly the span SQLite holds its own write lock -- queues this process's
    writers on a lock that wakes the next one at once. SQLite's locking still decides
    correctness (and still guards against other processes); this only removes the polling."""

    class Cursor(sqlite3.Cursor):
        connection: Connection

        def execute(self, sql: str, parameters: Any = (), /) -> Cursor:
            self.connection._before(sql)
            try:
                return super().execute(sql, parameters)
            finally:
                self.connection._after()

        def executemany(self, sql: str, seq_of_parameters: Any, /) -> Cursor:
            self.connection._before(sql)
            try:
                return super().executemany(sql, seq_of_parameters)
            finally:
                self.connection._after()

    class Connection(sqlite3.Connection):
        _holds = False

        def cursor(self, factory: Any = Cursor) -> Any:
            return super().cursor(factory)

        # The shortcuts make a plain cursor in C; route them through ours.
        def execute(self, sql: str, parameters: Any = (), /) -> Cursor:
            return self.cursor().execute(sql, parameters)

        def executemany(self, sql: str, seq_of_parameters: Any, /) -> Cursor:
            return self.cursor().executemany(sql, seq_of_parameters)

        def _before(self, sql: str) -> None:
            if not self._holds and _WRITE.match(sql):
                if not lock.acquire(timeout=SQLITE_LOCK_TIMEOUT_S):
                    raise sqlite3.OperationalError("database is locked")
                self._holds = True

        def _after(self) -> None:
            # A statement outside a transaction (DDL, or a failed write) ends its own.
            if self._holds and not self.in_transaction:
                self._release()

        def _release(self) -> None:
            self._holds = False
            lock.release()

        def commit(self) -> None:
            try:
                super().commit()
            finally:
                self._after()

        def rollback(self) -> None:
            try:
                super().rollback()
            finally:
                self._after()

        def close(self) -> None:
            try:
                super().close()
            finally:
                if self._holds:
                    self._release()

    return Connection


#: A pooled PostgreSQL connection idle for longer than this is pinged before use.
PING_AFTER_IDLE_S = 5.0
#: Seconds a new PostgreSQL connection may take (libpq's connect_timeout) unless the URL says.
PG_CONNECT_TIMEOUT_S = 5


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        database = make_url(url).database
        connect_args: dict[str, Any] = {"check_same_thread": False,
                                        "timeout": SQLITE_LOCK_TIMEOUT_S}
        if database and database != ":memory:" and not database.startswith("file:"):
            connect_args["factory"] = _serialised_connection(_write_lock(database))
        engine = create_engine(url, connect_args=connect_args)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    # No pool_pre_ping: it costs a round trip on every checkout (a GET is one query). A
    # connection that has just been in use is alive, and when one dies under load SQLAlchemy
    # invalidates the whole pool on the first disconnect error; the ping is kept for
    # connections that sat idle, where a database restart would otherwise fail the first
    # request after it.
    # A database that does not answer (a dropped network, a host that is down) would leave a
    # new connection waiting for ever, and the request with it: give up after a while (503).
    connect_args = {} if "connect_timeout" in make_url(url).query else {
        "connect_timeout": PG_CONNECT_TIMEOUT_S}
    engine = create_engine(url, pool_size=10, max_overflow=20, connect_args=connect_args)

    @event.listens_for(engine, "checkin")
    def _idle_from(_dbapi_conn, record) -> None:  # noqa: ANN001
        record.info["idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _ping_if_idle(dbapi_conn, record, _proxy) -> None:  # noqa: ANN001
        since = record.info.get("idle_since")
        if since is None or time.monotonic() - since < PING_AFTER_IDLE_S:
            return
        try:
            engine.dialect.do_ping(dbapi_conn)
            dbapi_conn.rollback()  # the ping's SELECT opened a transaction
        except Exception as exc:  # any failure: let the pool reconnect
            raise DisconnectionError(f"idle connection failed its ping: {exc}") from exc

    return engine


def read_connection(engine: Engine) -> Connection:
    """A connection for reads that need no transaction (use it in a ``with``).

    On PostgreSQL in autocommit: the driver would otherwise send BEGIN before the query and
    the pool a ROLLBACK after it, two more round trips for a request that is one SELECT (a
    single statement reads one consistent snapshot on its own). SQLite's driver runs a
    SELECT outside a transaction anyway."""
    conn = engine.connect()
    if engine.dialect.name == "postgresql":
        conn.execution_options(isolation_level="AUTOCOMMIT")
    return conn


class DbSession(Session):
    """A Session whose ``close`` does not fail when its connection has died.

    Closing a session that began a transaction sends a ROLLBACK; on a connection the
    database dropped that raises, although nothing is left to undo and SQLAlchemy has
    already given the connection up. Raised from a request's teardown, after its response
    was sent, it broke the client's keep-alive connection; raised from a ``with`` block, it
    hid the error that ended it."""

    def close(self) -> None:
        try:
            super().close()
        except UNAVAILABLE as exc:
            log.warning("closed a database session whose connection had failed: %s",
                        unavailable_reason(exc))


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False, class_=DbSession)


def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    with factory() as session:
        yield session


# --- the database is away --------------------------------------------------------------------

#: Errors that say the database cannot serve now (unreachable, its connection broke, its disk
#: is full or it is locked, the pool has no connection to give) rather than that it refused
#: this request's data; the same request may succeed later.
UNAVAILABLE: tuple[type[Exception], ...] = (
    sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.TimeoutError, DisconnectionError)
#: Seconds a client is asked to wait before trying again.
RETRY_AFTER_S = 2


def unavailable_reason(exc: BaseException) -> str:
    """What an UNAVAILABLE error means, in a few words (never its SQL or parameters)."""
    text = str(getattr(exc, "orig", None) or "").lower()
    if "disk is full" in text or "no space" in text or "quota" in text:
        return "the database cannot write: its disk is full"
    if "readonly" in text or "read-only" in text:
        return "the database cannot write: its storage is read-only"
    if "locked" in text or "busy" in text:
        return "the database is busy"
    if isinstance(exc, sa_exc.TimeoutError):
        return "no database connection became free in time"
    return "the database is unavailable"


#: How long a write that had to wait for the database is retried (``write_later``).
WRITE_RETRY_S = 600.0


def write_later(sessions: Callable[[], Session], what: str, write: Callable[[Session], Any],
                retry_s: float = WRITE_RETRY_S) -> threading.Thread:
    """Retry ``write(db)`` and its commit on a thread of its own, with backoff, while the
    database is unavailable (UNAVAILABLE), for up to ``retry_s``: for what happened while it
    was away and must still be recorded (an e-stop, a fault, a session's end). Another error,
    or a server that stops meanwhile, loses it, logged with ``what``."""
    def run() -> None:
        delay, give_up = 0.1, time.monotonic() + retry_s
        while True:
            try:
                with sessions() as db:
                    write(db)
                    db.commit()
                return
            except UNAVAILABLE as exc:
                if time.monotonic() > give_up:
                    log.error("%s not written: the database stayed away (%s)", what,
                              unavailable_reason(exc))
                    return
            except Exception:
                log.exception("%s not written", what)
                return
            time.sleep(delay)
            delay = min(2 * delay, 5.0)
    thread = threading.Thread(target=run, name="write-later", daemon=True)
    thread.start()
    return thread


async def database_unavailable(request: Request, exc: Exception) -> JSONResponse:
    """An UNAVAILABLE error as 503 with a problem body and Retry-After, not a 500 with a
    traceback; logged in one line (the driver's message only: the SQL and its parameters may
    hold a patient's data)."""
    reason = unavailable_reason(exc)
    orig = getattr(exc, "orig", None) or exc
    first = (str(orig).strip().splitlines() or [""])[0][:200]
    log.warning("%s %s: %s (%s: %s)", request.method, request.url.path, reason,
                type(orig).__name__, first)
    return JSONResponse({"detail": f"{reason}; the request may not have been carried out: "
                                   f"try again in a few seconds"},
                        status_code=503, headers={"Retry-After": str(RETRY_AFTER_S)})
