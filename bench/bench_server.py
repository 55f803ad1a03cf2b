"""Server benchmark: profile GET and profile save latency at a fixed request rate, on SQLite
and (when a URL is given) PostgreSQL, against a real `exotune serve` on 127.0.0.1.

Open loop: requests are sent on a fixed schedule and latency counts from the scheduled time,
so a slow server cannot hide its queueing. Bounded: each phase runs a fixed number of
requests and stops.

    .venv/bin/python bench/bench_server.py [--postgres URL] [--rate 200] [--seconds 10]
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
from datetime import date
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ADMIN = "bench-admin@exotune.local"
PASSWORD = "bench-password-0123456789"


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


def seed(base: str, n_patients: int) -> tuple[dict[str, str], list[int], dict]:
    c = httpx.Client(base_url=base, timeout=30)
    tok = c.post("/api/v1/auth/login", data={"username": ADMIN, "password": PASSWORD}).json()
    h = {"Authorization": f"Bearer {tok['access_token']}"}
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
    return h, ids, spec


async def run_phase(base: str, headers: dict[str, str], rate: float, n: int,
                    make_request) -> tuple[np.ndarray, dict[int, int]]:
    latencies: list[float] = []
    codes: dict[int, int] = {}
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30,
                                 limits=limits) as client:
        start = time.perf_counter() + 0.2
        tasks = []

        async def one(k: int) -> None:
            scheduled = start + k / rate
            delay = scheduled - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            method, url, body, done = make_request(k)
            r = None
            for _attempt in range(2):  # a keep-alive connection the server just closed
                try:
                    r = await client.request(method, url, json=body)
                    break
                except httpx.TransportError:
                    continue
            latencies.append(time.perf_counter() - scheduled)
            code = r.status_code if r is not None else 0
            codes[code] = codes.get(code, 0) + 1
            if done is not None:
                done(r)

        for k in range(n):
            tasks.append(asyncio.create_task(one(k)))
        await asyncio.gather(*tasks)
    return np.array(latencies) * 1e3, codes


def bench_backend(name: str, url: str, rate: float, seconds: float) -> list[list[str]]:
    with tempfile.TemporaryDirectory() as data_dir:
        if url.startswith("postgresql"):
            reset_postgres(url)
        proc, base = start_server(url, data_dir)
        try:
            headers, ids, spec = seed(base, 400)
            n = int(rate * seconds)
            rng = random.Random(1)
            latest = dict.fromkeys(ids, 1)
            free = list(ids)

            def get(k: int):
                pid = rng.choice(ids)
                return "GET", f"/api/v1/patients/{pid}/profiles/1", None, None

            def save_with(change):
                def make(k: int):
                    # A patient with no save in flight, so base_version is the latest.
                    pid = free.pop(0) if free else rng.choice(ids)
                    body_spec = change(json.loads(json.dumps(spec)), k)
                    body = {"base_version": latest[pid], "reason": f"bench save {k}",
                            "spec": body_spec}

                    def done(r: httpx.Response | None) -> None:
                        if r is not None and r.status_code == 201:
                            latest[pid] = r.json()["version"]
                        free.append(pid)

                    return "POST", f"/api/v1/patients/{pid}/profiles", body, done
                return make

            def device_change(s: dict, k: int) -> dict:
                s["device"]["gain_bicep"] = 5.0 + (k % 100) / 10.0
                return s

            def controller_change(s: dict, k: int) -> dict:
                s["controllers"]["f_Ed"]["inputs"][1]["terms"][1]["mf"]["sigma"] = (
                    3.0 + (k % 1000) / 1000.0)
                return s

            rows = []
            for label, maker, target in (
                    ("GET profile", get, 20.0),
                    ("save (device settings changed)", save_with(device_change), 50.0),
                    ("save (a controller changed: checks run)", save_with(controller_change),
                     50.0)):
                lat, codes = asyncio.run(run_phase(base, headers, rate, n, maker))
                p50, p95, p99 = np.percentile(lat, [50, 95, 99])
                ok = "yes" if p99 <= target else "NO"
                rows.append([name, label, f"{rate:.0f}", str(n), f"{p50:.1f}", f"{p95:.1f}",
                             f"{p99:.1f}", f"{lat.max():.1f}",
                             " ".join(f"{k}:{v}" for k, v in sorted(codes.items())),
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--postgres", default=os.environ.get("EXOTUNE_TEST_POSTGRES_URL"),
                    help="PostgreSQL URL (its public schema is wiped); default "
                         "$EXOTUNE_TEST_POSTGRES_URL")
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        rows += bench_backend("SQLite", f"sqlite:///{d}/bench.db", args.rate, args.seconds)
    if args.postgres:
        rows += bench_backend("PostgreSQL", args.postgres, args.rate, args.seconds)
    cpu = next((line.split(":", 1)[1].strip() for line in
                Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown")
    head = ["backend", "request", "rate /s", "requests", "p50 ms", "p95 ms", "p99 ms",
            "max ms", "status codes", "target"]
    lines = [f"Server benchmark, {date.today().isoformat()}, {cpu}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}; one uvicorn process on 127.0.0.1, load "
             "generator on the same machine", "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "bench" / "results"
    out.mkdir(exist_ok=True)
    (out / "bench_server.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
