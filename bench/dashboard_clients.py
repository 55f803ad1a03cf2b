"""Dashboard clients without a browser, for bench_dashboard: each logs in through /login and
opens the dashboard's websocket through exotune's proxy as viser's web client does, picks a
patient and counts the live readout's updates as they arrive; nothing is drawn.

A clinic's browsers draw on the clinicians' own computers; on this 2-core machine five
software-WebGL Chromiums take every core from the server they are meant to measure. These
clients cost the server exactly what a browser's websocket does (same login, proxy, ticket,
viser connection and messages), and cost the machine only their decoding. One process runs
all of them on one event loop and writes their cumulative counts to a JSON file every
0.25 s, until a stop file appears or ``--seconds`` pass (bounded).

    python bench/dashboard_clients.py BASE_URL EMAIL PASSWORD PATIENT_CODE N OUT STOP SECONDS
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import msgspec
import websockets
import zstandard

#: viser's web client offers this subprotocol; the server refuses other versions.
SUBPROTOCOL = "viser-v1.1.1"
#: The readout is the markdown line that carries the elbow angle (as the browsers count it).
READOUT = " · elbow "
#: What viser's web client sends first: the dashboard waits for a client's camera before it
#: builds the workspace.
CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
          "position": [-1.0, -1.5, 1.9], "fov": 0.9, "near": 0.01, "far": 100.0,
          "image_height": 800, "image_width": 1280, "look_at": [0.0, 0.0, 0.6],
          "up_direction": [0.0, 0.0, 1.0]}


@dataclass
class Counts:
    batches: int = 0
    messages: int = 0
    received: int = 0  # readout updates: one per telemetry redraw of this tab
    bytes: int = 0
    ready: bool = False  # the readout has been seen
    error: str = ""


def decode(raw: bytes, dz: zstandard.ZstdDecompressor) -> list[dict[str, Any]]:
    """One websocket batch of viser 1.1.1: [decompressed size][compressed size][zstd msgpack]
    (then binary buffers, which the readout does not use)."""
    size = int.from_bytes(raw[:8], "little")
    n = int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(dz.decompress(raw[16:16 + n], max_output_size=size))
    return list(inner["messages"])


def is_readout(m: dict[str, Any]) -> bool:
    text = (m.get("updates") or {}).get("_markdown")
    return m.get("type") == "GuiUpdateMessage" and isinstance(text, str) and READOUT in text


async def client(base: str, email: str, password: str, patient: str, counts: Counts,
                 until: float) -> None:
    async with httpx.AsyncClient(base_url=base, headers={"Origin": base},
                                 trust_env=False, timeout=30) as http:
        r = await http.post("/login", data={"email": email, "password": password})
        if r.status_code != 303:
            raise RuntimeError(f"login answered {r.status_code}")
        cookie = "; ".join(f"{k}={v}" for k, v in http.cookies.items())
    ws_url = base.replace("http://", "ws://", 1) + "/ui/"
    dz = zstandard.ZstdDecompressor()
    async with websockets.connect(ws_url, subprotocols=[SUBPROTOCOL], max_size=None,
                                  additional_headers={"Cookie": cookie, "Origin": base},
                                  open_timeout=30) as ws:
        await ws.send(msgspec.msgpack.encode(CAMERA))
        pickers: set[str] = set()  # the "Patient" dropdowns (their options come later)
        picked: set[str] = set()
        while (left := until - time.monotonic()) > 0:
            try:
                raw = await asyncio.wait_for(ws.recv(), left)
            except TimeoutError:
                return
            if not isinstance(raw, bytes):
                continue
            messages = decode(raw, dz)
            counts.batches += 1
            counts.messages += len(messages)
            counts.bytes += len(raw)
            for m in messages:
                if is_readout(m):
                    counts.received += 1
                    counts.ready = True
                    continue
                kind, uuid = m.get("type"), m.get("uuid")
                if kind == "GuiDropdownMessage" and (m.get("props") or {}).get(
                        "label") == "Patient":
                    pickers.add(uuid)
                    options = m["props"].get("options") or ()
                elif kind == "GuiUpdateMessage" and uuid in pickers:
                    options = (m.get("updates") or {}).get("options") or ()
                else:
                    continue
                if uuid not in picked and patient in options:
                    # What the browser sends when the clinician picks the patient.
                    await ws.send(msgspec.msgpack.encode({
                        "type": "GuiUpdateMessage", "uuid": uuid,
                        "updates": {"value": patient}}))
                    picked.add(uuid)


async def run(base: str, email: str, password: str, patient: str, n: int, out: Path,
              stop: Path, seconds: float) -> None:
    until = time.monotonic() + seconds
    counts = [Counts() for _ in range(n)]

    async def one(c: Counts) -> None:
        try:
            await client(base, email, password, patient, c, until)
        except Exception as exc:  # reported in the file, the benchmark stops on it
            c.error = f"{type(exc).__name__}: {exc}"

    tasks = [asyncio.create_task(one(c)) for c in counts]
    try:
        while time.monotonic() < until and not stop.exists() and not all(t.done() for t in tasks):
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps([asdict(c) for c in counts]))
            tmp.replace(out)
            await asyncio.sleep(0.25)
    finally:
        for t in tasks:
            t.cancel()
        with contextlib.suppress(Exception):
            await asyncio.gather(*tasks, return_exceptions=True)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps([asdict(c) for c in counts]))
        tmp.replace(out)


def main() -> int:
    if len(sys.argv) != 9:
        print(__doc__, file=sys.stderr)
        return 2
    base, email, password, patient, n, out, stop, seconds = sys.argv[1:]
    asyncio.run(run(base, email, password, patient, int(n), Path(out), Path(stop),
                    float(seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
