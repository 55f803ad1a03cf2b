"""Dashboard benchmark: a 1 kHz simulated session and 5 dashboards (by default 1 headless
Chromium browser and 4 clients without a browser) on a real `exotune serve` on 127.0.0.1,
for a fixed time; then the same with an
unthrottled producer flooding the session's telemetry hub inside the server (by default
10,000 frames a second, ten times a 1 kHz device publishing every sample; `--flood-hz 0`:
as fast as Python can).

The server runs in its own process, as `exotune serve` builds it (API, dashboard, the
session manager), with one addition for the benchmark: a thread that writes each tab's
redraw count to a file and, while a flag file exists, publishes copies of the session's
newest frame into its hub at the flood's rate. Per browser the benchmark counts what
reaches the page (an init script wraps the Worker that reads viser's websocket): viser's
messages, websocket batches and telemetry updates (each redraw carries one readout text),
and how many of those the page drew (the readout's text changing in the DOM, seen by a
MutationObserver). The clients (bench/dashboard_clients.py, one process) log in, open the
same websocket through the same proxy as a browser and count the readout's updates, but draw
nothing: five software-WebGL Chromiums saturate this 2-core machine, whose cores the server
needs, while a clinic's browsers draw on their own computers. The device loop's late chunks
come from the session's timing (REST). Bounded: every phase runs --seconds.

    .venv/bin/python bench/bench_dashboard.py [--browsers 1] [--clients 4] [--seconds 20]
                                              [--flood-hz N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
from proc_cpu import tree_cpu_seconds
from stall_probes import late_within, machine_stalls, start_probes

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
CHROMIUM = "/usr/bin/chromium"
# The flags tests/ui/uikit.py uses: headless, no sandbox (root in CI), nothing fetched.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]
ADMIN = "bench-admin@exotune.local"
PASSWORD = "bench-password-0123456789"
API = "/api/v1"
#: Counts viser's messages as its websocket worker hands them to the page (viser 1.1.1 reads
#: the websocket in a Web Worker and posts each received batch to the main thread).
COUNT_WS = """(() => {
  const Native = window.Worker;
  window.__exo = {batches: 0, messages: 0, received: 0, updates: 0};
  // A markdown element's text travels as its "_markdown" property.
  const isReadout = (m) => m.type === 'GuiUpdateMessage' && m.updates &&
      typeof m.updates._markdown === 'string' && m.updates._markdown.includes(' · elbow ');
  class Counted extends Native {
    constructor(...args) {
      super(...args);
      this.addEventListener('message', (e) => {
        if (e.data && e.data.type === 'message_batch') {
          window.__exo.batches += 1;
          window.__exo.messages += e.data.messages.length;
          window.__exo.received += e.data.messages.filter(isReadout).length;
        }
      });
    }
  }
  window.Worker = Counted;
})();"""
#: The patient picker's dropdown (the row of the label "Patient").
PICKER = ("xpath=.//label[normalize-space(.)='Patient']"
          "/ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
#: The tab shows the session's readout (polled on a timer: the page is busy drawing).
READOUT_SHOWN = ("() => [...document.querySelectorAll('p')]"
                 ".some(p => p.textContent.includes(' · elbow '))")
#: Counts changes of the live readout's text (one per redraw that reached the DOM).
COUNT_UPDATES = """() => {
  let el = null, last = null;
  const find = () => [...document.querySelectorAll('p')]
      .find(p => p.textContent.includes(' · elbow '));
  new MutationObserver(() => {
    if (!el || !el.isConnected) el = find();
    if (!el) return;
    const text = el.textContent;
    if (text !== last) { last = text; window.__exo.updates += 1; }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


# --- the server process ------------------------------------------------------------------------


def serve(stats_path: Path, flood_flag: Path, deflate: bool) -> int:
    """`exotune serve` with the dashboard, plus the benchmark's stats and flood thread;
    ``deflate=True`` serves websockets with permessage-deflate (``EXOTUNE_WS_DEFLATE``; an
    experiment: off by default)."""
    from server import commands
    from server.cli import build_parser

    os.environ["EXOTUNE_WS_DEFLATE"] = "true" if deflate else "false"

    def extend(app: Any, settings: Any) -> None:
        from clinic_ui import mount

        dashboard = mount(app, settings)
        threading.Thread(target=_bench_hook, args=(app, dashboard, stats_path, flood_flag),
                         daemon=True, name="bench-hook").start()

    args = build_parser().parse_args(["serve", "--host", "127.0.0.1"])
    args.extend_app = extend
    return commands.cmd_serve(args)


def _bench_hook(app: Any, dashboard: Any, stats_path: Path, flood_flag: Path) -> None:
    from clinic_ui.views.session import SessionView

    published = 0
    while True:
        views = [v for w in dashboard.workspaces() for v in w.views
                 if isinstance(v, SessionView)]
        stats = {"renders": [v.telemetry.renders for v in views],
                 "lost": sum(v._attached.sub.lost for v in views if v._attached),
                 "published": published, "cpu_s": sum(os.times()[:2])}
        tmp = stats_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(stats))
        tmp.replace(stats_path)
        lives = app.state.session_manager.all()
        rate = _flood_rate(flood_flag)
        if rate is not None and lives:
            # For 0.2 s: copies of the newest frame (same time, so the plots stay truthful)
            # at ``rate`` frames a second in 1 ms bursts, or as fast as Python can (0).
            hub = lives[0].hub
            began = time.monotonic()
            end = began + 0.2
            sent = 0
            while (now := time.monotonic()) < end:
                due = 200 if rate == 0 else int((now - began) * rate) - sent
                if due <= 0:
                    time.sleep(0.001)
                    continue
                latest = hub.latest()
                frame = dict(latest.frame) if latest is not None else {"t": 0.0}
                for _ in range(due):
                    hub.publish(frame)
                sent += due
            published += sent
        else:
            time.sleep(0.2)


def _flood_rate(flag: Path) -> int | None:
    """The flood's frames per second while the flag file exists (0: as fast as Python can),
    else None."""
    try:
        return int(flag.read_text() or "0")
    except (FileNotFoundError, ValueError):
        return None


# --- the benchmark -----------------------------------------------------------------------------


def _niced_chromium(where: Path, nice: int) -> str:
    """Chromium, or a wrapper starting it at lower priority: in a clinic the browsers run on
    other computers, here they share the server's cores (each drawing WebGL in software)."""
    if nice <= 0:
        return CHROMIUM
    wrapper = where / "chromium-niced"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(tmp: Path, port: int, deflate: bool) -> subprocess.Popen[bytes]:
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")},
           "EXOTUNE_DATA_DIR": str(tmp / "data"), "EXOTUNE_ADMIN_EMAIL": ADMIN,
           "EXOTUNE_ADMIN_PASSWORD": PASSWORD, "EXOTUNE_PORT": str(port)}
    log = open(tmp / "server.log", "wb")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(tmp),
                             "deflate" if deflate else "plain"], env=env,
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise SystemExit((tmp / "server.log").read_text())
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not start within 120 s")


def _start_clients(tmp: Path, port: int, patient: str,
                   args: argparse.Namespace) -> subprocess.Popen[bytes]:
    """The protocol clients (bench/dashboard_clients.py) in a process of their own, once each
    shows the live readout; they end by themselves after the phases (bounded)."""
    out = tmp / "clients.json"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "bench" / "dashboard_clients.py"),
         f"http://127.0.0.1:{port}", ADMIN, PASSWORD, patient, str(args.clients), str(out),
         str(tmp / "clients.stop"), str(3 * args.seconds + 120)], cwd=ROOT)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            counts = json.loads(out.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            counts = []
        errors = [c["error"] for c in counts if c["error"]]
        if errors:
            proc.kill()
            raise SystemExit(f"a dashboard client failed: {errors[0]}")
        if counts and all(c["ready"] for c in counts):
            return proc
        if proc.poll() is not None:
            raise SystemExit("the dashboard clients ended before they were ready")
        time.sleep(0.25)
    proc.kill()
    raise SystemExit("the dashboard clients did not show the live readout within 90 s")


class Bench:
    def __init__(self, tmp: Path, port: int, proc: subprocess.Popen[bytes]) -> None:
        self.tmp, self.proc = tmp, proc
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60,
                                 trust_env=False)
        token = self.http.post(f"{API}/auth/login", data={
            "username": ADMIN, "password": PASSWORD}).json()["access_token"]
        self.http.headers["Authorization"] = f"Bearer {token}"
        self.session_id: int | None = None

    def timing(self) -> dict[str, Any]:
        return self.http.get(f"{API}/sessions/{self.session_id}").json()["live"]["timing"]

    def stats(self) -> dict[str, Any]:
        return json.loads((self.tmp / "stats.json").read_text())

    def clients(self) -> list[dict[str, Any]]:
        """The protocol clients' cumulative counts (none before they start)."""
        try:
            return json.loads((self.tmp / "clients.json").read_text())
        except FileNotFoundError:
            return []

    def measure(self, pages: list[Any], seconds: float) -> dict[str, Any]:
        def pagestats() -> list[dict[str, float]]:
            return [p.evaluate("() => ({...window.__exo})") for p in pages]

        b0, s0, t0, k0 = pagestats(), self.stats(), self.timing(), self.clients()
        probes = start_probes(str(self.tmp), seconds + 0.5)
        c0, w0 = tree_cpu_seconds(self.proc.pid), time.monotonic()
        time.sleep(seconds)  # Playwright stays idle: the browsers and the server do the work
        elapsed = time.monotonic() - w0
        b1, s1, t1, c1 = pagestats(), self.stats(), self.timing(), tree_cpu_seconds(
            self.proc.pid)
        k1 = self.clients()
        stalls, cpu_stalls, probes_realtime = machine_stalls(probes)
        seen = max((m for m, _ in t0["recent_late"]), default=-float("inf"))
        events = [(m, ms) for m, ms in t1["recent_late"] if m > seen]
        errors = [k["error"] for k in k1 if k["error"]]
        if errors:
            raise SystemExit(f"a dashboard client failed: {errors[0]}")

        def rate(key: str) -> list[float]:
            return [round((b[key] - a[key]) / elapsed, 1) for a, b in zip(b0, b1, strict=True)]

        r0 = s0["renders"] + [0] * (len(s1["renders"]) - len(s0["renders"]))
        chunks = t1["chunks"] - t0["chunks"]
        # a chunk more than 200 ms late restarts the loop's schedule (a resync): late too
        late = t1["late"] - t0["late"] + t1["resyncs"] - t0["resyncs"]
        def client_rate(key: str) -> list[float]:
            return [round((b[key] - a[key]) / elapsed, 1) for a, b in zip(k0, k1, strict=True)]

        return {"seconds": round(elapsed, 2), "received_per_s": rate("received"),
                "client_received_per_s": client_rate("received"),
                "client_messages_per_s": client_rate("messages"),
                "client_kib_per_s": [round(v / 1024, 1) for v in client_rate("bytes")],
                "updates_per_s": rate("updates"), "messages_per_s": rate("messages"),
                "batches_per_s": rate("batches"),
                "server_redraws_per_s": [round((b - a) / elapsed, 1)
                                         for a, b in zip(r0, s1["renders"], strict=True)],
                "frames_skipped_by_readers": s1["lost"] - s0["lost"],
                "published_per_s": round((s1["published"] - s0["published"]) / elapsed),
                "chunks": chunks, "late": late, "late_pct": 100.0 * late / max(1, chunks),
                "worst_late_ms": max((ms for _, ms in events), default=0.0),
                "machine_stalls": len(stalls), "cpu_stalls": len(cpu_stalls),
                "cpu_stall_max_ms": max(((b - a) * 1e3 for a, b in cpu_stalls), default=0.0),
                "late_in_cpu_stalls": late_within(events, cpu_stalls),
                "probes_realtime": probes_realtime,
                "max_late_ms_so_far": t1["max_late_ms"], "realtime": t1["realtime"],
                "server_cpu_pct_of_one_core": round(
                    100.0 * (c1["server"] - c0["server"]) / elapsed, 1),
                "device_host_cpu_pct_of_one_core": round(
                    100.0 * (c1["children"] - c0["children"]) / elapsed, 1),
                "load_average": round(os.getloadavg()[0], 1)}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp_name, sync_playwright() as p:
        tmp, port = Path(tmp_name), _free_port()
        proc = _start_server(tmp, port, args.deflate)
        browsers: list[Any] = []
        clients: subprocess.Popen[bytes] | None = None
        try:
            bench = Bench(tmp, port, proc)
            patient = bench.http.get(f"{API}/patients").json()[0]
            r = bench.http.post(f"{API}/sessions", json={
                "patient_id": patient["id"], "tuner": True, "device": {
                    "kind": "sim", "task": "vertical", "scenario": "normal",
                    "virtual_patient_seed": 1}})
            r.raise_for_status()
            bench.session_id = r.json()["id"]
            time.sleep(2.0)  # the loop settles after its start
            # The device loop with no browser, for comparison: this machine's own lateness.
            baseline = bench.measure([], args.seconds)
            chromium = _niced_chromium(tmp, args.browser_nice)
            pages = []
            for i in range(args.browsers):
                browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
                browsers.append(browser)
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.set_default_timeout(120_000)
                page.add_init_script(COUNT_WS)
                try:
                    page.goto(f"http://127.0.0.1:{port}/login")
                    page.fill("#email", ADMIN)
                    page.fill("#password", PASSWORD)
                    page.click("button[type=submit]")
                    page.get_by_text("exotune ·").wait_for()
                    # The demo patient is the only one: pick it in the patient picker.
                    page.locator(PICKER).last.locator("input").first.click(force=True)
                    page.get_by_role("option", name=patient["code"], exact=True).click(
                        force=True)
                    page.wait_for_function(READOUT_SHOWN, polling=250, timeout=120_000)
                except Exception:
                    print(f"browser {i + 1} did not get its dashboard; it shows:\n"
                          + page.inner_text("body")[:600], file=sys.stderr)
                    raise
                page.evaluate(COUNT_UPDATES)
                pages.append(page)
            if args.clients:
                clients = _start_clients(tmp, port, patient["code"], args)
            time.sleep(3.0)  # every tab attached and drawing
            steady = bench.measure(pages, args.seconds)
            (tmp / "flood.tmp").write_text(str(args.flood_hz))
            (tmp / "flood.tmp").replace(tmp / "flood")  # never read half-written
            time.sleep(0.5)
            flooded = bench.measure(pages, args.seconds)
            (tmp / "flood").unlink()
            bench.http.post(f"{API}/sessions/{bench.session_id}/stop")
        finally:
            if clients is not None:
                (tmp / "clients.stop").touch()
                try:
                    clients.wait(10)
                except subprocess.TimeoutExpired:
                    clients.kill()
            for browser in browsers:
                browser.close()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    return {"browsers": args.browsers, "clients": args.clients, "flood_hz": args.flood_hz,
            "viewport": f"{args.width}x{args.height}",
            "browser_nice": args.browser_nice, "websocket_deflate": args.deflate,
            "baseline": baseline, "steady": steady, "flood": flooded}


def _range(values: list[float]) -> str:
    return f"{min(values):.1f}-{max(values):.1f}" if values else "-"


def _stalls(r: dict[str, Any]) -> str:
    """The phase's worst lateness and the probes' stalls (bench/stall_probes.py)."""
    text = (f", worst {r['worst_late_ms']:.1f} ms; CPU stalls {r['cpu_stalls']} (longest "
            f"{r['cpu_stall_max_ms']:.1f} ms, {r['machine_stalls']} of the whole machine), "
            f"late chunks in them {r['late_in_cpu_stalls']}")
    return text if r["probes_realtime"] else text + " (probes not real-time: overstated)"


def report(res: dict[str, Any]) -> str:
    ok = lambda c: "met" if c else "NOT MET"  # noqa: E731
    lines = [f"# bench_dashboard {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, "
             f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
             f"1 simulated session at 1 kHz; {res['browsers']} headless Chromium browsers "
             f"({res['viewport']}, nice {res['browser_nice']}) and {res['clients']} "
             "dashboard clients without a browser (bench/dashboard_clients.py) on the same "
             "machine; "
             f"websocket permessage-deflate {'on' if res['websocket_deflate'] else 'off'}; "
             f"{res['steady']['seconds']:g} s per phase; load average (1 min) at the end of "
             f"each phase: {res['baseline']['load_average']} / {res['steady']['load_average']}"
             f" / {res['flood']['load_average']}\n",
             "| phase | measurement | value (per dashboard: min-max) | target |",
             "|---|---|---|---|"]
    b = res["baseline"]
    lines += [f"| no browser | device-loop chunks later than 5 ms | {b['late']} of "
              f"{b['chunks']} ({b['late_pct']:.3f} %){_stalls(b)} | (this machine) |",
              f"| no browser | server / device host process CPU | "
              f"{b['server_cpu_pct_of_one_core']:.0f} % / "
              f"{b['device_host_cpu_pct_of_one_core']:.0f} % of one core | |"]
    flood = (f"+ flood at {res['flood_hz']:,}/s" if res["flood_hz"] else
             "+ flood, as fast as Python can")
    dashboards = f"{res['browsers']} browsers + {res['clients']} clients"
    for name, r in ((dashboards, res["steady"]), (flood, res["flood"])):
        every = r["received_per_s"] + r["client_received_per_s"]
        lines += [
            f"| {name} | telemetry updates received per s, every dashboard | {_range(every)}"
            f" | >= 25: {ok(bool(every) and min(every) >= 25)} |",
            f"| {name} | of them, in the browsers / in the clients | "
            f"{_range(r['received_per_s'])} / {_range(r['client_received_per_s'])} | |",
            f"| {name} | drawn in the browser's page per s | {_range(r['updates_per_s'])} | |",
            f"| {name} | viser messages / websocket batches per s (browsers) | "
            f"{_range(r['messages_per_s'])} / {_range(r['batches_per_s'])} | |",
            f"| {name} | viser messages per s / KiB per s (clients) | "
            f"{_range(r['client_messages_per_s'])} / {_range(r['client_kib_per_s'])} | |",
            f"| {name} | server redraws per tab per s | {_range(r['server_redraws_per_s'])}"
            " | the reader's 30 a second, whatever the producer |",
            f"| {name} | device-loop chunks later than 5 ms | {r['late']} of {r['chunks']} "
            f"({r['late_pct']:.3f} %){_stalls(r)} | < 0.1 %: {ok(r['late_pct'] < 0.1)} |",
            f"| {name} | server / device host process CPU | "
            f"{r['server_cpu_pct_of_one_core']:.0f} % / "
            f"{r['device_host_cpu_pct_of_one_core']:.0f} % of one core | |"]
    f = res["flood"]
    lines.append(f"| {flood} | frames the flood published per s | {f['published_per_s']:,} "
                 f"(the tabs' readers skipped {f['frames_skipped_by_readers']:,}) | |")
    lines.append(f"\nworst device-loop lateness since the session started: "
                 f"{f['max_late_ms_so_far']:.1f} ms; the loop ran under SCHED_RR: "
                 f"{f['realtime']}")
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "--serve":
        sys.path.insert(0, str(ROOT))
        where = Path(sys.argv[2])
        return serve(where / "stats.json", where / "flood", sys.argv[3] == "deflate")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--browsers", type=int, default=1,
                    help="headless Chromium browsers on the dashboard (each draws WebGL in "
                         "software on this machine's cores)")
    ap.add_argument("--clients", type=int, default=4,
                    help="dashboard clients without a browser (bench/dashboard_clients.py): "
                         "the server's side of a browser, without its drawing")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--flood-hz", type=int, default=10_000,
                    help="frames per second the flood publishes into the session's hub "
                         "(ten times a 1 kHz device publishing every sample); 0: as fast as "
                         "Python can, which takes the interpreter lock from everything else")
    ap.add_argument("--browser-nice", type=int, default=19,
                    help="run the browsers at this niceness (0: as the server)")
    ap.add_argument("--deflate", action="store_true",
                    help="serve websockets with permessage-deflate (EXOTUNE_WS_DEFLATE; "
                         "off by default)")
    args = ap.parse_args()
    if not (0 <= args.browsers <= 10 and 0 <= args.clients <= 20
            and args.browsers + args.clients >= 1 and 2 <= args.seconds <= 300
            and 0 <= args.flood_hz <= 10_000_000):
        raise SystemExit("--browsers 0..10, --clients 0..20 (at least one dashboard), "
                         "--seconds 2..300, --flood-hz 0..10000000")
    if not os.access(CHROMIUM, os.X_OK):
        raise SystemExit(f"no Chromium at {CHROMIUM} (scripts/ci_chromium.sh installs it)")
    res = run(args)
    text = report(res)
    print(text + "\n\n" + json.dumps(res))
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / f"dashboard-{datetime.now(UTC):%Y%m%dT%H%M}.md"
    out.write_text(text + "\n\n```json\n" + json.dumps(res, indent=1) + "\n```\n")
    print(f"\nwritten to {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
