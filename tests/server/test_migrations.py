"""Migrations: an empty database upgrades to head, matching the models; a database at the
previous revision (0001) with rows upgrades with its data intact; /readyz tells; the
`exotune db` commands."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.engine import make_url
from srvkit import API, SECRET, TestClient, default_spec, make_settings, password_hash, token_for

from server.app import create_app
from server.cli import main
from server.core.db import make_engine
from server.core.migrate import current, head, upgrade
from server.models import Base

PREVIOUS = "0001"


@pytest.fixture
def engine_at(empty_db_url):
    engines = []

    def make(revision: str | None):
        engine = make_engine(empty_db_url)
        engines.append(engine)
        if revision is not None:
            upgrade(engine, revision)
        return engine

    yield make
    for engine in engines:
        engine.dispose()


def test_head_is_the_third_revision() -> None:
    assert head() == "0003"


def test_an_empty_database_upgrades_to_head(engine_at) -> None:
    engine = engine_at(None)
    assert current(engine) is None
    upgrade(engine)
    assert current(engine) == head()
    insp = inspect(engine)
    assert set(insp.get_table_names()) == {*Base.metadata.tables, "alembic_version"}
    for name, table in Base.metadata.tables.items():
        assert {c["name"] for c in insp.get_columns(name)} == set(table.columns.keys()), name
    uniques = [u["column_names"] for u in insp.get_unique_constraints("profile_versions")]
    assert ["patient_id", "version"] in uniques  # what makes a concurrent save a 409
    upgrade(engine)  # again: nothing to do
    assert current(engine) == head()


def _model_differences(engine) -> list:
    with engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn), Base.metadata)


def test_the_migrations_match_the_models_but_for_one_constraint_name(engine_at) -> None:
    diffs = _model_differences(engine_at("head"))
    assert {(d[0], tuple(c.name for c in d[1].columns)) for d in diffs} <= {
        ("remove_constraint", ("patient_id", "version")),
        ("add_constraint", ("patient_id", "version"))}, diffs


def test_the_migrations_match_the_models_exactly(engine_at) -> None:
    assert _model_differences(engine_at("head")) == []


def test_the_insert_only_triggers_exist_after_upgrade(engine_at) -> None:
    engine = engine_at("head")
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            names = set(conn.execute(text(
                "SELECT name FROM sqlite_master WHERE type = 'trigger'")).scalars())
            assert names >= {f"{t}_no_{e}" for t in (
                "audit_log", "profile_versions", "recording_chunks", "session_events")
                for e in ("update", "delete")}
        else:
            rows = set(conn.execute(text(
                "SELECT c.relname FROM pg_trigger t JOIN pg_class c ON c.oid = t.tgrelid "
                "WHERE NOT t.tgisinternal AND t.tgenabled = 'O'")).scalars())
            assert rows >= {"audit_log", "profile_versions", "recording_chunks",
                            "session_events"}


def _fill_0001(engine) -> dict[str, int]:
    now = datetime.now(UTC).replace(tzinfo=None) if engine.dialect.name == "sqlite" else (
        datetime.now(UTC))
    with engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO users (id, email, full_name, role, password_hash, is_active, "
            "created_at) VALUES (1, 'old.admin@clinic.example', 'Old Admin', 'admin', :h, "
            ":t, :now), (2, 'old.clin@clinic.example', 'Old Clin', 'clinician', :h, :t, :now)"),
            {"h": password_hash(), "t": True, "now": now})
        conn.execute(text("INSERT INTO care_teams (id, name, created_at) "
                          "VALUES (1, 'Old team', :now)"), {"now": now})
        conn.execute(text("INSERT INTO care_team_members (team_id, user_id) VALUES (1, 2)"))
        conn.execute(text(
            "INSERT INTO patients (id, code, team_id, notes, active_version, created_by, "
            "created_at) VALUES (1, 'OLD-1', 1, 'from before profiles', NULL, 1, :now)"),
            {"now": now})
        if engine.dialect.name == "postgresql":  # explicit ids: move the sequences on
            for table in ("users", "care_teams", "patients"):
                conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                  f"(SELECT max(id) FROM {table}))"))
    return {"admin": 1, "clinician": 2, "team": 1, "patient": 1}


def _rows(engine) -> dict[str, list[tuple]]:
    with engine.connect() as conn:
        return {t: [tuple(r) for r in conn.execute(text(f"SELECT * FROM {t} ORDER BY 1, 2"))]
                for t in ("users", "care_teams", "care_team_members", "patients")}


def test_a_database_at_the_previous_revision_keeps_its_data(engine_at, empty_db_url) -> None:
    engine = engine_at(PREVIOUS)
    assert current(engine) == PREVIOUS
    ids = _fill_0001(engine)
    before = _rows(engine)
    upgrade(engine)
    assert current(engine) == head()
    assert _rows(engine) == before
    # ... and the application works on it: the old clinician saves the old patient's first
    # version, and the old rows read back with their types
    app = create_app(make_settings(empty_db_url), migrate=False)
    try:
        with TestClient(app) as client:
            h = {"Authorization": f"Bearer {token_for(app.state.settings, ids['clinician'])}"}
            me = client.get(f"{API}/auth/me", headers=h).json()
            assert me["email"] == "old.clin@clinic.example" and me["team_ids"] == [ids["team"]]
            assert me["created_at"].endswith("Z")
            r = client.post(f"{API}/patients/{ids['patient']}/profiles", headers=h, json={
                "base_version": None, "reason": "first profile after the upgrade",
                "spec": default_spec()})
            assert r.status_code == 201, r.text
            p = client.get(f"{API}/patients/{ids['patient']}", headers=h).json()
            assert p["active_version"] == 1 and p["notes"] == "from before profiles"
            r = client.post(f"{API}/patients", headers=h, json={"code": "NEW-1",
                                                               "team_id": ids["team"]})
            assert r.status_code == 201 and r.json()["id"] == 2  # the ids carry on
    finally:
        app.state.engine.dispose()


@pytest.mark.parametrize(("revision", "status", "state"), [
    (None, 503, "migrations pending"),
    (PREVIOUS, 503, "migrations pending"),
    ("head", 200, "ready"),
])
def test_readyz_reports_whether_migrations_are_current(engine_at, empty_db_url, revision,
                                                       status, state) -> None:
    engine_at(revision)
    app = create_app(make_settings(empty_db_url), migrate=False)
    try:
        with TestClient(app) as client:
            assert client.get("/healthz").status_code == 200
            r = client.get("/readyz")
            assert r.status_code == status and r.json()["status"] == state
            if status == 503:
                assert "exotune db upgrade" in r.json()["detail"]
    finally:
        app.state.engine.dispose()


def test_readyz_is_503_when_the_database_is_unreachable(backend, tmp_path) -> None:
    url = (f"sqlite:///{tmp_path}/no/such/dir/x.db" if backend == "sqlite" else
           "postgresql+psycopg://nobody:nothing@127.0.0.1:1/none?connect_timeout=2")
    app = create_app(make_settings(url), migrate=False)
    try:
        with TestClient(app) as client:
            r = client.get("/readyz")
            assert r.status_code == 503 and r.json()["status"] == "unavailable"
            assert "nothing" not in r.text  # no connection details, let alone the password
            assert client.get("/healthz").status_code == 200
    finally:
        app.state.engine.dispose()


def test_db_commands_upgrade_and_report(engine_at, empty_db_url, monkeypatch, capsys) -> None:
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", empty_db_url)
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", SECRET)
    assert main(["db", "current"]) == 0
    assert capsys.readouterr().out.strip() == f"empty (latest: {head()})"
    engine_at(PREVIOUS)
    assert main(["db", "current"]) == 0
    assert capsys.readouterr().out.strip() == f"{PREVIOUS} (latest: {head()})"
    assert main(["db", "upgrade"]) == 0
    out = capsys.readouterr().out
    assert f"{PREVIOUS} -> {head()}" in out
    password = make_url(empty_db_url).password
    if password:
        assert f":{password}@" not in out  # the URL is printed without its password
    assert main(["db", "upgrade"]) == 0
    assert f"{head()} -> {head()}" in capsys.readouterr().out
    assert main(["db", "current"]) == 0
    assert capsys.readouterr().out.strip() == f"{head()} (latest: {head()})"


def test_db_upgrade_of_an_empty_database(empty_db_url, monkeypatch, capsys) -> None:
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", empty_db_url)
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", SECRET)
    assert main(["db", "upgrade"]) == 0
    assert f"empty -> {head()}" in capsys.readouterr().out
    engine = make_engine(empty_db_url)
    try:
        assert current(engine) == head()
    finally:
        engine.dispose()


def test_db_commands_refuse_a_shared_database_without_a_secret(empty_db_url, monkeypatch,
                                                               capsys) -> None:
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", empty_db_url)
    assert main(["db", "upgrade"]) == 2
    assert "EXOTUNE_SECRET_KEY" in capsys.readouterr().err
    engine = make_engine(empty_db_url)
    try:
        assert current(engine) is None  # nothing was migrated
    finally:
        engine.dispose()


def test_serve_refuses_a_database_that_is_not_current(engine_at, empty_db_url, monkeypatch,
                                                      capsys) -> None:
    engine_at(PREVIOUS)
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", empty_db_url)
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", SECRET)
    assert main(["serve", "--port", "1"]) == 2  # returns before binding anything
    assert "exotune db upgrade" in capsys.readouterr().err
