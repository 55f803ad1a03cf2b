"""`exotune db backup` / `exotune db restore` on the embedded SQLite database: a consistent
copy while writes go on, the restore round trip, and every bad backup refused with the
database left exactly as it was."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text
from srvkit import API, PASSWORD, TestClient, make_settings

from server.app import create_app
from server.bootstrap import bootstrap
from server.cli import main
from server.core import backup as bk
from server.core.db import make_engine
from server.core.migrate import head, upgrade

ROOT = Path(__file__).resolve().parents[2]
BATCH = 40  # rows per writer transaction


@pytest.fixture
def data_dir(tmp_path: Path, sqlite_template: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The embedded default's data directory, its database migrated (no rows)."""
    d = tmp_path / "data"
    d.mkdir()
    shutil.copyfile(sqlite_template, d / "exotune.db")
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(d))
    return d


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def digest(db: Path) -> dict[str, str | None]:
    """The bytes of the database and of its WAL, if any: what "unchanged" means (an empty
    WAL is no WAL: opening the database to read it makes one)."""
    out: dict[str, str | None] = {}
    for suffix in ("", "-wal"):
        path = Path(f"{db}{suffix}")
        data = path.read_bytes() if path.exists() else b""
        out[suffix] = hashlib.sha256(data).hexdigest() if data else None
    return out


def seed(db: Path) -> None:
    """An admin, the demo patient and its profile, as a first start makes them."""
    engine = make_engine(f"sqlite:///{db}")
    try:
        app = create_app(make_settings(f"sqlite:///{db}", admin_email="ops@clinic.example",
                                       admin_password=PASSWORD), migrate=False)
        bootstrap(app.state.sessions, app.state.settings)
        app.state.engine.dispose()
    finally:
        engine.dispose()


def rows(db: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [tuple(r) for r in conn.execute(sql)]
    finally:
        conn.close()


# -- backup -------------------------------------------------------------------------------


def test_backup_while_writes_go_on_is_a_consistent_openable_copy(data_dir, tmp_path, capsys,
                                                                 monkeypatch) -> None:
    db = data_dir / "exotune.db"
    engine = make_engine(f"sqlite:///{db}")  # the server's kind of engine: WAL, pooled
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE load (batch INTEGER NOT NULL, i INTEGER NOT NULL, "
                          "pad BLOB NOT NULL)"))
        conn.execute(text("CREATE TABLE load_total (n INTEGER NOT NULL)"))
        conn.execute(text("INSERT INTO load_total VALUES (0)"))
        # Some volume, so that one copy takes long enough for writes to land during it.
        conn.execute(text("CREATE TABLE ballast (b BLOB)"))
        for _ in range(40):
            conn.execute(text("INSERT INTO ballast VALUES (randomblob(500000))"))
    commits = [0]
    stop = threading.Event()
    failures: list[BaseException] = []

    def writer() -> None:
        # Each transaction adds BATCH rows of one batch and the running total: a copy that
        # is not one snapshot shows a partial batch or a total that disagrees.
        batch = 0
        try:
            while not stop.is_set():
                batch += 1
                with engine.begin() as conn:
                    conn.execute(text(
                        "INSERT INTO load WITH RECURSIVE s(i) AS (SELECT 1 UNION ALL SELECT "
                        "i + 1 FROM s WHERE i < :n) SELECT :b, i, randomblob(200) FROM s"),
                        {"b": batch, "n": BATCH})
                    conn.execute(text("UPDATE load_total SET n = n + :n"), {"n": BATCH})
                commits[0] += 1
        except BaseException as exc:  # reported by the test below
            failures.append(exc)

    during: list[int] = []  # the writer's commits while each copy was being made
    copy = bk._copy

    def timed_copy(src, target):
        start = commits[0]
        try:
            return copy(src, target)
        finally:
            during.append(commits[0] - start)

    monkeypatch.setattr(bk, "_copy", timed_copy)
    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    copies = []
    try:
        deadline = time.monotonic() + 10
        while commits[0] < 5:
            assert time.monotonic() < deadline, "the writer made no progress"
            time.sleep(0.01)
        for k in range(3):
            before = commits[0]
            dest = tmp_path / f"copy{k}.db"
            code, out, err = run(capsys, "db", "backup", str(dest))
            assert code == 0, err
            assert str(dest) in out and f"revision {head()}" in out
            copies.append((dest, before, commits[0]))
    finally:
        stop.set()
        thread.join(10)
        engine.dispose()
    assert not failures, failures
    assert len(during) == 3 and sum(during) > 0, \
        f"no write landed while a copy was made ({during}): the test proves nothing"
    for dest, before, after in copies:
        assert not Path(f"{dest}-wal").exists()  # one self-contained file
        assert rows(dest, "PRAGMA integrity_check") == [("ok",)]
        assert rows(dest, "PRAGMA journal_mode") == [("delete",)]
        (total,), = rows(dest, "SELECT n FROM load_total")
        sizes = rows(dest, "SELECT batch, count(*) FROM load GROUP BY batch ORDER BY batch")
        assert total == sum(n for _, n in sizes)
        assert all(n == BATCH for _, n in sizes)
        assert [b for b, _ in sizes] == list(range(1, len(sizes) + 1))  # no batch missing
        assert before <= len(sizes) <= after + 1
        # and it is a database the server opens as it is
        copy_engine = make_engine(f"sqlite:///{dest}")
        try:
            with copy_engine.connect() as conn:
                assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() \
                    == head()
        finally:
            copy_engine.dispose()


def test_backup_refuses_an_existing_file_unless_forced(data_dir, tmp_path, capsys) -> None:
    dest = tmp_path / "b.db"
    dest.write_bytes(b"precious")
    code, _, err = run(capsys, "db", "backup", str(dest))
    assert code == 2 and "exists" in err and "--force" in err
    assert dest.read_bytes() == b"precious"
    code, _, err = run(capsys, "db", "backup", str(dest), "--force")
    assert code == 0, err
    assert rows(dest, "SELECT version_num FROM alembic_version") == [(head(),)]
    assert not list(tmp_path.glob(".*.tmp"))


def test_backup_of_a_missing_database_or_into_a_missing_directory(tmp_path, capsys,
                                                                  monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "empty"))
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "b.db"))
    assert code == 2 and "there is no database at" in err
    assert not (tmp_path / "empty" / "exotune.db").exists()  # and it made none
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path))
    (tmp_path / "exotune.db").write_bytes(b"")
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "no" / "dir" / "b.db"))
    assert code == 2 and "does not exist" in err


@pytest.mark.parametrize("command", ["backup", "restore"])
def test_postgresql_is_pointed_at_pg_dump(command, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATABASE_URL",
                       "postgresql+psycopg://exotune:hunter2hunter2@db.invalid:5432/exotune")
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", "k" * 40)
    code, _, err = run(capsys, "db", command, str(tmp_path / "b.db"))
    assert code == 2 and "pg_dump" in err and "hunter2" not in err
    assert not (tmp_path / "b.db").exists()


# -- restore ------------------------------------------------------------------------------


def test_restore_round_trip(data_dir, tmp_path, capsys) -> None:
    db = data_dir / "exotune.db"
    seed(db)
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "good.db"))
    assert code == 0, err
    saved = rows(db, "SELECT id, email, role FROM users ORDER BY id")
    # after the backup: another account, then the restore takes it away again
    os.environ["NEW_PASSWORD"] = "another long password"
    try:
        code, _, err = run(capsys, "user", "create", "--email", "late@clinic.example",
                           "--role", "viewer", "--password-env", "NEW_PASSWORD")
    finally:
        del os.environ["NEW_PASSWORD"]
    assert code == 0, err
    changed = rows(db, "SELECT id, email, role FROM users ORDER BY id")
    assert len(changed) == len(saved) + 1

    code, out, err = run(capsys, "db", "restore", str(tmp_path / "good.db"))
    assert code == 0, err
    assert f"revision {head()}" in out
    assert rows(db, "SELECT id, email, role FROM users ORDER BY id") == saved
    kept = sorted(data_dir.glob("exotune.db.before-restore-*"))
    assert len(kept) == 1 and str(kept[0]) in out
    assert rows(kept[0], "SELECT id, email, role FROM users ORDER BY id") == changed
    assert not Path(f"{db}-wal").exists() or Path(f"{db}-wal").stat().st_size == 0
    assert not list(data_dir.glob(".*.tmp"))
    assert (tmp_path / "good.db").exists()  # the backup is left as it was
    # the server works on it: ready, and the restored admin logs in
    app = create_app(make_settings(f"sqlite:///{db}"), migrate=False)
    try:
        with TestClient(app) as client:
            assert client.get("/readyz").json() == {"status": "ready"}
            r = client.post(f"{API}/auth/login", data={"username": "ops@clinic.example",
                                                       "password": PASSWORD})
            assert r.status_code == 200, r.text
    finally:
        app.state.engine.dispose()


def test_restore_of_an_older_revision_says_it_will_be_migrated(data_dir, tmp_path,
                                                               capsys) -> None:
    old = tmp_path / "old.db"
    engine = make_engine(f"sqlite:///{old}")
    upgrade(engine, "0001")
    engine.dispose()
    code, out, err = run(capsys, "db", "restore", str(old))
    assert code == 0, err
    assert "revision 0001" in out and "migrates" in out
    assert rows(data_dir / "exotune.db", "SELECT version_num FROM alembic_version") == [
        ("0001",)]


def test_restore_into_an_empty_data_directory(tmp_path, data_dir, capsys,
                                              monkeypatch) -> None:
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "good.db"))
    assert code == 0, err
    fresh = tmp_path / "new-machine"
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(fresh))
    code, out, err = run(capsys, "db", "restore", str(tmp_path / "good.db"))
    assert code == 0, err
    assert "kept" not in out
    assert rows(fresh / "exotune.db", "SELECT version_num FROM alembic_version") == [(head(),)]


def _foreign(path: Path) -> None:
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE recipes (name TEXT)")
    conn.execute("INSERT INTO recipes VALUES ('bread')")
    conn.commit()
    conn.close()


def _corrupt(good: Path, path: Path) -> None:
    data = bytearray(good.read_bytes())
    page = int.from_bytes(data[16:18], "big") or 65536
    # keep the header page, overwrite the b-tree pages after it
    for offset in range(page, len(data), page):
        data[offset:offset + page // 2] = os.urandom(page // 2)
    path.write_bytes(bytes(data))


def _unknown_revision(good: Path, path: Path) -> None:
    shutil.copyfile(good, path)
    conn = sqlite3.connect(path)
    conn.execute("UPDATE alembic_version SET version_num = '9999'")
    conn.commit()
    conn.close()


def _no_revision_table(good: Path, path: Path) -> None:
    shutil.copyfile(good, path)
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE alembic_version")
    conn.commit()
    conn.close()


BAD = {
    "missing": (lambda good, p: None, "no such file"),
    "a directory": (lambda good, p: p.mkdir(), "is not a file"),
    "empty": (lambda good, p: p.write_bytes(b""), "is not an SQLite database"),
    "text": (lambda good, p: p.write_text("id,email\n1,a@b.c\n"), "is not an SQLite database"),
    "truncated": (lambda good, p: p.write_bytes(good.read_bytes()[:3000]), "corrupt|readable"),
    "corrupt": (_corrupt, "corrupt|readable"),
    "foreign": (lambda good, p: _foreign(p), "not an exotune one"),
    "unknown revision": (_unknown_revision, "'9999', which this exotune does not know"),
    "no revision table": (_no_revision_table, "not an exotune one.*alembic_version"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_backup_is_refused_and_the_database_is_untouched(kind, data_dir, tmp_path,
                                                               capsys) -> None:
    db = data_dir / "exotune.db"
    seed(db)
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "good.db"))
    assert code == 0, err
    make, message = BAD[kind]
    bad = tmp_path / "bad.db"
    make(tmp_path / "good.db", bad)
    users = rows(db, "SELECT id, email FROM users")
    before, listing = digest(db), sorted(p.name for p in data_dir.iterdir())

    code, out, err = run(capsys, "db", "restore", str(bad))
    assert code == 2, out
    assert err.startswith("error: ") and len(err.splitlines()) == 1
    assert re.search(message, err), err
    assert digest(db) == before
    assert sorted(p.name for p in data_dir.iterdir()) == listing  # no kept copy, no temp file
    assert rows(db, "SELECT id, email FROM users") == users


def test_restore_refuses_while_another_process_has_the_database_open(data_dir, tmp_path,
                                                                     capsys) -> None:
    db = data_dir / "exotune.db"
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "good.db"))
    assert code == 0, err
    # An idle connection that has read once, as a pooled one of a server's
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sqlite3, sys, time\n"
         f"c = sqlite3.connect({str(db)!r}); c.execute('PRAGMA journal_mode=WAL')\n"
         "c.execute('SELECT count(*) FROM users').fetchall(); print('open', flush=True)\n"
         "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "open"
        before = digest(db)
        code, _, err = run(capsys, "db", "restore", str(tmp_path / "good.db"))
        assert code == 2 and "open in another process" in err
        assert digest(db) == before
        assert not list(data_dir.glob("exotune.db.before-restore-*"))
    finally:
        holder.kill()
        holder.wait(10)
    code, _, err = run(capsys, "db", "restore", str(tmp_path / "good.db"))
    assert code == 0, err


def test_serve_and_restore_exclude_each_other(data_dir, tmp_path, capsys) -> None:
    db = data_dir / "exotune.db"
    code, _, err = run(capsys, "db", "backup", str(tmp_path / "good.db"))
    assert code == 0, err
    with bk.serving(db):  # what `exotune serve` holds while it runs
        before = digest(db)
        code, _, err = run(capsys, "db", "restore", str(tmp_path / "good.db"))
        assert code == 2 and "exotune serve" in err
        assert digest(db) == before
        code, _, err = run(capsys, "db", "backup", str(tmp_path / "online.db"))
        assert code == 0, err  # a backup is fine while it serves
    with bk._file_lock(db, exclusive=True):  # a restore in progress
        code, _, err = run(capsys, "serve", "--port", "1")
        assert code == 2 and "being restored" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_running_server_is_backed_up_online_and_not_restored_under(data_dir, tmp_path,
                                                                     capsys) -> None:
    """The real thing: `exotune serve` on the embedded database in another process."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env.update(EXOTUNE_DATA_DIR=str(data_dir), EXOTUNE_HOST="127.0.0.1",
               EXOTUNE_PORT=str(port), EXOTUNE_ADMIN_EMAIL="ops@clinic.example",
               EXOTUNE_ADMIN_PASSWORD=PASSWORD, PYTHONUNBUFFERED="1")
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], env=env, cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    db = data_dir / "exotune.db"
    try:
        deadline = time.monotonic() + 90
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as http:
            while True:
                assert proc.poll() is None, (tmp_path / "serve.log").read_text()
                assert time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
                try:
                    if http.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            token = http.post(f"{API}/auth/login", data={
                "username": "ops@clinic.example", "password": PASSWORD}).json()["access_token"]
            code, _, err = run(capsys, "db", "backup", str(tmp_path / "online.db"))
            assert code == 0, err
            r = http.post(f"{API}/care-teams", headers={"Authorization": f"Bearer {token}"},
                          json={"name": "after the backup"})
            before = digest(db)
            code, _, err = run(capsys, "db", "restore", str(tmp_path / "online.db"))
            assert code == 2 and "exotune serve" in err
            assert digest(db) == before
            assert http.get("/readyz").status_code == 200
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()
    teams = rows(tmp_path / "online.db", "SELECT name FROM care_teams")
    assert ("Demo clinic",) in teams and ("after the backup",) not in teams
    assert r.status_code in (200, 201), r.text
    code, _, err = run(capsys, "db", "restore", str(tmp_path / "online.db"))
    assert code == 0, err  # once it has stopped
    assert ("after the backup",) not in rows(db, "SELECT name FROM care_teams")
