"""Helpers for the security suite and the bad-input tests: the whole exotune app (API and
dashboard) on a seeded database served by uvicorn on 127.0.0.1, forged tokens, PostgreSQL
schemas, and websocket reads that always end.

Imported as ``seckit`` by the tests in this directory (pytest puts it on sys.path) and by
tests/reliability/test_bad_input.py (which adds it). It builds on tests/server/srvkit.py (the
seeded world, tokens, snapshots, the route inventory), put on sys.path here.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import secrets
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import jwt
import msgspec
import pytest
import uvicorn
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from viser import _messages
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

import srvkit  # needs the path above

from clinic_ui import mount
from clinic_ui.config import DashboardSettings
from server.app import create_app
from server.core.migrate import upgrade
from server.core.security import create_token
from server.experiments.models import Experiment
from server.sessions.models import DeviceSession
from server.sessions.schemas import SessionStart
from server.users.models import User

API = srvkit.API
PASSWORD = srvkit.PASSWORD
SECRET = srvkit.SECRET
PG_ENV = "EXOTUNE_TEST_POSTGRES_URL"
#: What every wait on a server in these tests is bounded by.
WAIT_S = 30.0
#: viser's websocket subprotocol (the dashboard pins viser 1.1.1).
VISER_PROTOCOL = "viser-v1.1.1"
#: An id no row has.
GHOST = 9999


def clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No EXOTUNE_* setting from the caller's shell reaches a test (the PostgreSQL URL for the
    tests aside), and the default data directory is a temporary one."""
    for name in list(os.environ):
        if name.startswith("EXOTUNE_") and name != PG_ENV:
            monkeypatch.delenv(name)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))


# --- serving an app on 127.0.0.1 ------------------------------------------------------------


class Served:
    """An app served by uvicorn in a thread of this process, on a free loopback port."""

    def __init__(self, app: Any) -> None:
        self.port = srvkit.free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                lifespan="on", ws="websockets-sansio")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="seckit-uvicorn",
                                       daemon=True)

    def start(self) -> None:
        self.thread.start()
        deadline = time.monotonic() + WAIT_S
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.05)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=WAIT_S)


def http(base_url: str) -> httpx.Client:
    """A client for a loopback server: no proxy from the environment, bounded waits."""
    return httpx.Client(base_url=base_url, trust_env=False, timeout=WAIT_S,
                        follow_redirects=False)


def raw_get(port: int, path: str,
            headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    """GET ``path`` exactly as written (httpx would resolve its ``..`` segments first)."""
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=WAIT_S)
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


# --- the seeded stack -----------------------------------------------------------------------


@dataclass
class Stack:
    """The whole app (API + dashboard) on a seeded database, served on 127.0.0.1.

    ``world`` is srvkit's (teams A and B, a clinician and a viewer each, an admin, a patient
    each); for each patient a stopped device session with about a second recorded
    (``sessions``) and a finished experiment row (``experiments``); ``gone`` and ``off`` are
    tokens of a deleted and of a deactivated user. Tests never change the world's rows: what
    they change they make themselves."""

    app: Any
    served: Served
    world: srvkit.World
    sessions: dict[int, int]
    experiments: dict[int, int]
    gone: str
    off: str
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return self.served.url

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://", 1)

    @property
    def engine(self) -> Any:
        return self.app.state.engine

    @property
    def settings(self) -> Any:
        return self.app.state.settings

    @property
    def viser_port(self) -> int:
        port = self.app.state.ui.upstream_port
        assert port is not None, "the dashboard is not running"
        return port

    def client(self) -> httpx.Client:
        return http(self.url)


def record_sessions(app: Any, world: srvkit.World, seconds: float = 1.2) -> dict[int, int]:
    """One simulated session per patient, run for ``seconds`` and stopped: patient id ->
    session id, each with its first second recorded."""
    mgr = app.state.session_manager
    out: dict[int, int] = {}
    with app.state.sessions() as db:
        admin = db.get(User, world.admin.id)
        for pid in (world.patient_a, world.patient_b):
            req = SessionStart.model_validate({"patient_id": pid, "tuner": False, "device": {
                "kind": "sim", "task": "push"}})
            out[pid] = mgr.start(db, admin, req, "").id
        time.sleep(seconds)
        for sid in out.values():
            mgr.stop(db, db.get(DeviceSession, sid), admin, "")
    assert mgr.settle(), "the recorders did not finish"
    return out


def finished_experiments(app: Any, world: srvkit.World) -> dict[int, int]:
    """A finished experiment row per patient (no job runs): patient id -> experiment id."""
    out = {}
    with app.state.sessions() as db:
        for pid in (world.patient_a, world.patient_b):
            row = Experiment(patient_id=pid, profile_version=1, patients=0, seed=0,
                             status="done", progress=1.0, error="", result="{}",
                             figure=b"\x89PNG\r\n\x1a\n")
            db.add(row)
            db.flush()
            out[pid] = row.id
        db.commit()
    return out


def build_stack(url: str, **overrides: Any) -> Stack:
    """Migrate ``url``, seed it, mount the dashboard and serve it all on 127.0.0.1."""
    # Many logins come from 127.0.0.1 in one run: the per-address limit is tested on apps of
    # its own (test_ratelimit), not here. No real-time priority: these loops need no deadline.
    settings = srvkit.make_settings(url, login_max_attempts_per_address=100_000,
                                    session_rt_priority=0, create_demo=False, **overrides)
    app = create_app(settings, migrate=True)
    world = srvkit.seed(app.state.sessions, settings)
    gone = srvkit.add_user(app.state.sessions, settings, "gone@clinic.example", "admin")
    with app.state.engine.begin() as conn:
        conn.execute(text("DELETE FROM users WHERE id = :i"), {"i": gone.id})
    off = srvkit.add_user(app.state.sessions, settings, "off@clinic.example", "admin",
                          active=False)
    mount(app, settings, ui=DashboardSettings())
    served = Served(app)
    served.start()
    try:
        sessions = record_sessions(app, world)
        experiments = finished_experiments(app, world)
    except BaseException:
        served.stop()
        raise
    return Stack(app, served, world, sessions, experiments, gone.token, off.token)


def stop_stack(stack: Stack) -> None:
    stack.served.stop()
    stack.app.state.session_manager.shutdown()
    stack.app.state.engine.dispose()


# --- PostgreSQL -----------------------------------------------------------------------------


def pg_url() -> str | None:
    return os.environ.get(PG_ENV, "").strip() or None


@contextlib.contextmanager
def pg_schema(name: str) -> Iterator[str]:
    """A schema of its own in the test database (dropped afterwards): its URL, not migrated."""
    base = pg_url()
    if base is None:
        pytest.skip(f"{PG_ENV} is not set")
    schema = f"sec{os.getpid()}_{secrets.token_hex(3)}_{name}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    url = make_url(base).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        admin.dispose()


def migrated(url: str) -> str:
    from server.core.db import make_engine

    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    return url


# --- tokens ---------------------------------------------------------------------------------


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(part: str) -> bytes:
    return base64.urlsafe_b64decode(part + "=" * (-len(part) % 4))


def with_payload(token: str, **changes: Any) -> str:
    """``token`` with claims changed in its payload and its signature kept (an edit by
    someone without the key)."""
    header, payload, signature = token.split(".")
    claims = {**json.loads(_unb64(payload)), **changes}
    return ".".join((header, _b64(json.dumps(claims).encode()), signature))


def signed(claims: dict[str, Any], key: str = SECRET, algorithm: str = "HS256") -> str:
    import warnings

    with warnings.catch_warnings():  # HS512 with a 40-byte key: the point of that token
        warnings.simplefilter("ignore")
        return jwt.encode(claims, key, algorithm=algorithm)


def bad_credentials(stack: Stack) -> dict[str, dict[str, str]]:
    """Authorization headers that must all be refused with 401: name -> headers. Built around
    the viewer of team A (a valid token of theirs gets 200 on reads)."""
    w = stack.world
    good = w.view_a.token
    now = int(time.time())
    claims = {"sub": str(w.view_a.id), "iat": now, "exp": now + 3600, "typ": "access"}
    header, payload, signature = good.split(".")
    flipped = signature[:-2] + ("AA" if signature[-2:] != "AA" else "BB")
    ticket = stack.app.state.ui.tickets.issue("any-login", w.view_a.id)

    def bearer(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    return {
        "garbage": bearer("not-a-token"),
        "bearer without a token": {"Authorization": "Bearer"},
        "basic scheme": {"Authorization": "Basic dmlldy5hQGNsaW5pYy5leGFtcGxlOnB3"},
        "token without scheme": {"Authorization": good},
        "expired": bearer(signed({**claims, "iat": now - 7200, "exp": now - 1})),
        "not yet valid (nbf)": bearer(signed({**claims, "nbf": now + 3600})),
        "issued in the future (iat)": bearer(signed({**claims, "iat": now + 3600})),
        "no expiry": bearer(signed({k: v for k, v in claims.items() if k != "exp"})),
        "signed with another key": bearer(signed(claims, "another-key-" + "z" * 40)),
        "signed with the raw key as HS512": bearer(signed(claims, SECRET, "HS512")),
        "bad signature": bearer(f"{header}.{payload}.{flipped}"),
        "no signature": bearer(f"{header}.{payload}."),
        "alg none": bearer(jwt.encode(claims, None, algorithm="none")),
        "subject altered to the admin": bearer(with_payload(good, sub=str(w.admin.id))),
        "role claim added": bearer(with_payload(good, role="admin")),
        "expiry extended": bearer(with_payload(good, exp=now + 10 * 365 * 86400)),
        "refresh kind": bearer(create_token(w.view_a.id, SECRET, 60, kind="refresh")),
        "subject not an id": bearer(signed({**claims, "sub": "view.a@clinic.example"})),
        "unknown user": bearer(create_token(GHOST, SECRET, 60)),
        "deleted user": bearer(stack.gone),
        "deactivated user": bearer(stack.off),
        "a dashboard ticket": bearer(ticket),
        "huge token": bearer("eyJ" + "A" * 7_000),  # under the servers' header limits
    }


# --- websockets -----------------------------------------------------------------------------


@dataclass
class WsOutcome:
    """What a websocket connection got: refused at the handshake (``status``, the HTTP code),
    or opened, with the messages received and how it was closed (``code`` None: still open at
    the deadline)."""

    status: int | None = None
    opened: bool = False
    messages: list[bytes] = field(default_factory=list)
    code: int | None = None
    reason: str = ""
    #: the extensions the server accepted (the client offers permessage-deflate)
    extensions: str | None = None

    @property
    def data(self) -> bytes:
        """Everything received, viser's compressed frames unpacked (so text can be searched)."""
        return b"".join(unpack_viser(m) for m in self.messages)

    @property
    def refused(self) -> bool:
        """Refused at the handshake, or closed by the server with a policy-violation or
        application code (not left open)."""
        return not self.opened or (self.code is not None and self.code not in (1000, 1001))


ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def unpack_viser(message: bytes) -> bytes:
    """A viser frame's msgpack (its strings are plain UTF-8 there) followed by its raw binary
    buffers; anything else as it is. A frame is: uncompressed size and compressed size
    (8 bytes each, little-endian), the zstd-compressed msgpack, then the binary buffers."""
    import zstandard

    if len(message) < 20 or message[16:20] != ZSTD_MAGIC:
        return message
    size = int.from_bytes(message[:8], "little")
    compressed = int.from_bytes(message[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(message[16:16 + compressed],
                                                    max_output_size=size)
    return inner + message[16 + compressed:]


def camera_message() -> bytes:
    """The first message a viser client sends (viser builds a client's views after it)."""
    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0,
        image_height=10, image_width=10, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    return msgspec.msgpack.encode(camera.as_serializable_dict())


def ws_session(url: str, *, headers: dict[str, str] | None = None,
               subprotocols: list[str] | None = None, send: list[bytes | str] | None = None,
               until: Callable[[bytes], bool] | None = None, linger: float = 0.0,
               timeout: float = 10.0) -> WsOutcome:
    """Open ``url`` (127.0.0.1 only), send ``send``, read until the server closes, ``until``
    holds for what arrived (then ``linger`` seconds more) or ``timeout`` passes."""
    assert url.startswith("ws://127.0.0.1:"), url
    out = WsOutcome()
    try:
        ws = connect(url, additional_headers=headers or {}, proxy=None,
                     subprotocols=subprotocols, open_timeout=timeout, close_timeout=2,
                     max_size=None)  # type: ignore[arg-type]
    except InvalidStatus as exc:
        out.status = exc.response.status_code
        return out
    except (InvalidHandshake, OSError, TimeoutError) as exc:
        out.reason = f"{type(exc).__name__}: {exc}"
        return out
    out.opened = True
    out.extensions = ws.response.headers.get("Sec-WebSocket-Extensions") if ws.response else None
    deadline = time.monotonic() + timeout
    stop_at: float | None = None
    try:
        for message in send or []:
            ws.send(message)
        while True:
            now = time.monotonic()
            end = min(deadline, stop_at) if stop_at is not None else deadline
            if now >= end:
                break
            try:
                message = ws.recv(timeout=end - now)
            except TimeoutError:
                break
            out.messages.append(message if isinstance(message, bytes) else message.encode())
            if stop_at is None and until is not None and until(out.data):
                stop_at = time.monotonic() + linger
    except ConnectionClosed as exc:
        rcvd = exc.rcvd
        out.code = rcvd.code if rcvd is not None else 1006
        out.reason = rcvd.reason if rcvd is not None else ""
        return out
    finally:
        ws.close()
    return out


# --- the dashboard's login ------------------------------------------------------------------


def dashboard_login(client: httpx.Client, email: str, password: str = PASSWORD) -> str:
    """Log in through the dashboard's form; the login cookie's value."""
    r = client.post("/login", data={"email": email, "password": password})
    assert r.status_code == 303, r.text
    value = r.cookies.get("exotune_login")
    assert value, r.headers
    client.cookies.clear()  # each request says which cookie it sends
    return value


def cookie_header(value: str) -> dict[str, str]:
    return {"Cookie": f"exotune_login={value}"}


def forged_cookies(stack: Stack, client: httpx.Client) -> dict[str, str]:
    """Login cookies that must not pass for a live login: name -> cookie value."""
    from clinic_ui.cookie import CookieSigner, derive_key

    real = dashboard_login(client, stack.world.clin_a.email)
    sid, mac = real.split(".")
    ended = dashboard_login(client, stack.world.clin_a.email)
    assert client.post("/logout", headers=cookie_header(ended)).status_code == 303
    other = CookieSigner(derive_key("another-signing-key-" + "x" * 20, "cookie"))
    ticket_key = CookieSigner(derive_key(SECRET, "ticket"))  # the tickets' key
    return {
        "unsigned login id": sid,
        "signature of another id": f"{sid[:-1]}{'A' if sid[-1] != 'A' else 'B'}.{mac}",
        "signed with another server's key": other.sign(sid),
        "signed with the ticket key": ticket_key.sign(sid),
        "an API token": stack.world.admin.token,
        "an ended login": ended,
        "empty": "",
    }


# --- sockets --------------------------------------------------------------------------------


def _socket_inodes(pid: int | str) -> set[str]:
    out = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                out.add(target[8:-1])
    return out


def _address(hex_addr: str, family: str) -> str:
    import ipaddress

    raw = bytes.fromhex(hex_addr)
    if family == "tcp":  # one little-endian 32-bit word
        return str(ipaddress.IPv4Address(raw[::-1]))
    # four little-endian 32-bit words
    return str(ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))


def listening(pid: int | str = "self") -> list[tuple[str, str, int]]:
    """The TCP sockets process ``pid`` listens on: (tcp or tcp6, address, port), read from
    /proc (its table of sockets, matched to its open file descriptors by inode)."""
    inodes = _socket_inodes(pid)
    out = []
    for family in ("tcp", "tcp6"):
        table = Path(f"/proc/{pid}/net/{family}")
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # 0A: LISTEN
                addr, port = local.split(":")
                out.append((family, _address(addr, family), int(port, 16)))
    return sorted(out)
