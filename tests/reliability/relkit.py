"""Helpers of the reliability suite: bounded waits, real `exotune serve` processes, an
in-process server on loopback, a TCP proxy that cuts a database off, recording checks.

Imported by the tests here as ``relkit`` (pytest puts tests/reliability on sys.path); not
named conftest so it cannot shadow tests/conftest.py. Everything binds or connects to
127.0.0.1 only."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

import server.devices
from server.recordings.models import RecordingChunk
from server.recordings.writer import PAYLOAD_DTYPE

# isort: split
# The server tests' helpers (srvkit) are reused, not copied; pytest puts tests/server on
# sys.path only when it collects that directory.
if str(Path(__file__).resolve().parents[1] / "server") not in sys.path:
    sys.path.append(str(Path(__file__).resolve().parents[1] / "server"))
from srvkit import children, running

ROOT = Path(__file__).resolve().parents[2]
API = "/api/v1"
S = f"{API}/sessions"
LOOPBACK = "127.0.0.1"
ADMIN_EMAIL = "admin@clinic.example"
ADMIN_PASSWORD = "correct horse battery staple"
#: A signing key for servers on a shared database (the embedded default makes its own).
SECRET = "r" * 24 + "-reliability-signing-key-" + "k" * 8
LSL_CONFIG = Path(server.devices.__file__).with_name("lsl_api.cfg")
PG_ENV = "EXOTUNE_TEST_POSTGRES_URL"


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], Any], timeout: float, what: str,
               step: float = 0.01) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned), at most ``timeout``
    seconds; fails naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(step)


#: A child started through this dies with the test process even when that is killed (a
#: suite stopped by a timeout must not leave servers behind); util-linux's setpriv sets the
#: parent-death signal and execs the command (same pid).
_SETPRIV = shutil.which("setpriv")


def child_argv(*args: str) -> list[str]:
    """This interpreter running ``args``, killed if the process that started it dies."""
    argv = [sys.executable, *args]
    return [_SETPRIV, "--pdeathsig", "KILL", *argv] if _SETPRIV else argv


def clean_env(**extra: str) -> dict[str, str]:
    """The environment of a child server: none of the caller's EXOTUNE_* settings, LSL
    discovery on this machine only, unbuffered output."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env.update(LSLAPICFG=str(LSL_CONFIG), PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


# --- a real `exotune serve` -----------------------------------------------------------------


class Serve:
    """`exotune serve` on 127.0.0.1 in a child process, started, SIGKILLed and restarted on
    the same port and data; its output (all runs) goes to ``log``.

    ``env`` adds or overrides settings (EXOTUNE_DATABASE_URL, ...); without a database URL
    the server runs the embedded SQLite default in ``data_dir``. The first start creates the
    admin (``ADMIN_EMAIL`` unless ``env`` names another) and a demo patient."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.base = f"http://{LOOPBACK}:{self.port}"
        self.log = data_dir / "serve.log"
        self.env = clean_env(**{"EXOTUNE_DATA_DIR": str(data_dir),
                                "EXOTUNE_ADMIN_EMAIL": ADMIN_EMAIL,
                                "EXOTUNE_ADMIN_PASSWORD": ADMIN_PASSWORD, **(env or {})})
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts: list[float] = []  # seconds each start took until /readyz said ready

    def start(self, timeout: float = 90.0) -> None:
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        with open(self.log, "ab") as out:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                child_argv("-m", "server.cli", "serve", "--host", LOOPBACK, "--port",
                           str(self.port)), cwd=ROOT, env=self.env, stdout=out,
                stderr=subprocess.STDOUT)
        deadline = t0 + timeout
        with httpx.Client(base_url=self.base, timeout=2.0) as http:
            while True:
                if self.proc.poll() is not None:
                    raise AssertionError(f"exotune serve exited with {self.proc.returncode}:"
                                         f"\n{self.log_tail()}")
                with contextlib.suppress(httpx.HTTPError):
                    if http.get("/readyz").status_code == 200:
                        break
                if time.monotonic() > deadline:
                    self.kill9()
                    raise AssertionError(f"exotune serve not ready within {timeout} s:\n"
                                         f"{self.log_tail()}")
                time.sleep(0.05)
        self.starts.append(time.monotonic() - t0)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def kill9(self) -> None:
        """SIGKILL: no shutdown handler, no flush, nothing but what is already on disk.
        The server's children (its device host) must then end by themselves."""
        if self.proc is not None and self.proc.poll() is None:
            kids = children(self.proc.pid)
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(20)
            wait_until(lambda: not any(map(running, kids)), 15.0,
                       f"the children {kids} of the killed server ended by themselves")

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.kill9()

    def log_tail(self, n: int = 6000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return "(no log)"

    def client(self, timeout: float = 15.0) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=timeout)

    def token(self, email: str = ADMIN_EMAIL, password: str = ADMIN_PASSWORD) -> str:
        with self.client() as http:
            r = http.post(f"{API}/auth/login", data={"username": email, "password": password})
        assert r.status_code == 200, r.text
        return r.json()["access_token"]


class Child:
    """A child process (this interpreter) whose output a thread collects, so a full pipe
    never blocks it; ``wait_for`` a line of it."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(child_argv(*args), cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True,
                                     env=clean_env(**(env or {})))
        self.output: list[str] = []
        self.eof = False
        self._seen = threading.Condition()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._seen:
                self.output.append(line)
                self._seen.notify_all()
        with self._seen:
            self.eof = True
            self._seen.notify_all()

    def wait_for(self, text: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        with self._seen:
            while True:
                hit = next((line for line in self.output if text in line), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0 or self.eof:
                    raise AssertionError(f"{text!r} not seen; output:\n{''.join(self.output)}")
                self._seen.wait(min(left, 0.2))

    def kill9(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(20)


# --- the app in this process, served on loopback ---------------------------------------------


class InProcessServer:
    """An app served by uvicorn on 127.0.0.1 from a thread of this process: real HTTP and
    WebSocket connections, while the test holds the app's objects (its devices, its
    manager) to break them. Its lifespan runs: start-up recovery, shut-down of sessions."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.app = app
        self.port = free_port()
        self.base = f"http://{LOOPBACK}:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(
            app, host=LOOPBACK, port=self.port, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-test",
                                       daemon=True)

    def start(self, timeout: float = 30.0) -> None:
        self.thread.start()
        wait_until(lambda: self.server.started or not self.thread.is_alive(), timeout,
                   "uvicorn started")
        assert self.server.started, "uvicorn did not start"

    def stop(self, timeout: float = 30.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout)


class Subscriber(threading.Thread):
    """A telemetry WebSocket client on a thread of its own: when each frame arrived, and its
    latency from the device loop's ``wall_time``; ``error`` is what ended it abnormally."""

    def __init__(self, base: str, sid: int, token: str, rate: float = 50.0) -> None:
        super().__init__(name=f"subscriber-{sid}", daemon=True)
        self.url = (base.replace("http://", "ws://", 1)
                    + f"{S}/{sid}/telemetry?rate={rate:g}&token={token}")
        self.arrivals: list[float] = []
        self.latencies_ms: list[float] = []
        self.error: BaseException | None = None
        self.ended = False
        self._halt = threading.Event()
        self.connected = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.url, open_timeout=10, max_size=2**20) as ws:
                self.connected.set()
                while not self._halt.is_set():
                    try:
                        msg = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    now, wall = time.monotonic(), time.time()
                    frame = json.loads(msg)
                    if frame.get("ended"):
                        self.ended = True
                        return
                    self.arrivals.append(now)
                    self.latencies_ms.append((wall - frame["wall_time"]) * 1e3)
        except BaseException as exc:  # reported to the test, which asserts on it
            self.error = exc

    def between(self, t0: float, t1: float) -> int:
        return sum(1 for t in self.arrivals if t0 <= t < t1)

    def stop(self, timeout: float = 5.0) -> None:
        self._halt.set()
        self.join(timeout)


# --- a database connection that can be cut ---------------------------------------------------


@dataclass(eq=False)
class _Pipe:
    client: asyncio.StreamWriter
    upstream: asyncio.StreamWriter
    sent_in_txn: int = 0  # bytes the client sent since its last COMMIT
    swallow: bool = False  # the database's answers are no longer passed on

    def abort(self) -> None:
        for w in (self.client, self.upstream):
            w.transport.abort()  # a reset, not a polite close: the peer learns at once


class TcpProxy:
    """A TCP proxy on 127.0.0.1 in front of a database (PostgreSQL), run by a thread of its
    own. ``cut()`` resets every open connection and every new one (a database that crashed
    or a network that dropped: clients learn at once); ``restore()`` lets them through
    again. ``lose_next_commit_answer()`` arms a one-shot fault: the next COMMIT of a
    transaction that sent more than ``min_bytes`` reaches the database, which commits it,
    and the connection is then reset before its answer gets back (was it written or not?
    the client cannot tell)."""

    def __init__(self, target_port: int, target_host: str = LOOPBACK) -> None:
        self.target = (target_host, target_port)
        self.up = True
        self.hang = False
        self.held: set[asyncio.StreamWriter] = set()
        self.pipes: set[_Pipe] = set()
        self.accepted = 0
        self.refused = 0
        self.loop = asyncio.new_event_loop()
        self._commit_trap: int | None = None
        self.commit_answer_lost = threading.Event()
        self._ready = threading.Event()
        self._server: asyncio.base_events.Server | None = None
        self.port = 0
        self.thread = threading.Thread(target=self._run, name="tcp-proxy", daemon=True)
        self.thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("the proxy did not start")

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self._server = self.loop.run_until_complete(
            asyncio.start_server(self._handle, LOOPBACK, 0))
        self.port = self._server.sockets[0].getsockname()[1]
        self._ready.set()
        self.loop.run_forever()

    def _call(self, fn: Callable[[], Any]) -> Any:
        return asyncio.run_coroutine_threadsafe(self._async(fn), self.loop).result(10)

    @staticmethod
    async def _async(fn: Callable[[], Any]) -> Any:
        return fn()

    def cut(self, hang: bool = False) -> int:
        """Reset every connection and refuse new ones (``hang``: accept new ones and never
        answer, as a host that is down behind a network that drops packets); how many
        connections were open."""
        def do() -> int:
            self.up = False
            self.hang = hang
            n = len(self.pipes)
            for p in list(self.pipes):
                p.abort()
            return n
        return self._call(do)

    def restore(self) -> None:
        def do() -> None:
            self.up = True
            for w in list(self.held):
                w.transport.abort()
            self.held.clear()
        self._call(do)

    def lose_next_commit_answer(self, min_bytes: int = 64 * 1024) -> None:
        def do() -> None:
            self.commit_answer_lost.clear()
            self._commit_trap = min_bytes
        self._call(do)

    def close(self) -> None:
        def do() -> None:
            for p in list(self.pipes):
                p.abort()
            for w in list(self.held):
                w.transport.abort()
            if self._server is not None:
                self._server.close()
        with contextlib.suppress(Exception):
            self._call(do)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self.up:
            self.refused += 1
            if not self.hang:
                writer.transport.abort()
                return
            self.held.add(writer)  # silent until restore() resets it
            with contextlib.suppress(OSError, asyncio.IncompleteReadError):
                while await reader.read(65536):
                    pass
            self.held.discard(writer)
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            writer.transport.abort()
            return
        self.accepted += 1
        pipe = _Pipe(writer, up_writer)
        self.pipes.add(pipe)
        try:
            await asyncio.gather(self._client_to_db(reader, pipe),
                                 self._db_to_client(up_reader, pipe))
        finally:
            self.pipes.discard(pipe)
            pipe.abort()

    async def _client_to_db(self, reader: asyncio.StreamReader, pipe: _Pipe) -> None:
        with contextlib.suppress(OSError, asyncio.IncompleteReadError):
            while data := await reader.read(65536):
                # PostgreSQL's simple query 'Q' carrying COMMIT (how psycopg commits)
                commit = data[:1] == b"Q" and b"COMMIT" in data[:16]
                if commit and self._commit_trap is not None and \
                        pipe.sent_in_txn > self._commit_trap:
                    self._commit_trap = None
                    pipe.swallow = True
                pipe.sent_in_txn = 0 if commit else pipe.sent_in_txn + len(data)
                pipe.upstream.write(data)
                await pipe.upstream.drain()
        pipe.abort()

    async def _db_to_client(self, reader: asyncio.StreamReader, pipe: _Pipe) -> None:
        with contextlib.suppress(OSError, asyncio.IncompleteReadError):
            while data := await reader.read(65536):
                if pipe.swallow:  # the database answered the COMMIT: it is done
                    self.commit_answer_lost.set()
                    break
                pipe.client.write(data)
                await pipe.client.drain()
        pipe.abort()


# --- recordings ------------------------------------------------------------------------------


@dataclass
class ChunkCheck:
    """What a recording's stored chunks say: every payload decoded, seq numbers in order."""

    seqs: list[int]
    samples: list[int]
    t0: list[float]
    t_end: float  # device time just after the last stored sample
    data: np.ndarray = field(repr=False)

    @property
    def contiguous(self) -> bool:
        return self.seqs == list(range(len(self.seqs)))


def check_chunks(engine: Engine, session_id: int, channels: int | None = None,
                 rate_hz: float = 1000.0) -> ChunkCheck:
    """Read every chunk of a session straight from the database and decode it; fails on a
    payload that does not decode to ``samples`` rows, or device time that is not continuous
    within and across chunks."""
    with Session(engine) as db:
        rows = db.execute(select(RecordingChunk.seq, RecordingChunk.t0, RecordingChunk.samples,
                                 RecordingChunk.channels, RecordingChunk.payload)
                          .where(RecordingChunk.session_id == session_id)
                          .order_by(RecordingChunk.seq)).all()
    parts = []
    for seq, t0, samples, nch, payload in rows:
        assert channels is None or nch == channels, (seq, nch, channels)
        assert len(payload) == samples * nch * PAYLOAD_DTYPE.itemsize, (seq, len(payload))
        block = np.frombuffer(payload, dtype=PAYLOAD_DTYPE).reshape(samples, nch)
        assert np.isclose(block[0, 0], t0, atol=1e-3), (seq, block[0, 0], t0)  # t is column 0
        parts.append(block)
    data = np.concatenate(parts) if parts else np.empty((0, channels or 1), np.float32)
    if data.shape[0] > 1:
        steps = np.diff(data[:, 0].astype(np.float64))
        # float32 t: steps of 1 ms within float32's resolution of the device time
        assert np.allclose(steps, 1.0 / rate_hz, atol=2e-4), \
            f"device time jumps in the recording of session {session_id}"
    t_end = (rows[-1].t0 + rows[-1].samples / rate_hz) if rows else 0.0
    return ChunkCheck([r.seq for r in rows], [r.samples for r in rows],
                      [r.t0 for r in rows], t_end, data)


def chunk_count(engine: Engine, session_id: int) -> int:
    with Session(engine) as db:
        return len(db.scalars(select(RecordingChunk.seq).where(
            RecordingChunk.session_id == session_id)).all())


# --- a session of the API, as a client sees it -----------------------------------------------


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def sim_device(seed: int, task: str = "vertical") -> dict[str, Any]:
    return {"kind": "sim", "task": task, "scenario": "normal", "virtual_patient_seed": seed}


def start_session(http: httpx.Client, token: str, patient_id: int, device: dict[str, Any],
                  tuner: bool = True) -> int:
    r = http.post(S, headers=bearer(token), json={"patient_id": patient_id, "tuner": tuner,
                                                  "device": device})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def session_state(http: httpx.Client, token: str, sid: int) -> dict[str, Any]:
    r = http.get(f"{S}/{sid}", headers=bearer(token))
    assert r.status_code == 200, r.text
    return r.json()


def timing_window(before: dict[int, dict[str, Any]], after: dict[int, dict[str, Any]],
                  ids: Iterable[int]) -> tuple[int, int]:
    """(chunks, late chunks) of the sessions between two readings of their ``timing``;
    chunks so late that the loop restarted its schedule count as late too."""
    chunks = late = 0
    for s in ids:
        chunks += after[s]["chunks"] - before[s]["chunks"]
        late += (after[s]["late"] - before[s]["late"]
                 + after[s]["resyncs"] - before[s]["resyncs"])
    return chunks, late


def problem(r: httpx.Response) -> str:
    """The ``detail`` of a JSON problem body (fails for any other body)."""
    assert r.headers.get("content-type", "").startswith("application/json"), \
        (r.status_code, r.headers.get("content-type"), r.text[:300])
    body = json.loads(r.text)
    assert isinstance(body.get("detail"), str) and body["detail"], body
    return body["detail"]
