"""First run: an admin from EXOTUNE_ADMIN_EMAIL / EXOTUNE_ADMIN_PASSWORD or with a printed
one-time password, and a demo patient whose active version is the paper's profile; nothing on
the second run; no default credentials. `exotune serve` end to end."""

from __future__ import annotations

import os
import queue
import re
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text
from srvkit import API, SECRET, TestClient, audit_rows, counts, free_port, login

import core_fuzzy as cf
from server.bootstrap import DEFAULT_ADMIN, DEMO_PATIENT, DEMO_TEAM, bootstrap
from server.cli import main
from server.core.config import Settings


def _settings(url: str, **kw) -> Settings:
    return Settings(database_url=url, secret_key=SECRET, **kw)


def test_first_run_with_the_admin_from_the_environment(app, db_url, monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_ADMIN_EMAIL", "boss@clinic.example")
    monkeypatch.setenv("EXOTUNE_ADMIN_PASSWORD", "a strong admin password")
    settings = _settings(db_url)
    boot = bootstrap(app.state.sessions, settings)
    assert boot.admin_email == "boss@clinic.example" and boot.generated_password is None
    with TestClient(app) as client:
        r = login(client, "boss@clinic.example", "a strong admin password")
        assert r.status_code == 200
        h = {"Authorization": f"Bearer {r.json()['access_token']}"}
        me = client.get(f"{API}/auth/me", headers=h).json()
        assert me["role"] == "admin"
        users = client.get(f"{API}/users", headers=h).json()
        assert [u["email"] for u in users] == ["boss@clinic.example"]  # no other account

        # the demo patient: in the demo team (with the admin), version 1 active, the paper's
        patients = client.get(f"{API}/patients", headers=h).json()
        assert [(p["id"], p["code"], p["active_version"]) for p in patients] == [
            (boot.demo_patient_id, DEMO_PATIENT, 1)]
        teams = client.get(f"{API}/care-teams", headers=h).json()
        assert [(t["name"], t["member_ids"]) for t in teams] == [(DEMO_TEAM, [me["id"]])]
        versions = client.get(f"{API}/patients/{boot.demo_patient_id}/profiles",
                              headers=h).json()
        assert [(v["version"], v["active"], v["base_version"]) for v in versions] == [
            (1, True, None)]
        v1 = client.get(f"{API}/patients/{boot.demo_patient_id}/profiles/1", headers=h).json()
    for name in ("f_Ed", "f_Eo"):
        assert cf.ControllerSpec.model_validate(v1["spec"]["controllers"][name]) == (
            cf.preset(name))
    entries = [e for e in audit_rows(app.state.engine) if not e["action"].startswith("auth.")]
    assert [e["action"] for e in entries] == [
        "user.create", "team.create", "team.member_add", "patient.create", "profile.create",
        "profile.activate"]
    assert all(e["actor_email"] == "system" and e["actor_id"] is None for e in entries)


def test_first_run_without_an_admin_password_generates_one(app, db_url) -> None:
    boot = bootstrap(app.state.sessions, _settings(db_url))
    assert boot.admin_email == DEFAULT_ADMIN
    assert boot.generated_password and len(boot.generated_password) >= 12
    with TestClient(app) as client:
        assert login(client, DEFAULT_ADMIN, boot.generated_password).status_code == 200
        # the obvious guesses do not work
        for guess in ("admin", "changeme"):
            assert login(client, DEFAULT_ADMIN, guess).status_code == 401
    with app.state.engine.connect() as conn:
        stored = conn.execute(text("SELECT password_hash FROM users")).scalar_one()
    assert boot.generated_password not in stored and stored.startswith("$argon2")


def test_the_second_run_creates_nothing(app, db_url) -> None:
    settings = _settings(db_url, admin_email="a@clinic.example",
                         admin_password="first password!!")
    first = bootstrap(app.state.sessions, settings)
    assert first.admin_email and first.demo_patient_id
    before = counts(app.state.engine)
    second = bootstrap(app.state.sessions, settings)
    assert (second.admin_email, second.generated_password, second.demo_patient_id) == (
        None, None, None)
    assert counts(app.state.engine) == before


def test_no_demo_when_switched_off(app, db_url) -> None:
    boot = bootstrap(app.state.sessions, _settings(db_url, create_demo=False,
                                                   admin_password="first password!!"))
    assert boot.demo_patient_id is None
    c = counts(app.state.engine)
    assert (c["users"], c["patients"], c["profile_versions"]) == (1, 0, 0)


# --- exotune serve, as a user starts it --------------------------------------------------


def _reader(proc: subprocess.Popen, lines: queue.Queue) -> None:
    for line in proc.stdout:  # type: ignore[union-attr]
        lines.put(line)
    lines.put(None)


def _wait_for(lines: queue.Queue, seen: list[str], pattern: str, deadline: float) -> re.Match:
    rx = re.compile(pattern)
    for line in seen:
        if m := rx.search(line):
            return m
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(0.05, deadline - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        seen.append(line)
        if m := rx.search(line):
            return m
    raise AssertionError(f"no line matching {pattern!r} in time; output:\n{''.join(seen)}")


def test_serve_prints_a_one_time_password_that_logs_in(backend, request, tmp_path) -> None:
    """The embedded default on SQLite (a generated secret and password); on PostgreSQL, the
    shared-database set-up: migrated with `exotune db upgrade`, the admin from the
    environment."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env.update(EXOTUNE_DATA_DIR=str(tmp_path / "data"), EXOTUNE_PORT=str(port),
               EXOTUNE_HOST="127.0.0.1", PYTHONUNBUFFERED="1")
    email, password = DEFAULT_ADMIN, None
    if backend == "postgresql":
        url = request.getfixturevalue("empty_db_url")
        env.update(EXOTUNE_DATABASE_URL=url, EXOTUNE_SECRET_KEY=SECRET,
                   EXOTUNE_ADMIN_EMAIL="ops@clinic.example",
                   EXOTUNE_ADMIN_PASSWORD="the ops password")
        email, password = "ops@clinic.example", "the ops password"
        mp = pytest.MonkeyPatch()
        try:
            for k in ("EXOTUNE_DATABASE_URL", "EXOTUNE_SECRET_KEY"):
                mp.setenv(k, env[k])
            assert main(["db", "upgrade"]) == 0
        finally:
            mp.undo()
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], env=env,
                            cwd=str(Path(__file__).resolve().parents[2]),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc, lines), daemon=True).start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 60
        _wait_for(lines, seen, rf"exotune on http://127\.0\.0\.1:{port}/ ", deadline)
        if password is None:
            password = _wait_for(lines, seen, r"one-time password \(shown only now\): (\S+)",
                                 deadline).group(1)
        else:
            _wait_for(lines, seen, f"created admin account {re.escape(email)}", deadline)
        _wait_for(lines, seen, r"created demo patient \d+", deadline)
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=5) as http:
            while True:
                try:
                    if http.get("/healthz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                assert proc.poll() is None, "".join(seen)
                assert time.monotonic() < deadline, "no /healthz in time:\n" + "".join(seen)
                time.sleep(0.1)
            assert http.get("/readyz").json() == {"status": "ready"}
            r = http.post(f"{API}/auth/login", data={"username": email, "password": password})
            assert r.status_code == 200, r.text
            me = http.get(f"{API}/auth/me",
                          headers={"Authorization": f"Bearer {r.json()['access_token']}"})
            assert me.json()["role"] == "admin"
            assert http.post(f"{API}/auth/login", data={
                "username": email, "password": "admin"}).status_code == 401
        out = "".join(seen)
        if backend == "sqlite":
            secret = tmp_path / "data" / "secret_key"
            assert stat.S_IMODE(secret.stat().st_mode) == 0o600
            assert (tmp_path / "data" / "exotune.db").exists()
        else:
            assert "one-time password" not in out and password not in out
            assert ":exotune@" not in out  # the database password is not printed
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
