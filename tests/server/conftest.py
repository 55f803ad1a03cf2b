"""Fixtures for the server tests: every database test runs on SQLite and on PostgreSQL.

PostgreSQL comes from EXOTUNE_TEST_POSTGRES_URL (``scripts/ci_postgres.sh`` prints one); without
it the PostgreSQL parameter is skipped. The schema is migrated once per run and backend, and
each backend has one app for the run (see Shared); before each test its database is emptied:

* SQLite: the database file is replaced by a copy of a migrated template (the audit and
  version triggers refuse DELETE; a file, not :memory:, so concurrent requests use real
  separate connections);
* PostgreSQL: one schema per run (``search_path`` in the URL) in the given database, its rows
  deleted and ids restarted per test, the schema dropped at the end.

Tests that need other settings (small login limits) make their own app with ``make_app``;
migration tests get a database with no tables from ``empty_db_url``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import srvkit
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from server.app import LoginLimits, create_app
from server.core.db import make_engine
from server.core.migrate import upgrade
from server.core.ratelimit import SlidingWindow

PG_ENV = "EXOTUNE_TEST_POSTGRES_URL"
#: Tables whose rows the database itself refuses to update or delete.
PROTECTED = ("audit_log", "profile_versions", "recording_chunks", "session_events")
PG_URL = os.environ.get(PG_ENV, "").strip()
BACKENDS = [
    "sqlite",
    pytest.param("postgresql", marks=pytest.mark.skipif(
        not PG_URL, reason=f"{PG_ENV} is not set (export the URL scripts/ci_postgres.sh "
                           "prints to run these tests on PostgreSQL too)")),
]


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No EXOTUNE_* setting from the caller's shell leaks into a test, and the default data
    directory is a temporary one."""
    for name in list(os.environ):
        if name.startswith("EXOTUNE_") and name != PG_ENV:
            monkeypatch.delenv(name)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))


def _with_schema(url: str, schema: str) -> str:
    u = make_url(url).update_query_dict({"options": f"-csearch_path={schema}"})
    return u.render_as_string(hide_password=False)


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("template") / "head.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    for suffix in ("-wal", "-shm"):
        assert not Path(f"{path}{suffix}").exists() or Path(f"{path}{suffix}").stat().st_size == 0
    return path


class PgSchemas:
    """Schemas of this run in the test database; all dropped at the end of the run."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.admin = create_engine(url, isolation_level="AUTOCOMMIT")
        self.prefix = f"t{os.getpid()}_{secrets.token_hex(3)}"
        self.made: list[str] = []
        self._engines: dict[str, Any] = {}

    def new(self, name: str) -> str:
        schema = f"{self.prefix}_{name}"
        with self.admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
            conn.execute(text(f"CREATE SCHEMA {schema}"))
        self.made.append(schema)
        return _with_schema(self.url, schema)

    def empty(self, url: str) -> None:
        """Delete every row and restart the ids. The insert-only triggers are switched off
        and on again inside the one transaction, so no other session ever sees them off
        (7x faster than TRUNCATE, which makes new files for every table and index)."""
        engine = self._engines.get(url)
        if engine is None:
            engine = self._engines[url] = create_engine(url)
        with engine.begin() as conn:
            conn.execute(text("SET LOCAL lock_timeout = '20s'"))
            for table in PROTECTED:
                conn.execute(text(f"ALTER TABLE {table} DISABLE TRIGGER USER"))
            for table in reversed(srvkit.TABLES):
                conn.execute(text(f"DELETE FROM {table}"))
            for table in PROTECTED:
                conn.execute(text(f"ALTER TABLE {table} ENABLE TRIGGER USER"))
            for table in srvkit.TABLES:
                if table != "care_team_members":
                    conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                      "1, false)"))

    def drop(self, url: str) -> None:
        schema = make_url(url).query["options"].split("=", 1)[1]
        with self.admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        self.made.remove(schema)

    def close(self) -> None:
        for engine in self._engines.values():
            engine.dispose()
        with self.admin.connect() as conn:
            for schema in self.made:
                conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        self.admin.dispose()


@pytest.fixture(scope="session")
def pg_schemas() -> Iterator[PgSchemas]:
    if not PG_URL:
        pytest.skip(f"{PG_ENV} is not set")
    schemas = PgSchemas(PG_URL)
    try:
        yield schemas
    finally:
        schemas.close()


@pytest.fixture(scope="session")
def pg_head(pg_schemas: PgSchemas) -> str:
    url = pg_schemas.new("head")
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    return url


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


class Shared:
    """One app per backend for the whole run, on one database that every test empties first.

    FastAPI builds the routes of included routers lazily, per app, on the first request
    (~40 ms); an app per test would spend a third of the run on that.
    """

    def __init__(self, directory: Path) -> None:
        self.sqlite = directory / "shared.db"
        self.apps: dict[str, Any] = {}

    def reset_sqlite(self, template: Path) -> str:
        app = self.apps.get("sqlite")
        if app is not None:
            app.state.engine.dispose()
        for suffix in ("", "-wal", "-shm"):  # unlink, not overwrite: a straggling connection
            Path(f"{self.sqlite}{suffix}").unlink(missing_ok=True)  # keeps the old file
        shutil.copyfile(template, self.sqlite)
        return f"sqlite:///{self.sqlite}"

    def app(self, backend: str, url: str) -> Any:
        app = self.apps.get(backend)
        if app is None:
            app = self.apps[backend] = create_app(srvkit.make_settings(url), migrate=False)
        assert str(app.state.settings.url) == url
        # a fresh app's in-memory state: the login counters
        s = app.state.settings
        app.state.login_limits = LoginLimits(
            SlidingWindow(s.login_max_failures_per_account, s.login_window_s),
            SlidingWindow(s.login_max_attempts_per_address, 60.0))
        return app

    def close(self) -> None:
        for app in self.apps.values():
            app.state.engine.dispose()


@pytest.fixture(scope="session")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Shared]:
    s = Shared(tmp_path_factory.mktemp("shared"))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def db_url(backend: str, request: pytest.FixtureRequest, shared: Shared) -> str:
    """A database at the latest migration with no rows: this test's alone."""
    if backend == "sqlite":
        return shared.reset_sqlite(request.getfixturevalue("sqlite_template"))
    url = request.getfixturevalue("pg_head")
    request.getfixturevalue("pg_schemas").empty(url)
    return url


@pytest.fixture
def empty_db_url(backend: str, request: pytest.FixtureRequest,
                 tmp_path: Path) -> Iterator[str]:
    """A database with no tables at all (no migration run), private to this test."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'empty.db'}"
        return
    schemas: PgSchemas = request.getfixturevalue("pg_schemas")
    url = schemas.new(f"e{secrets.token_hex(3)}")
    try:
        yield url
    finally:
        schemas.drop(url)


@pytest.fixture
def make_app(db_url: str) -> Iterator[Callable[..., Any]]:
    """make_app(**settings overrides) -> an app on this test's database (engines disposed at
    the end)."""
    apps = []

    def make(url: str | None = None, **overrides: Any) -> Any:
        app = create_app(srvkit.make_settings(url or db_url, **overrides), migrate=False)
        apps.append(app)
        return app

    yield make
    for app in apps:
        app.state.session_manager.shutdown()
        app.state.engine.dispose()


@pytest.fixture
def app(backend: str, db_url: str, shared: Shared) -> Iterator[Any]:
    """The app on this test's database (shared by the tests of one backend); the sessions a
    test leaves running end with it."""
    app = shared.app(backend, db_url)
    yield app
    app.state.session_manager.shutdown()


@pytest.fixture
def client(app: Any) -> Iterator[srvkit.TestClient]:
    with srvkit.TestClient(app) as c:
        yield c


@pytest.fixture
def raw_client(app: Any) -> Iterator[srvkit.TestClient]:
    """A client that sees a server error as the 500 a real client gets."""
    with srvkit.TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.fixture
def world(app: Any) -> srvkit.World:
    return srvkit.seed(app.state.sessions, app.state.settings)


@pytest.fixture
def engine(app: Any) -> Any:
    return app.state.engine


# pytest imports every conftest.py outside a package as the module "conftest", replacing the
# one before it in sys.modules; the tests in tests/ import helpers from tests/conftest.py with
# `from conftest import ...`, so give that name back to it after each conftest registers
# (this one, and any collected after it, e.g. another directory's beside this one). The hook
# is historic: on registration it is first replayed for every plugin registered before, the
# root conftest included. It runs after pytest has finished importing the file.
ROOT_CONFTEST = Path(__file__).resolve().parents[1] / "conftest.py"
_root: list[object] = []


def pytest_plugin_registered(plugin: object) -> None:
    if not _root and Path(getattr(plugin, "__file__", "") or "").resolve() == ROOT_CONFTEST:
        _root.append(plugin)
    if _root and sys.modules.get("conftest") is not _root[0]:
        sys.modules["conftest"] = _root[0]  # type: ignore[assignment]
