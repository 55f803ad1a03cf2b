"""Fixtures of the reliability suite: a clean environment, the database backends (SQLite and,
with EXOTUNE_TEST_POSTGRES_URL, PostgreSQL: a schema of its own per test), real
`exotune serve` processes that are always killed at the end, and proxies in front of
PostgreSQL.

Generic on purpose: the fault, crash and load tests and the bad-input tests share them.
Helpers that tests import live in ``relkit`` (this directory)."""

from __future__ import annotations

import os
import secrets
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import relkit
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from server.core.db import make_engine
from server.core.migrate import upgrade

# The server tests' helpers (srvkit: a seeded world, settings, tokens) are reused, not
# copied; pytest puts tests/server on sys.path only when it collects that directory.
SERVER_TESTS = str(Path(__file__).resolve().parents[1] / "server")
if SERVER_TESTS not in sys.path:
    sys.path.append(SERVER_TESTS)

PG_URL = os.environ.get(relkit.PG_ENV, "").strip()
BACKENDS = [
    "sqlite",
    pytest.param("postgresql", marks=pytest.mark.skipif(
        not PG_URL, reason=f"{relkit.PG_ENV} is not set (scripts/ci_postgres.sh prints one)")),
]


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No EXOTUNE_* setting of the caller's shell reaches a test or its servers, and the
    default data directory is a temporary one."""
    for name in list(os.environ):
        if name.startswith("EXOTUNE_") and name != relkit.PG_ENV:
            monkeypatch.delenv(name)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


def _with_schema(url: str, schema: str) -> str:
    u = make_url(url).update_query_dict({"options": f"-csearch_path={schema}"})
    return u.render_as_string(hide_password=False)


@pytest.fixture
def pg_schema() -> Iterator[Callable[[], str]]:
    """pg_schema() -> the URL of a new, empty PostgreSQL schema (dropped at the end)."""
    if not PG_URL:
        pytest.skip(f"{relkit.PG_ENV} is not set")
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    made: list[str] = []

    def new() -> str:
        schema = f"rel{os.getpid()}_{secrets.token_hex(4)}"
        with admin.connect() as conn:
            conn.execute(text(f"CREATE SCHEMA {schema}"))
        made.append(schema)
        return _with_schema(PG_URL, schema)

    try:
        yield new
    finally:
        with admin.connect() as conn:
            for schema in made:
                conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        admin.dispose()


@pytest.fixture
def database(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    """A migrated database with no rows, this test's alone: a SQLite file, or a PostgreSQL
    schema."""
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'reliability.db'}"
    else:
        url = request.getfixturevalue("pg_schema")()
    engine = make_engine(url)
    try:
        upgrade(engine)
    finally:
        engine.dispose()
    return url


@pytest.fixture
def db_engine(database: str) -> Iterator[Any]:
    """An engine on ``database`` for the test's own reads (disposed at the end)."""
    engine = make_engine(database)
    yield engine
    engine.dispose()


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[..., relkit.Serve]]:
    """serve(database_url=None, **env) -> a started `exotune serve` on 127.0.0.1 (the
    embedded SQLite default without a URL); every one is killed at the end."""
    made: list[relkit.Serve] = []

    def start(database_url: str | None = None, **env: str) -> relkit.Serve:
        extra = dict(env)
        if database_url is not None:
            extra.update(EXOTUNE_DATABASE_URL=database_url, EXOTUNE_SECRET_KEY=relkit.SECRET)
        s = relkit.Serve(tmp_path / f"serve{len(made)}", extra)
        made.append(s)
        s.start()
        return s

    yield start
    for s in made:
        s.kill9()


@pytest.fixture
def tcp_proxy() -> Iterator[Callable[[int], relkit.TcpProxy]]:
    """tcp_proxy(port) -> a TcpProxy on 127.0.0.1 to that local port (closed at the end)."""
    made: list[relkit.TcpProxy] = []

    def make(port: int) -> relkit.TcpProxy:
        p = relkit.TcpProxy(port)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def proxied(url: str, port: int) -> str:
    """``url`` with its host and port replaced by a proxy's on 127.0.0.1."""
    return make_url(url).set(host=relkit.LOOPBACK, port=port).render_as_string(
        hide_password=False)


@pytest.fixture
def via_proxy(tcp_proxy: Callable[[int], relkit.TcpProxy]) -> Callable[
        [str], tuple[str, relkit.TcpProxy]]:
    """via_proxy(postgres_url) -> (the same URL through a new TcpProxy, the proxy)."""
    def make(url: str) -> tuple[str, relkit.TcpProxy]:
        u = make_url(url)
        assert u.host in ("127.0.0.1", "localhost"), "the proxy forwards to this machine only"
        p = tcp_proxy(u.port or 5432)
        return proxied(url, p.port), p
    return make

