"""A real ``exotune serve`` (API and dashboard, first run on an empty data directory, in a
process of its own on 127.0.0.1) used the way a clinic uses it; then its stdout and stderr, its
audit log and every export are searched for the secrets that went through it (passwords, the
signing key, tokens, the login cookie) and for the patient's personal fields; and while it ran,
the sockets it listened on were read from the kernel."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
import seckit

API = seckit.API
ROOT = Path(__file__).resolve().parents[2]
ADMIN = "admin@exotune.local"
#: The patient's personal fields (the notes are free text, where a name would go), the team's
#: and the clinician's: none may reach an export; only the code may.
CODE = "PZ-007"
NOTES = "Jane Roe, born 1961-04-02, 12 Elm Street"
TEAM = "Ward Zeta"
CLINICIAN = ("alice@ward.example", "Dr Alice Example")
#: Each password goes in exactly once, through the way its name says.
PASSWORDS = {
    "wrong, API": "Wrong-API-pass-7319",
    "wrong, API again": "Wrong-API-pass-8420",
    "wrong, dashboard form": "Wrong-form-pass-5521",
    "wrong, for no account": "Wrong-ghost-pass-2213",
    "new clinician": "Clinician-pass-4417x",
    "new viewer": "Viewer-first-pass-9931",
    "viewer, changed": "Viewer-second-pass-1177",
}


@dataclass
class Run:
    """What the run left: the server's output, its audit log, the exports, the secrets."""

    stdout: str = ""
    stderr: str = ""
    admin_password: str = ""
    signing_key: str = ""
    tokens: dict[str, str] = field(default_factory=dict)
    cookie: str = ""
    audit_api: str = ""
    audit_rows: list[tuple] = field(default_factory=list)
    exports: dict[str, bytes] = field(default_factory=dict)
    sockets: list[tuple[str, str, int]] = field(default_factory=list)
    port: int = 0


class Output:
    """A child's stream, read line by line in a thread (a pipe left unread would block it)."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def wait_for(self, pattern: str, timeout: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = re.search(pattern, self.text)
            if found:
                return found
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not in the output within {timeout} s:\n{self.text}")


def _wait(what: str, check, timeout: float = seckit.WAIT_S):
    deadline = time.monotonic() + timeout
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.1)


def _serve(data: Path, port: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env.update(XDG_DATA_HOME=str(data), PYTHONUNBUFFERED="1",
               # no real-time priority for this run's device loop: nothing here has deadlines
               EXOTUNE_SESSION_RT_PRIORITY="0")
    return subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _use_it(c: httpx.Client, run: Run) -> None:
    """What a clinic does on a first day, every secret going in once."""
    pw = PASSWORDS
    ok = c.post(f"{API}/auth/login", data={"username": ADMIN, "password": run.admin_password})
    assert ok.status_code == 200, ok.text
    admin = {"Authorization": f"Bearer {ok.json()['access_token']}"}
    run.tokens["admin"] = ok.json()["access_token"]
    for key in ("wrong, API", "wrong, API again"):
        r = c.post(f"{API}/auth/login", data={"username": ADMIN, "password": pw[key]})
        assert r.status_code == 401
    r = c.post(f"{API}/auth/login", data={"username": "nobody@ward.example",
                                          "password": pw["wrong, for no account"]})
    assert r.status_code == 401
    assert c.post("/login", data={"email": ADMIN, "password": pw["wrong, dashboard form"]}
                  ).status_code == 401
    form = c.post("/login", data={"email": ADMIN, "password": run.admin_password})
    assert form.status_code == 303
    run.cookie = form.cookies["exotune_login"]
    c.cookies.clear()

    team = c.post(f"{API}/care-teams", headers=admin, json={"name": TEAM}).json()["id"]
    clin = c.post(f"{API}/users", headers=admin, json={
        "email": CLINICIAN[0], "full_name": CLINICIAN[1], "role": "clinician",
        "password": pw["new clinician"]})
    assert clin.status_code == 201, clin.text
    viewer = c.post(f"{API}/users", headers=admin, json={
        "email": "bob@ward.example", "full_name": "Bob Viewer", "role": "viewer",
        "password": pw["new viewer"]})
    assert viewer.status_code == 201, viewer.text
    for uid in (clin.json()["id"], viewer.json()["id"]):
        assert c.post(f"{API}/care-teams/{team}/members", headers=admin,
                      json={"user_id": uid}).status_code == 200
    assert c.patch(f"{API}/users/{viewer.json()['id']}", headers=admin,
                   json={"password": pw["viewer, changed"]}).status_code == 200
    for who, email, password in (("clinician", CLINICIAN[0], pw["new clinician"]),
                                 ("viewer", "bob@ward.example", pw["viewer, changed"])):
        r = c.post(f"{API}/auth/login", data={"username": email, "password": password})
        assert r.status_code == 200, (who, r.text)
        run.tokens[who] = r.json()["access_token"]
    h = {"Authorization": f"Bearer {run.tokens['clinician']}"}

    patient = c.post(f"{API}/patients", headers=h, json={"code": CODE, "team_id": team,
                                                         "notes": NOTES})
    assert patient.status_code == 201, patient.text
    pid = patient.json()["id"]
    from sim_device.settings import TuningProfile

    spec = json.loads(TuningProfile().model_dump_json(by_alias=True))
    assert c.post(f"{API}/patients/{pid}/profiles", headers=h, json={
        "base_version": None, "reason": "first fitting", "spec": spec}).status_code == 201
    # The experiment runs in a child process: started first, it runs while the rest goes on.
    job = c.post(f"{API}/experiments", headers=h, json={"patient_id": pid})
    assert job.status_code == 202, job.text

    s = c.post(f"{API}/sessions", headers=h, json={
        "patient_id": pid, "tuner": True, "device": {"kind": "sim", "task": "vertical"}})
    assert s.status_code == 201, s.text
    sid = s.json()["id"]
    assert c.post(f"{API}/sessions/{sid}/markers", headers=h,
                  json={"label": "cup lifted"}).status_code == 201
    assert c.patch(f"{API}/sessions/{sid}/settings", headers=h, json={
        "gain_bicep": 11.0, "reason": "arm lags"}).status_code == 200
    # The telemetry websocket takes its token in the query (browsers cannot set headers on a
    # websocket); an HTTP request with one in its query is only refused.
    token = run.tokens["viewer"]
    frames = seckit.ws_session(f"ws://127.0.0.1:{run.port}{API}/sessions/{sid}/telemetry"
                               f"?token={token}", until=lambda d: b'"t"' in d, timeout=15)
    assert frames.opened and b'"t"' in frames.data
    # Uncompressed (EXOTUNE_WS_DEFLATE is off by default): deflating every frame was the
    # telemetry sockets' largest cost.
    assert frames.extensions is None, frames.extensions
    assert c.get(f"{API}/auth/me", params={"token": token}).status_code == 401
    _wait("a second recorded", lambda: c.get(f"{API}/sessions/{sid}/recording.csv",
                                             headers=h).status_code == 200)
    assert c.post(f"{API}/sessions/{sid}/stop", headers=h).status_code == 200

    for name in ("f_Ed", "f_Eo"):
        for fmt in ("fis", "fcl", "fll"):
            r = c.get(f"{API}/patients/{pid}/profiles/1/controllers/{name}.{fmt}", headers=h)
            assert r.status_code == 200, r.text
            run.exports[f"{name}.{fmt}"] = r.content
            run.exports[f"{name}.{fmt} filename"] = r.headers["content-disposition"].encode()
    for fmt in ("csv", "edf"):
        r = c.get(f"{API}/sessions/{sid}/recording.{fmt}", headers=h)
        assert r.status_code == 200, r.text
        run.exports[f"recording.{fmt}"] = r.content
        run.exports[f"recording.{fmt} filename"] = r.headers["content-disposition"].encode()
    def finished() -> dict | None:
        j = c.get(f"{API}/experiments/{job.json()['id']}", headers=h).json()
        return j if j["status"] in ("done", "failed") else None

    done = _wait("the experiment", finished, timeout=180)
    assert done["status"] == "done", done["error"]
    run.exports["experiment.json"] = json.dumps(done).encode()
    figure = c.get(done["figure_url"], headers=h)
    assert figure.status_code == 200 and figure.content.startswith(b"\x89PNG")
    run.exports["experiment figure.png"] = figure.content
    audit = c.get(f"{API}/audit", headers=admin, params={"limit": 1000})
    assert audit.status_code == 200
    run.audit_api = audit.text


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    out = Run()
    for attempt in range(2):  # a free port can be taken by another process before ours binds
        data = tmp_path_factory.mktemp("serve")  # a first run each time
        out.port = seckit.srvkit.free_port()
        proc = _serve(data, out.port)
        stdout, stderr = Output(proc.stdout), Output(proc.stderr)
        try:
            found = stdout.wait_for(r"one-time password \(shown only now\): (\S+)", 60)
            out.admin_password = found.group(1)
            with seckit.http(f"http://127.0.0.1:{out.port}") as c:
                try:
                    _wait("the server", lambda p=proc: _ready(c) or p.poll() is not None,
                          timeout=90)
                except AssertionError as exc:
                    raise AssertionError(f"{exc}; /readyz: {_readyz(c)}; its stderr:\n"
                                         f"{stderr.text[-3000:]}") from None
                if proc.poll() is not None:
                    if "address already in use" in stderr.text and attempt == 0:
                        continue
                    raise AssertionError(f"exotune serve exited {proc.returncode}:\n"
                                         f"{stderr.text[-3000:]}")
                out.sockets = seckit.listening(proc.pid)
                _use_it(c, out)
            break
        finally:
            _stop(proc, stdout, stderr)
    out.stdout, out.stderr = stdout.text, stderr.text
    out.signing_key = (data / "exotune" / "secret_key").read_text().strip()
    with sqlite3.connect(data / "exotune" / "exotune.db") as db:
        out.audit_rows = db.execute("SELECT * FROM audit_log ORDER BY id").fetchall()
    return out


def _stop(proc: subprocess.Popen, *outputs: Output) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # uvicorn's graceful shut-down
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    for output in outputs:
        output.thread.join(timeout=10)


def _readyz(c: httpx.Client) -> str:
    try:
        r = c.get("/readyz")
    except httpx.TransportError as exc:
        return repr(exc)
    return f"{r.status_code} {r.text[:200]}"


def _ready(c: httpx.Client) -> bool:
    try:
        return c.get("/readyz").status_code == 200
    except httpx.TransportError:
        return False


def _places(run: Run) -> dict[str, bytes]:
    """Everywhere a secret must not be: the logs, the audit log (API and rows), each export."""
    return {"stdout": run.stdout.encode(), "stderr": run.stderr.encode(),
            "audit log (API)": run.audit_api.encode(),
            "audit log (rows)": repr(run.audit_rows).encode(), **run.exports}


def test_the_first_run_password_is_printed_once_and_kept_nowhere(run) -> None:
    """The generated admin password appears exactly once, on the one-time line of stdout, and
    nowhere else (stderr, audit log, exports)."""
    assert len(run.admin_password) >= 12
    assert run.stdout.count(run.admin_password) == 1
    for place, data in _places(run).items():
        if place != "stdout":
            assert run.admin_password.encode() not in data, place


def test_no_password_reaches_the_logs_the_audit_log_or_an_export(run, record_property) -> None:
    """None of the passwords typed (right, wrong, for no account, set by an admin, changed),
    nor any Argon2 hash, appears in stdout, stderr, the audit log or any export."""
    places = _places(run)
    for name, password in PASSWORDS.items():
        for place, data in places.items():
            assert password.encode() not in data, (name, place)
    for place, data in places.items():
        assert b"$argon2" not in data, place
    # the audit log did record the attempts, without their passwords
    actions = [row[4] for row in run.audit_rows]
    assert actions.count("auth.login_failed") == 4 and "user.update" in actions
    record_property("tries", len(PASSWORDS) * len(places))


def test_no_key_token_or_cookie_reaches_the_logs_the_audit_log_or_an_export(run,
                                                                           record_property
                                                                           ) -> None:
    """The signing key, every bearer token (also one sent in a query string), their signatures
    and the dashboard's login cookie appear in none of stdout, stderr, the audit log or any
    export."""
    secrets = {"signing key": run.signing_key, "login cookie": run.cookie,
               "login id": run.cookie.split(".")[0]}
    for who, token in run.tokens.items():
        secrets[f"{who} token"] = token
        secrets[f"{who} token signature"] = token.rsplit(".", 1)[1]
    assert "WebSocket" in run.stderr + run.stdout  # the access log did see the websocket
    places = _places(run)
    for name, secret in secrets.items():
        assert len(secret) >= 16, name
        for place, data in places.items():
            assert secret.encode() not in data, (name, place)
    record_property("tries", len(secrets) * len(places))


def test_exports_carry_the_patient_code_and_no_personal_field(run, record_property) -> None:
    """Every export (the six controller files, recording CSV and EDF+, the experiment's results
    and figure, their file names) names the patient by code at most, never by the notes, the
    care team or the clinician's name or email."""
    personal = {"notes": NOTES, "a name in the notes": "Jane Roe", "care team": TEAM,
                "clinician's email": CLINICIAN[0], "clinician's name": CLINICIAN[1],
                "admin's email": ADMIN}
    for export, data in run.exports.items():
        for what, value in personal.items():
            assert value.encode() not in data, (export, what)
    for export in ("recording.csv", "recording.edf", "f_Ed.fis filename",
                   "recording.edf filename"):
        assert CODE.encode() in run.exports[export], export
    edf = run.exports["recording.edf"]
    patient, recording = edf[8:88].decode("ascii"), edf[88:168].decode("ascii")
    assert patient.split()[0] == CODE and set(patient.split()[1:]) <= {"X"}, patient
    assert CODE not in recording and "X" in recording.split()[2:], recording
    assert f"# meta,patient_code,{CODE}\n" in run.exports["recording.csv"].decode()
    record_property("tries", len(run.exports) * len(personal))


def test_the_server_listens_on_loopback_only(run) -> None:
    """While it ran, every TCP socket the server process listened on (the API's port and
    viser's) was bound to 127.0.0.1, none to another address or to IPv6."""
    ports = {port for _, _, port in run.sockets}
    assert run.port in ports and len(ports) >= 2, run.sockets  # the API and viser
    assert all(family == "tcp" and addr == "127.0.0.1" for family, addr, _ in run.sockets), \
        run.sockets


def test_an_admin_password_from_the_environment_is_never_printed(monkeypatch, capsys,
                                                                 tmp_path) -> None:
    """A first run with EXOTUNE_ADMIN_PASSWORD set creates that admin and prints their email
    but neither the password nor a one-time one (the server itself is not started here)."""
    import argparse

    import uvicorn

    from server import commands

    password = "From-the-env-pass-6620"
    monkeypatch.setenv("EXOTUNE_ADMIN_EMAIL", "boss@ward.example")
    monkeypatch.setenv("EXOTUNE_ADMIN_PASSWORD", password)
    served: list[object] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.append(app))
    assert commands.cmd_serve(argparse.Namespace(host=None, port=None, extend_app=None)) == 0
    out = capsys.readouterr()
    assert served and "created admin account boss@ward.example" in out.out
    assert password not in out.out + out.err and "one-time password" not in out.out
    db = Path(os.environ["XDG_DATA_HOME"]) / "exotune" / "exotune.db"
    with sqlite3.connect(db) as conn:
        rows = repr(conn.execute("SELECT * FROM audit_log").fetchall())
    assert "boss@ward.example" in rows and password not in rows
    served[0].state.engine.dispose()
