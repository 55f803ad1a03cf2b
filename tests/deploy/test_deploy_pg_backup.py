"""The README's PostgreSQL backup and restore (pg_dump --format=custom, then pg_restore
--clean --if-exists --single-transaction) on the real PostgreSQL: an exotune database comes
back as it was dumped, its insert-only triggers included, and the server is ready on it.

One schema of the test database stands for the compose database (the commands add --schema
so that nothing else in it is touched)."""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import warnings
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError

from server.app import create_app
from server.bootstrap import bootstrap
from server.core.config import Settings
from server.core.migrate import upgrade

with warnings.catch_warnings():
    # Starlette warns at import that its TestClient will move to httpx2; not ours to fix.
    warnings.filterwarnings("ignore", message=".*starlette.testclient.*")
    from fastapi.testclient import TestClient

PG_URL = os.environ.get("EXOTUNE_TEST_POSTGRES_URL", "").strip()
needs_pg = pytest.mark.skipif(
    not PG_URL or not shutil.which("pg_dump") or not shutil.which("pg_restore"),
    reason="needs EXOTUNE_TEST_POSTGRES_URL and the PostgreSQL client tools")


def pg(tool: str, *args: str) -> subprocess.CompletedProcess[bytes]:
    u = make_url(PG_URL)
    env = {**os.environ, "PGPASSWORD": u.password or "", "PGHOST": u.host or "127.0.0.1",
           "PGPORT": str(u.port or 5432), "PGUSER": u.username or "", "PGDATABASE": u.database}
    r = subprocess.run([tool, *args], env=env, capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr.decode()
    return r


@pytest.fixture
def schema() -> str:
    name = f"deploy_pgb_{os.getpid()}_{secrets.token_hex(3)}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE SCHEMA {name}"))
    try:
        yield name
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {name} CASCADE"))
        admin.dispose()


def url_for(schema: str) -> str:
    u = make_url(PG_URL).update_query_dict({"options": f"-csearch_path={schema}"})
    return u.render_as_string(hide_password=False)


def snapshot(engine) -> dict[str, list[tuple]]:
    with engine.connect() as conn:
        return {t: [tuple(r) for r in conn.execute(text(f"SELECT * FROM {t} ORDER BY id"))]
                for t in ("users", "care_teams", "patients", "profile_versions", "audit_log")}


@needs_pg
def test_pg_dump_and_pg_restore_bring_the_database_back(schema, tmp_path) -> None:
    url = url_for(schema)
    settings = Settings(database_url=url, secret_key=secrets.token_urlsafe(40),
                        admin_email="ops@clinic.example", admin_password="a long password")
    app = create_app(settings, migrate=False)
    engine = app.state.engine
    try:
        upgrade(engine)
        bootstrap(app.state.sessions, settings)  # an admin, the demo patient, its profile
        dumped = snapshot(engine)
        assert dumped["profile_versions"] and dumped["audit_log"]

        dump = tmp_path / "exotune.dump"
        dump.write_bytes(pg("pg_dump", "--format=custom", f"--schema={schema}").stdout)

        # after the backup: a new team, and a changed account
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO care_teams (name, created_at) "
                              "VALUES ('after the backup', now())"))
            conn.execute(text("UPDATE users SET full_name = 'changed'"))
        assert snapshot(engine) != dumped
        engine.dispose()  # the app is stopped for the restore (README)

        pg("pg_restore", "--clean", "--if-exists", "--single-transaction", "--no-owner",
           f"--dbname={make_url(PG_URL).database}", str(dump))

        assert snapshot(engine) == dumped
        with engine.connect() as conn:
            # the insert-only rule came back with it
            with pytest.raises(DBAPIError):
                conn.execute(text("UPDATE audit_log SET reason = 'rewritten'"))
            conn.rollback()
            # and the ids go on after the restored rows
            new = conn.execute(text("INSERT INTO care_teams (name, created_at) VALUES "
                                    "('next', now()) RETURNING id")).scalar()
            assert new > max(r[0] for r in dumped["care_teams"])
            conn.rollback()
    finally:
        engine.dispose()
    # the server on the restored database: ready, and the restored admin logs in
    app = create_app(settings, migrate=False)
    try:
        with TestClient(app) as client:
            assert client.get("/readyz").json() == {"status": "ready"}
            r = client.post("/api/v1/auth/login", data={"username": "ops@clinic.example",
                                                        "password": "a long password"})
            assert r.status_code == 200, r.text
    finally:
        app.state.engine.dispose()


def test_the_readme_gives_the_commands_tested_here() -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme.split("## Deploy with docker compose", 1)[1].split("\n## ", 1)[0]
    commands = section.replace("\\\n", " ")
    (dump,) = [line for line in commands.splitlines() if " pg_dump " in line]
    assert "docker compose exec -T db pg_dump" in dump and "--format=custom" in dump
    (restore,) = [line for line in commands.splitlines() if " pg_restore " in line]
    for flag in ("--clean", "--if-exists", "--single-transaction", "--no-owner"):
        assert flag in restore
    assert "docker compose stop app" in section  # the app is stopped for the restore
