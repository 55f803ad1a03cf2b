"""Server benchmark: profile GET and profile save latency at a fixed request rate, on SQLite
and (when a URL is given) PostgreSQL, against a real `exotune serve` on 127.0.0.1.

Open loop: requests are sent on a fixed schedule and latency counts from the scheduled time,
so a slow server cannot hide its queueing (nor can a late load generator: its lateness counts
against the server). Bounded: each phase runs a fixed number of requests and stops.

The load generator shares the machine's cores with the server, so it is lean: raw asyncio
streams (uvloop when installed) over keep-alive connections, requests encoded before the
schedule starts (a save's body is joined from pre-encoded parts when it is sent, as its
base_version is known only then), responses read by Content-Length. Python's httpx at 200
requests/s took about half a core from the server.

Besides latency, each row gives the server process's CPU time per request (user + system,
from /proc, its checks child included): unlike latency it is meaningful on a busy machine;
and on PostgreSQL, that of the database backends serving it (found by their application
name), when they run on this machine.

    .venv/bin/python bench/bench_server.py [--postgres URL] [--rate 200] [--seconds 10]
        [--phases get,save,check,mixed] [--backends sqlite,postgresql] [--mixed-saves 0.1]

Phases: GET of a version; saves changing a device setting (checks answered by the cache);
saves changing a controller (1,000 distinct controllers cycling through the 512-entry cache:
every save runs the checks); a mixed load (by default 10% saves), beyond the issue's targets.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ADMIN = "bench-admin@exotune.local"
PASSWORD = "bench-password-0123456789"
#: Requests sent (at the phase's rate, not measured) before each phase: the first requests of a
#: process compile SQL and warm caches, which a long-running server has done long before.
WARMUP = 100
#: Connections the generator may open; a request waits for one only past this many in flight.
MAX_CONNECTIONS = 256
#: uvicorn closes a keep-alive connection idle for 5 s; the generator reuses one idle for less.
KEEP_ALIVE_S = 4.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def reset_postgres(url: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


def start_server(url: str, data_dir: str) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {**os.environ, "EXOTUNE_DATABASE_URL": url, "EXOTUNE_SECRET_KEY": "b" * 48,
           "EXOTUNE_ADMIN_EMAIL": ADMIN, "EXOTUNE_ADMIN_PASSWORD": PASSWORD,
           "EXOTUNE_CREATE_DEMO": "false", "EXOTUNE_DATA_DIR": data_dir,
           "EXOTUNE_LOGIN_MAX_ATTEMPTS_PER_ADDRESS": "100000"}
    subprocess.run([sys.executable, "-m", "server.cli", "db", "upgrade"], env=env, check=True,
                   cwd=ROOT, capture_output=True)
    log = open(Path(data_dir) / "server.log", "wb")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port)],
                            env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not become ready within 60 s")


def seed(base: str, n_patients: int) -> tuple[str, list[int], dict]:
    c = httpx.Client(base_url=base, timeout=30)
    tok = c.post("/api/v1/auth/login", data={"username": ADMIN, "password": PASSWORD}).json()
    token = tok["access_token"]
    h = {"Authorization": f"Bearer {token}"}
    team = c.post("/api/v1/care-teams", json={"name": "bench"}, headers=h).json()
    from sim_device.settings import TuningProfile

    spec = TuningProfile().model_dump(mode="json", by_alias=True)
    ids = []
    for i in range(n_patients):
        p = c.post("/api/v1/patients", json={"code": f"B-{i:04d}", "team_id": team["id"]},
                   headers=h).json()
        r = c.post(f"/api/v1/patients/{p['id']}/profiles",
                   json={"base_version": None, "reason": "bench seed", "spec": spec}, headers=h)
        r.raise_for_status()
        ids.append(p["id"])
    return token, ids, spec


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (all its threads) and of its child
    processes (the server checks rule bases in one)."""
    total = 0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if stat.parent.name == str(pid) or fields[1] == str(pid):
            total += int(fields[11]) + int(fields[12])
    return total / CLK_TCK


#: The application name the benchmarked server's PostgreSQL connections carry, so that their
#: backend processes can be told from other clients'.
PG_APPLICATION = "exotune-bench"


class PgBackends:
    """CPU time of the PostgreSQL backends serving the benchmarked server, from /proc (so
    only for a server on this machine; None otherwise): the work each request makes
    PostgreSQL do, which the server's own CPU does not include."""

    def __init__(self, url: str) -> None:
        from sqlalchemy import create_engine

        # Our own connection has another application name, so it is not counted.
        self.engine = create_engine(url, isolation_level="AUTOCOMMIT")

    def _pids(self) -> list[int]:
        from sqlalchemy import text

        with self.engine.connect() as conn:
            return list(conn.execute(text(
                "SELECT pid FROM pg_stat_activity WHERE application_name = :name"),
                {"name": PG_APPLICATION}).scalars())

    def snapshot(self) -> dict[int, int] | None:
        """Clock ticks of each backend now; None if they are not on this machine."""
        out = {}
        for pid in self._pids():
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                return None
            out[pid] = int(fields[11]) + int(fields[12])
        return out

    @staticmethod
    def seconds(before: dict[int, int] | None, after: dict[int, int] | None) -> float | None:
        """CPU seconds between two snapshots (a backend started in between: all of its)."""
        if before is None or after is None:
            return None
        return sum(t - before.get(pid, 0) for pid, t in after.items()) / CLK_TCK

    def close(self) -> None:
        self.engine.dispose()


def with_application_name(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).update_query_dict({"application_name": PG_APPLICATION}).render_as_string(
        hide_password=False)


# --- the load generator --------------------------------------------------------------------


class Http:
    """HTTP/1.1 over keep-alive connections to one host: a pool of idle connections, opened
    as needed up to MAX_CONNECTIONS."""

    def __init__(self, host: str, port: int, token: str) -> None:
        self.host, self.port = host, port
        self.head = (f"Host: {host}:{port}\r\nAuthorization: Bearer {token}\r\n").encode()
        self.idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter, float]] = []
        self.open = 0
        self.freed = asyncio.Condition()

    def encode(self, method: str, path: str, body: bytes | None = None) -> bytes:
        start = f"{method} {path} HTTP/1.1\r\n".encode() + self.head
        if body is None:
            return start + b"\r\n"
        return (start + b"Content-Type: application/json\r\nContent-Length: "
                + str(len(body)).encode() + b"\r\n\r\n" + body)

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        reader, writer = await asyncio.open_connection(self.host, self.port)
        writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return reader, writer

    async def _take(self, fresh: bool = False
                    ) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        while True:
            while self.idle and not fresh:
                reader, writer, used = self.idle.pop()
                if time.monotonic() - used < KEEP_ALIVE_S:
                    return reader, writer
                writer.close()  # the server may be closing it right now
                self.open -= 1
            if self.open >= MAX_CONNECTIONS and self.idle:  # room for a fresh one
                self.idle.pop(0)[1].close()
                self.open -= 1
            if self.open < MAX_CONNECTIONS:
                self.open += 1
                try:
                    return await self._connect()
                except OSError:
                    self.open -= 1
                    raise
            async with self.freed:
                await self.freed.wait()

    async def _give(self, conn: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None) -> None:
        if conn is None:
            self.open -= 1
        else:
            self.idle.append((*conn, time.monotonic()))
        async with self.freed:
            self.freed.notify()

    async def warm(self, n: int) -> None:
        """Open ``n`` connections before a phase, as a steady client would have them."""
        while self.open < n:
            self.open += 1
            self.idle.append((*await self._connect(), time.monotonic()))

    async def send(self, request: bytes) -> tuple[int, bytes]:
        """(status, body); status 0 if the request failed twice (a keep-alive connection the
        server closed is retried once on a new one)."""
        for attempt in range(2):
            conn = await self._take(fresh=attempt > 0)
            reader, writer = conn
            try:
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                lower = head.lower()
                at = lower.find(b"\r\ncontent-length:") + 17
                length = int(head[at:head.index(b"\r\n", at)]) if at >= 17 else 0
                body = await reader.readexactly(length) if length else b""
            except (OSError, asyncio.IncompleteReadError, ValueError):
                writer.close()
                await self._give(None)
                continue
            if b"\r\nconnection: close" in lower:
                writer.close()
                await self._give(None)
            else:
                await self._give(conn)
            return int(head[9:12]), body
        return 0, b""

    def close(self) -> None:
        for _, writer, _used in self.idle:
            writer.close()


#: A request for the k-th slot: (request bytes, what to do with the answer).
Make = Callable[[int], tuple[bytes, Callable[[int, bytes], None] | None]]


@dataclass
class Phase:
    latencies_ms: list[float] = field(default_factory=list)
    codes: dict[int, int] = field(default_factory=dict)
    server_cpu_s: float = 0.0
    postgres_cpu_s: float | None = None
    wall_s: float = 0.0


async def run_schedule(http: Http, rate: float, n: int, make: Make,
                       out: dict[str, Phase], label_of: Callable[[int], str]) -> None:
    """Send n requests at ``rate``, the k-th at start + k/rate, each on its own task;
    latency counts from the scheduled time (perf_counter: uvloop's loop.time() is in whole
    milliseconds)."""
    clock = time.perf_counter
    start = clock() + 0.05
    tasks = []

    async def one(k: int, scheduled: float) -> None:
        request, done = make(k)
        status, body = await http.send(request)
        phase = out[label_of(k)]
        phase.latencies_ms.append((clock() - scheduled) * 1e3)
        phase.codes[status] = phase.codes.get(status, 0) + 1
        if done is not None:
            done(status, body)

    for k in range(n):
        scheduled = start + k / rate
        delay = scheduled - clock()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(k, scheduled)))
    await asyncio.gather(*tasks)


async def run_phase(base: str, token: str, pid: int, rate: float, n: int, make: Make,
                    label_of: Callable[[int], str] = lambda _k: "all",
                    postgres: PgBackends | None = None) -> dict[str, Phase]:
    host, port = base.removeprefix("http://").split(":")
    http = Http(host, int(port), token)
    await http.warm(32)
    warm: dict[str, Phase] = {label_of(k): Phase() for k in range(WARMUP)}
    await run_schedule(http, rate, WARMUP, make, warm, label_of)
    out = {label_of(k): Phase() for k in range(n)}
    pg0 = postgres.snapshot() if postgres else None
    cpu0, t0 = cpu_seconds(pid), time.perf_counter()
    await run_schedule(http, rate, n, lambda k: make(WARMUP + k), out,
                       lambda k: label_of(WARMUP + k))
    cpu, wall = cpu_seconds(pid) - cpu0, time.perf_counter() - t0
    pg = PgBackends.seconds(pg0, postgres.snapshot()) if postgres else None
    http.close()
    for phase in out.values():
        phase.wall_s = wall
        # The phase's CPU, shared by the requests in proportion to their count (a mixed
        # phase gets one figure per request overall).
        phase.server_cpu_s = cpu
        phase.postgres_cpu_s = pg
    return out


def new_loop() -> asyncio.AbstractEventLoop:
    try:
        import uvloop

        return uvloop.new_event_loop()
    except ImportError:  # pragma: no cover - uvicorn[standard] brings it
        return asyncio.new_event_loop()


def bench_backend(name: str, url: str, rate: float, seconds: float, mixed_saves: float,
                  only: list[str]) -> list[list[str]]:
    with tempfile.TemporaryDirectory() as data_dir:
        postgres = None
        if url.startswith("postgresql"):
            reset_postgres(url)
            postgres = PgBackends(url)
            url = with_application_name(url)
        proc, base = start_server(url, data_dir)
        try:
            token, ids, spec = seed(base, 400)
            host, port = base.removeprefix("http://").split(":")
            probe = Http(host, int(port), token)  # for encoding only
            n = int(rate * seconds)
            rng = random.Random(1)
            latest = dict.fromkeys(ids, 1)
            free = list(ids)
            get_requests = {pid: probe.encode("GET", f"/api/v1/patients/{pid}/profiles/1")
                            for pid in ids}

            def get(_k: int) -> tuple[bytes, None]:
                return get_requests[rng.choice(ids)], None

            def device_change(s: dict, k: int) -> dict:
                s["device"]["gain_bicep"] = 5.0 + (k % 100) / 10.0
                return s

            def controller_change(s: dict, k: int) -> dict:
                s["controllers"]["f_Ed"]["inputs"][1]["terms"][1]["mf"]["sigma"] = (
                    3.0 + (k % 1000) / 1000.0)
                return s

            def save_with(change: Callable[[dict, int], dict], slots: int) -> Make:
                # The spec of each slot, encoded before the phase.
                specs = [json.dumps(change(json.loads(json.dumps(spec)), k)).encode()
                         for k in range(slots)]

                def make(k: int) -> tuple[bytes, Callable[[int, bytes], None]]:
                    # A patient with no save in flight, so base_version is the latest.
                    pid = free.pop(0) if free else rng.choice(ids)
                    body = b"".join((b'{"base_version":', str(latest[pid]).encode(),
                                     b',"reason":"bench save ', str(k).encode(),
                                     b'","spec":', specs[k], b"}"))

                    def done(status: int, answer: bytes) -> None:
                        if status == 201:
                            latest[pid] = json.loads(answer)["version"]
                        free.append(pid)

                    return probe.encode("POST", f"/api/v1/patients/{pid}/profiles", body), done
                return make

            slots = WARMUP + n
            every = max(1, round(1 / mixed_saves)) if mixed_saves > 0 else 0
            mixed_save = save_with(device_change, slots)

            def mixed(k: int) -> tuple[bytes, Callable[[int, bytes], None] | None]:
                return mixed_save(k) if every and k % every == 0 else get(k)

            def mixed_label(k: int) -> str:
                return "save" if every and k % every == 0 else "GET"

            rows = []
            phases: dict[str, tuple[str, Make, Callable[[int], str],
                                    dict[str, tuple[str, float]]]]
            phases = {
                "get": ("", get, lambda _k: "all", {"all": ("GET profile", 20.0)}),
                "save": ("", save_with(device_change, slots), lambda _k: "all",
                         {"all": ("save (device settings changed)", 50.0)}),
                "check": ("", save_with(controller_change, slots), lambda _k: "all",
                          {"all": ("save (a controller changed: checks run)", 50.0)}),
            }
            if every:
                share = f"{100 / every:.0f}%"
                phases["mixed"] = (f"mixed, {share} saves: ", mixed, mixed_label,
                                   {"GET": ("GET profile", 20.0),
                                    "save": ("save (device settings changed)", 50.0)})
            for prefix, make, label_of, targets in (phases[p] for p in only if p in phases):
                loop = new_loop()
                try:
                    out = loop.run_until_complete(
                        run_phase(base, token, proc.pid, rate, n, make, label_of, postgres))
                finally:
                    loop.close()
                total = sum(len(p.latencies_ms) for p in out.values())
                for key, (label, target) in targets.items():
                    phase = out[key]
                    lat = np.array(phase.latencies_ms)
                    p50, p95, p99 = np.percentile(lat, [50, 95, 99])
                    ok = "yes" if p99 <= target else "NO"
                    this_rate = rate * len(lat) / total
                    rows.append([
                        name, prefix + label, f"{this_rate:.0f}", str(len(lat)), f"{p50:.1f}",
                        f"{p95:.1f}", f"{p99:.1f}", f"{lat.max():.1f}",
                        f"{1e3 * phase.server_cpu_s / total:.2f}",
                        "" if phase.postgres_cpu_s is None
                        else f"{1e3 * phase.postgres_cpu_s / total:.2f}",
                        " ".join(f"{k}:{v}" for k, v in sorted(phase.codes.items())),
                        f"<= {target:.0f} ms: {ok}"])
            return rows
        except Exception:
            print((Path(data_dir) / "server.log").read_text()[-3000:], file=sys.stderr)
            raise
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
            if postgres is not None:
                postgres.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--postgres", default=os.environ.get("EXOTUNE_TEST_POSTGRES_URL"),
                    help="PostgreSQL URL (its public schema is wiped); default "
                         "$EXOTUNE_TEST_POSTGRES_URL")
    ap.add_argument("--rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    ap.add_argument("--mixed-saves", type=float, default=0.1,
                    help="share of saves in the extra mixed phase (0: no mixed phase)")
    ap.add_argument("--backends", default="sqlite,postgresql",
                    help="which databases, in order (default: %(default)s; PostgreSQL only "
                         "with a URL)")
    ap.add_argument("--phases", default="get,save,check,mixed",
                    help="which phases, in order (default: %(default)s)")
    args = ap.parse_args()
    only = args.phases.split(",")
    backends = args.backends.split(",")
    rows = []
    if "sqlite" in backends:
        with tempfile.TemporaryDirectory() as d:
            rows += bench_backend("SQLite", f"sqlite:///{d}/bench.db", args.rate,
                                  args.seconds, args.mixed_saves, only)
    if "postgresql" in backends and args.postgres:
        rows += bench_backend("PostgreSQL", args.postgres, args.rate, args.seconds,
                              args.mixed_saves, only)
    cpu = next((line.split(":", 1)[1].strip() for line in
                Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown")
    load = os.getloadavg()[0]
    head = ["backend", "request", "rate /s", "requests", "p50 ms", "p95 ms", "p99 ms",
            "max ms", "server CPU ms/req", "PostgreSQL CPU ms/req", "status codes", "target"]
    lines = [f"Server benchmark, {date.today().isoformat()}, {cpu}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}; one uvicorn process on 127.0.0.1, load "
             f"generator on the same machine; load average at the end {load:.2f}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "bench" / "results"
    out.mkdir(exist_ok=True)
    (out / "bench_server.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
