"""Session benchmark: 8 simulated sessions at 1 kHz and 10 telemetry subscribers against one
real `exotune serve` on 127.0.0.1, for a fixed time.

Reports the device loops' late chunks (> 5 ms after their deadline), the latency from the
device loop publishing a frame to a WebSocket client receiving it, the recording writers' CPU
per session, and the server process's total CPU. Bounded: it runs --seconds and stops.

Beside the server, one probe process per CPU (pinned to it, SCHED_RR above the loops where
permitted) wakes every millisecond and notes when it is more than 5 ms late. When every
probe is late at once, the whole machine stood still (a virtual machine paused by its host,
say) and no code in the server could have kept its deadline; the late chunks that fall in
such a stall are reported apart, so a miss can be told from the server's own lateness.

    .venv/bin/python bench/bench_sessions.py [--sessions 8] [--subscribers 10] [--seconds 30]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets
from proc_cpu import steal_seconds, tree_cpu_seconds
from stall_probes import late_within, machine_stalls, start_probes

ROOT = Path(__file__).resolve().parents[1]
ADMIN = "bench-admin@exotune.local"
PASSWORD = "bench-password-0123456789"
API = "/api/v1"
TASKS = ("vertical", "horizontal", "push")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: str, port: int) -> subprocess.Popen[bytes]:
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")},
           "EXOTUNE_DATA_DIR": data_dir, "EXOTUNE_ADMIN_EMAIL": ADMIN,
           "EXOTUNE_ADMIN_PASSWORD": PASSWORD, "EXOTUNE_PORT": str(port)}
    log = open(Path(data_dir) / "server.log", "wb")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--host",
                             "127.0.0.1", "--port", str(port)], env=env, cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise SystemExit((Path(data_dir) / "server.log").read_text())
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not start within 120 s")


async def subscriber(url: str, seconds: float, latencies: list[float],
                     counts: list[int]) -> None:
    n = 0
    async with websockets.connect(url, max_size=2**20) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            now = time.time()
            frame = json.loads(msg)
            if "wall_time" in frame:
                latencies.append((now - frame["wall_time"]) * 1e3)
                n += 1
    counts.append(n)


async def run(args: argparse.Namespace) -> dict[str, object]:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as data:
        proc = start_server(data, port)
        try:
            async with httpx.AsyncClient(base_url=base, timeout=30) as http:
                token = (await http.post(f"{API}/auth/login", data={
                    "username": ADMIN, "password": PASSWORD})).json()["access_token"]
                h = {"Authorization": f"Bearer {token}"}
                patient = (await http.get(f"{API}/patients", headers=h)).json()[0]["id"]
                ids = []
                for i in range(args.sessions):
                    r = await http.post(f"{API}/sessions", headers=h, json={
                        "patient_id": patient, "tuner": True, "device": {
                            "kind": "sim", "task": TASKS[i % 3], "scenario": "normal",
                            "virtual_patient_seed": i + 1}})
                    r.raise_for_status()
                    ids.append(r.json()["id"])
                await asyncio.sleep(1.0)  # let every loop settle before measuring
                before = {s: (await http.get(f"{API}/sessions/{s}", headers=h)).json()["live"][
                    "timing"] for s in ids}
                probes = start_probes(data, args.seconds + 0.5)
                cpu0, t0 = tree_cpu_seconds(proc.pid), time.monotonic()
                steal0 = steal_seconds()
                latencies: list[float] = []
                counts: list[int] = []
                await asyncio.gather(*(subscriber(
                    f"ws://127.0.0.1:{port}{API}/sessions/{ids[k % len(ids)]}/telemetry"
                    f"?rate={args.rate}&token={token}", args.seconds, latencies, counts)
                    for k in range(args.subscribers)))
                elapsed = time.monotonic() - t0
                cpu1 = tree_cpu_seconds(proc.pid)
                steal1 = steal_seconds()
                cpu = {k: cpu1[k] - cpu0[k] for k in cpu1}
                after = {s: (await http.get(f"{API}/sessions/{s}", headers=h)).json()["live"][
                    "timing"] for s in ids}
                for s in ids:
                    await http.post(f"{API}/sessions/{s}/stop", headers=h)
                stalls, cpu_stalls, probes_realtime = machine_stalls(probes)
        finally:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
    chunks = sum(after[s]["chunks"] - before[s]["chunks"] for s in ids)
    # a chunk more than RESYNC_S late restarts the schedule and is counted apart; it is late
    resyncs = sum(after[s]["resyncs"] - before[s]["resyncs"] for s in ids)
    late = sum(after[s]["late"] - before[s]["late"] for s in ids) + resyncs
    window = window_lateness(ids, before, after, stalls, cpu_stalls)
    rec = [(after[s]["recording_cpu_s"] - before[s]["recording_cpu_s"]) / elapsed * 100
           for s in ids]
    loop = [(after[s]["loop_busy_s"] - before[s]["loop_busy_s"]) / elapsed * 100 for s in ids]
    lat = np.array(latencies)
    return {
        "sessions": args.sessions, "subscribers": args.subscribers, "rate_hz": args.rate,
        "seconds": round(elapsed, 1), "chunks": chunks, "late_chunks": late,
        "resyncs": resyncs, "late_share_pct": 100 * late / max(1, chunks),
        **window, "probes_realtime": probes_realtime,
        "max_late_ms_since_start": max(after[s]["max_late_ms"] for s in ids),
        "frames_per_subscriber_per_s": float(np.mean(counts)) / elapsed,
        "latency_ms": {q: float(np.percentile(lat, q)) for q in (50, 95, 99)},
        "latency_max_ms": float(lat.max()),
        "recording_cpu_pct_of_core_per_session": {"mean": float(np.mean(rec)),
                                                  "max": float(np.max(rec))},
        "loop_busy_pct_of_core_per_session": float(np.mean(loop)),
        "server_cpu_pct_of_one_core": 100 * cpu["server"] / elapsed,
        "device_host_cpu_pct_of_one_core": 100 * cpu["children"] / elapsed,
        "steal_ms_per_s": {k: round(1000 * (steal1[k] - steal0.get(k, 0.0)) / elapsed, 2)
                           for k in steal1},
    }


def window_lateness(ids: list[int], before: dict[int, dict[str, Any]],
                    after: dict[int, dict[str, Any]],
                    stalls: list[tuple[float, float]],
                    cpu_stalls: list[tuple[float, float]]) -> dict[str, Any]:
    """The worst lateness within the measured window, and whether the loops were late
    together (a stall of the whole process) or each on its own.

    ``max_late_ms`` counts from the session's start (its start-up included), so the worst
    comes from the late chunks each session lists with their time (``recent_late``) that
    are newer than its first snapshot, and, when none is, from the lateness histogram."""
    edges = after[ids[0]]["lateness_edges_ms"]
    hist = [sum(after[s]["lateness_hist"][i] - before[s]["lateness_hist"][i] for s in ids)
            for i in range(len(edges) + 1)]
    events: list[tuple[float, float, int]] = []
    complete = True
    for s in ids:
        seen = max((m for m, _ in before[s]["recent_late"]), default=-math.inf)
        mine = [(m, ms, s) for m, ms in after[s]["recent_late"] if m > seen]
        complete &= len(mine) >= (after[s]["late"] + after[s]["resyncs"]
                                  - before[s]["late"] - before[s]["resyncs"])
        events += mine
    events.sort()
    if events:
        worst: float = max(ms for _, ms, _ in events)
    else:  # nothing over 5 ms: the upper edge of the highest bucket that has chunks
        top = max((i for i, n in enumerate(hist) if n), default=0)
        worst = edges[min(top, len(edges) - 1)]
    # One episode: late chunks whose stalls (start = chunk start - lateness) overlap.
    episodes: list[tuple[float, set[int]]] = []
    for m, ms, s in events:
        if episodes and m - ms / 1e3 <= episodes[-1][0] + 0.002:
            episodes[-1] = (max(episodes[-1][0], m), episodes[-1][1] | {s})
        else:
            episodes.append((m, {s}))
    together = sum(1 for _, ss in episodes if len(ss) == len(ids))
    # A late chunk waited from (its start - lateness) to its start; it fell in a machine
    # stall when that wait overlaps one (1 ms of slack: the probes wake once a millisecond).
    def within(spans: list[tuple[float, float]]) -> int:
        return late_within([(m, ms) for m, ms, _ in events], spans)

    return {"machine_stalls": len(stalls),
            "machine_stall_max_ms": max(((b - a) * 1e3 for a, b in stalls), default=0.0),
            "late_in_machine_stalls": within(stalls),
            "cpu_stalls": len(cpu_stalls),
            "cpu_stall_max_ms": max(((b - a) * 1e3 for a, b in cpu_stalls), default=0.0),
            "late_in_cpu_stalls": within(cpu_stalls),
            "max_late_ms": worst, "max_late_exact": bool(events) and complete,
            "lateness_hist": dict(zip([*map(str, edges), "inf"], hist, strict=True)),
            "late_episodes": len(episodes), "late_episodes_all_sessions": together}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--subscribers", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    # at least one subscriber: the telemetry latency is one of the measurements
    if not (1 <= args.sessions <= 64 and 1 <= args.subscribers <= 200
            and 1 <= args.seconds <= 600):
        raise SystemExit("--sessions 1..64, --subscribers 1..200, --seconds 1..600")
    load0 = os.getloadavg()[0]
    res = asyncio.run(run(args))
    res["load_before"], res["load_after"] = load0, os.getloadavg()[0]
    lat = res["latency_ms"]
    rec = res["recording_cpu_pct_of_core_per_session"]
    print(f"# bench_sessions {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"{res['sessions']} sessions x 1 kHz, {res['subscribers']} subscribers at "
          f"{res['rate_hz']:g} Hz, {res['seconds']} s\n")
    print("| measurement | value | target |")
    print("|---|---|---|")
    ok = lambda c: "met" if c else "NOT MET"  # noqa: E731
    worst = (f"worst {res['max_late_ms']:.1f} ms" if res["max_late_exact"] else
             f"worst >= {res['max_late_ms']:.1f} ms" if res["late_chunks"] else
             f"worst <= {res['max_late_ms']:g} ms")
    print(f"| device-loop chunks later than 5 ms | {res['late_chunks']} of {res['chunks']} "
          f"({res['late_share_pct']:.3f} %), {worst}; {res['late_episodes']} episodes, "
          f"{res['late_episodes_all_sessions']} with all {res['sessions']} loops late | "
          f"< 0.1 %: {ok(res['late_share_pct'] < 0.1)} |")
    outside = res["late_chunks"] - res["late_in_machine_stalls"]
    print(f"| machine stalls (every CPU's probe > 5 ms late at once) | "
          f"{res['machine_stalls']}, longest {res['machine_stall_max_ms']:.1f} ms; late "
          f"chunks in them: {res['late_in_machine_stalls']} | probes at real-time priority: "
          f"{'yes' if res['probes_realtime'] else 'no (stalls overstated)'} |")
    print(f"| stalls of one CPU (its probe > 5 ms late) | {res['cpu_stalls']}, longest "
          f"{res['cpu_stall_max_ms']:.1f} ms; late chunks in them: "
          f"{res['late_in_cpu_stalls']} | |")
    print(f"| late chunks outside machine stalls | {outside} "
          f"({100 * outside / max(1, res['chunks']):.3f} %) | "
          f"{'' if res['max_late_exact'] else '(a loop listed only its newest 256)'} |")
    alone = res["late_chunks"] - res["late_in_cpu_stalls"]
    print(f"| late chunks outside every stall (of the machine or of one CPU) | {alone} "
          f"({100 * alone / max(1, res['chunks']):.3f} %) | |")
    print(f"| telemetry latency device -> WebSocket client | p50 {lat[50]:.1f} ms, p95 "
          f"{lat[95]:.1f} ms, p99 {lat[99]:.1f} ms | p95 <= 20 ms: {ok(lat[95] <= 20)} |")
    print(f"| frames per subscriber per second | {res['frames_per_subscriber_per_s']:.1f} | "
          f"{res['rate_hz']:g} asked |")
    print(f"| recording CPU per session | mean {rec['mean']:.2f} %, max {rec['max']:.2f} % of "
          f"one core | <= 2 %: {ok(rec['max'] <= 2)} |")
    print(f"| device loop busy per session | {res['loop_busy_pct_of_core_per_session']:.2f} % "
          f"of one core (wall time working) | |")
    print(f"| server process CPU | {res['server_cpu_pct_of_one_core']:.0f} % of one core | |")
    print(f"| device host process CPU (the loops) | "
          f"{res['device_host_cpu_pct_of_one_core']:.0f} % of one core | |")
    steal = ", ".join(f"{k} {v:.1f}" for k, v in res["steal_ms_per_s"].items())
    print(f"| CPU time stolen by the hypervisor (/proc/stat steal) | {steal} ms per s | |")
    print(f"| load average (1 min) before / after | {res['load_before']:.2f} / "
          f"{res['load_after']:.2f} | |")
    print("\n" + json.dumps(res))


if __name__ == "__main__":
    main()
