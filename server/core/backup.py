"""Online backup and checked, atomic restore of an SQLite database (`exotune db backup|restore`)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import secrets
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from urllib.parse import quote

from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

#: The first 16 bytes of every SQLite 3 database file.
SQLITE_HEADER = b"SQLite format 3\x00"
#: Tables every exotune database has had since its first revision.
EXOTUNE_TABLES = frozenset({"alembic_version", "users", "care_teams", "patients"})
#: How many of integrity_check's messages an error quotes.
QUOTED_PROBLEMS = 3


class BackupError(ValueError):
    """A backup or restore that was refused or failed; the database is as it was."""


@dataclass(frozen=True)
class BackupResult:
    path: Path
    revision: str | None
    size: int


@dataclass(frozen=True)
class RestoreResult:
    revision: str
    kept: Path | None  # the database that was replaced, under its new name


def sqlite_path(url: str) -> Path:
    """The database file of an SQLite URL; a clear refusal for any other database."""
    try:
        u = make_url(url)
    except ArgumentError:
        raise BackupError("the database URL is not a valid SQLAlchemy URL") from None
    if u.get_backend_name() != "sqlite":
        raise BackupError(
            f"exotune db backup/restore copy the embedded SQLite database; this one is "
            f"{u.get_backend_name()} on {u.host or 'localhost'}: back it up with pg_dump and "
            "restore it with pg_restore/psql (README, \"Deploy with docker compose\")")
    if not u.database or u.database == ":memory:" or u.database.startswith("file:"):
        raise BackupError("an in-memory SQLite database has no file to back up or restore")
    return Path(u.database)


def lock_path(db: Path) -> Path:
    """The lock file beside the database: `exotune serve` holds it shared, a restore
    exclusively (the database file itself is replaced by a restore, so it cannot be it)."""
    return db.with_name(db.name + ".lock")


@contextlib.contextmanager
def _file_lock(db: Path, exclusive: bool) -> Iterator[None]:
    path = lock_path(db)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BackupError(
                f"{db} is in use: a running `exotune serve` (or a backup) holds it; stop "
                "it first"
                if exclusive else f"{db} is being restored right now (try again after it)"
            ) from None
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def serving(db: Path) -> Iterator[None]:
    """Held by `exotune serve` for its whole run, so that a restore refuses meanwhile
    (shared: servers do not exclude each other)."""
    with _shared_lock(db):
        yield


@contextlib.contextmanager
def _shared_lock(db: Path) -> Iterator[None]:
    with contextlib.ExitStack() as stack:
        # A read-only data directory: no lock file, and nothing can restore there either.
        with contextlib.suppress(OSError):
            stack.enter_context(_file_lock(db, exclusive=False))
        yield


def _connect(path: Path, mode: str, timeout: float = 30.0) -> sqlite3.Connection:
    # A URI so that "ro"/"rw" never creates a missing file (plain connect() would).
    return sqlite3.connect(f"file:{quote(str(path))}?mode={mode}", uri=True, timeout=timeout,
                           isolation_level=None)


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _revision(conn: sqlite3.Connection) -> str | None:
    try:
        row = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError:
        return None
    return row[0] if row else None


def _copy(src: sqlite3.Connection, target: Path) -> sqlite3.Connection:
    """An SQLite online backup of ``src`` into the new file ``target``, left as one
    self-contained file (rollback journal, no WAL); returns the open copy."""
    dst = sqlite3.connect(target, isolation_level=None)
    try:
        # pages=-1: the whole database in one step, inside one read transaction of the source:
        # a consistent snapshot, while the server's writers go on (WAL readers never block
        # them). In several steps, every write in between would restart the copy.
        src.backup(dst, pages=-1)
        dst.execute("PRAGMA journal_mode=DELETE")
    except BaseException:
        dst.close()
        raise
    return dst


def backup(db: Path, dest: Path, *, overwrite: bool = False) -> BackupResult:
    """Copy the database at ``db`` to ``dest`` while it may be in use, checked and atomic
    (a temporary file beside ``dest``, fsync, rename)."""
    if not db.is_file():
        raise BackupError(f"there is no database at {db}")
    dest = dest.absolute()
    if dest.exists() and dest.resolve() == db.resolve():
        raise BackupError("the backup would overwrite the database itself")
    if dest.exists() and not overwrite:
        raise BackupError(f"{dest} exists (pass --force to replace it)")
    if not dest.parent.is_dir():
        raise BackupError(f"the directory {dest.parent} does not exist")
    tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}.tmp")
    with _shared_lock(db):
        try:
            src = _connect(db, "rw")
            try:
                copy = _copy(src, tmp)
            except sqlite3.DatabaseError as exc:
                raise BackupError(f"could not read {db}: {exc}") from None
            finally:
                src.close()
            try:
                problems = [r[0] for r in copy.execute("PRAGMA quick_check").fetchall()]
                revision = _revision(copy)
            finally:
                copy.close()
            if problems != ["ok"]:
                raise BackupError(f"the copy of {db} fails SQLite's check (the database may "
                                  f"be damaged): {'; '.join(problems[:QUOTED_PROBLEMS])}")
            _fsync(tmp)
            os.replace(tmp, dest)
            _fsync(dest.parent, directory=True)
        finally:
            tmp.unlink(missing_ok=True)
    return BackupResult(dest, revision, dest.stat().st_size)


def known_revisions() -> set[str]:
    from alembic.script import ScriptDirectory

    from server.core.migrate import config

    return {s.revision for s in ScriptDirectory.from_config(config("sqlite://")).walk_revisions()}


def check_backup(path: Path) -> str:
    """The revision of the exotune database in ``path`` (opened read-write: pass a private
    copy), or a BackupError saying why it is not one."""
    try:
        conn = _connect(path, "rw")
    except sqlite3.DatabaseError as exc:
        raise BackupError(f"cannot open the backup as SQLite: {exc}") from None
    try:
        try:
            problems = [r[0] for r in conn.execute("PRAGMA integrity_check").fetchall()]
            tables = {r[0] for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as exc:
            raise BackupError(f"the backup is corrupt: {exc}") from None
        if problems != ["ok"]:
            raise BackupError("the backup is corrupt (SQLite integrity_check: "
                              f"{'; '.join(problems[:QUOTED_PROBLEMS])})")
        missing = EXOTUNE_TABLES - tables
        if missing:
            raise BackupError("the backup is an SQLite database but not an exotune one (no "
                              f"{', '.join(sorted(missing))} table)")
        revision = _revision(conn)
    finally:
        conn.close()
    if revision is None:
        raise BackupError("the backup is an exotune database without a migration revision")
    if revision not in known_revisions():
        raise BackupError(f"the backup is at migration revision {revision!r}, which this "
                          "exotune does not know (made by a newer version?)")
    return revision


@contextlib.contextmanager
def _sole_user(db: Path) -> Iterator[sqlite3.Connection | None]:
    """Exclusive SQLite access to ``db`` for the restore, refused while another connection
    has it open; None when there is no readable database there to protect.

    In WAL mode (exotune's) every open connection holds a shared lock on the file, idle or
    not, so an exclusive lock fails while any process has the database open; with
    locking_mode=EXCLUSIVE the lock is kept until this connection closes, and no new
    connection gets in meanwhile."""
    if not db.exists():
        yield None
        return
    try:
        conn = _connect(db, "rw", timeout=0.0)
    except sqlite3.DatabaseError:
        yield None  # not openable at all: it is replaced (and kept) as it is
        return
    try:
        try:
            conn.execute("PRAGMA locking_mode=EXCLUSIVE")
            conn.execute("BEGIN EXCLUSIVE")
            conn.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                raise BackupError(f"{db} is open in another process (a running server?): "
                                  "stop it, then restore") from None
            conn.close()
            conn = None
        except sqlite3.DatabaseError:  # damaged: nothing in it to checkpoint
            conn.close()
            conn = None
        if conn is not None:
            # Out of WAL mode: its log is checkpointed into the file and deleted, so the file
            # kept is complete on its own, and no -wal of the old database is left to be
            # replayed onto the new one.
            mode = conn.execute("PRAGMA journal_mode=DELETE").fetchone()[0]
            if mode != "delete":
                raise BackupError(f"could not checkpoint {db} (journal mode stays {mode})")
        yield conn
    finally:
        if conn is not None:
            conn.close()


def restore(src: Path, db: Path) -> RestoreResult:
    """Replace the database at ``db`` with the checked backup ``src``; the old file is kept
    beside it as ``<name>.before-restore-<UTC time>``. Refused, leaving ``db`` as it was,
    for a file that is missing, not SQLite, corrupt, not exotune's or at an unknown
    revision, and while a server uses ``db``."""
    if not src.exists():
        raise BackupError(f"{src}: no such file")
    if not src.is_file():
        raise BackupError(f"{src} is not a file")
    with src.open("rb") as fh:
        if fh.read(len(SQLITE_HEADER)) != SQLITE_HEADER:
            raise BackupError(f"{src} is not an SQLite database")
    if db.exists() and src.resolve() == db.resolve():
        raise BackupError("the backup is the database itself")
    db.parent.mkdir(parents=True, exist_ok=True)
    tmp = db.with_name(f".{db.name}.restore-{secrets.token_hex(4)}.tmp")
    with _file_lock(db, exclusive=True):
        try:
            # The check runs on a private copy, so the backup file is never written to and
            # what was checked is exactly what goes in.
            try:
                source = _connect(src, "ro")
                try:
                    _copy(source, tmp).close()
                finally:
                    source.close()
            except sqlite3.DatabaseError as exc:
                raise BackupError(f"{src} is not a readable SQLite database: {exc}") from None
            revision = check_backup(tmp)
            _fsync(tmp)
            with _sole_user(db) as checkpointed:
                kept = None
                if db.exists():
                    kept = db.with_name(
                        f"{db.name}.before-restore-{datetime.now(UTC):%Y%m%dT%H%M%S%fZ}")
                    try:  # a second name for the old file: no copy, and never a moment
                        os.link(db, kept)  # without a database at the path
                    except OSError:
                        kept.unlink(missing_ok=True)
                        os.rename(db, kept)
                    for suffix in ("-wal", "-shm"):
                        side = Path(f"{db}{suffix}")
                        if not side.exists():
                            continue
                        if checkpointed is not None:  # the index of a log now gone
                            side.unlink()
                        else:  # beside a damaged database: kept with it, as they were
                            os.replace(side, Path(f"{kept}{suffix}"))
                os.replace(tmp, db)
                _fsync(db.parent, directory=True)
        finally:
            tmp.unlink(missing_ok=True)
    return RestoreResult(revision, kept)
