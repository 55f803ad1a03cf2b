"""Sessions across processes: a live device over LSL published by another process, and a
server killed with SIGKILL mid-session, restarted, and found to have kept its recording."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, select
from srvkit import API

import server.devices
from server.recordings.models import RecordingChunk

ROOT = Path(__file__).resolve().parents[2]
LSL_CONFIG = Path(server.devices.__file__).with_name("lsl_api.cfg")
S = f"{API}/sessions"
START_TIMEOUT = 60.0


class Proc:
    """A child process whose output a thread collects (so a full pipe never blocks it)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "LSLAPICFG": str(LSL_CONFIG), "PYTHONUNBUFFERED": "1",
                 **(env or {})})
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_for(self, text: str, timeout: float = START_TIMEOUT) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if text in line:
                return line
        raise AssertionError(f"{text!r} not seen; output:\n{''.join(self.output)}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    made: list[Proc] = []
    yield made
    for p in made:
        p.kill()


def test_a_session_on_a_live_lsl_device_in_another_process(client, world, procs) -> None:
    serial = f"sess-{os.getpid()}"
    pub = Proc(["-m", "server.cli", "device", "sim", "--lsl", "--serial", serial,
                "--task", "vertical", "--scenario", "normal", "--seed", "5"])
    procs.append(pub)
    pub.wait_for("publishing")
    h = world.clin_a.headers
    listed = client.get(f"{API}/devices", headers=h, params={"timeout": 1.0}).json()
    assert serial in [d["serial"] for d in listed]
    r = client.post(S, headers=h, json={"patient_id": world.patient_a, "tuner": True,
                                        "device": {"kind": "lsl", "serial": serial}})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["device_kind"] == "lsl" and "theta_deg" in r.json()["channels"]
    got = []
    with client.websocket_connect(f"{S}/{sid}/telemetry?token={world.clin_a.token}") as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5:
            got.append(json.loads(ws.receive_text()))
    theta = [f["theta_deg"] for f in got]
    assert max(theta) - min(theta) > 10.0  # the other process's elbow moves
    assert len({round(f["gain_b"], 6) for f in got}) > 3  # tuned from here, over LSL
    # a manual gain goes out on the command stream and comes back in the device's rows
    client.patch(f"{S}/{sid}/settings", headers=h, json={"tuner": False, "gain_bicep": 3.5,
                                                         "gain_tricep": 4.5})
    deadline = time.monotonic() + 3.0
    while True:
        frame = client.get(f"{S}/{sid}", headers=h).json()["live"]["frame"]
        if (frame["gain_b"], frame["gain_t"]) == (3.5, 4.5):
            break
        assert time.monotonic() < deadline, frame
        time.sleep(0.02)
    # the device process dies: the session faults, the server carries on
    pub.kill()
    deadline = time.monotonic() + 3.0
    while True:
        state = client.get(f"{S}/{sid}", headers=h).json()
        if state["status"] == "standby":
            break
        assert time.monotonic() < deadline, state
        time.sleep(0.02)
    assert set(state["live"]["faults"]) & {"device_lost", "dropout"}
    assert client.post(f"{S}/{sid}/stop", headers=h).status_code == 200
    assert client.get(f"{S}/{sid}/recording.csv", headers=h).status_code == 200


def test_an_lsl_serial_nobody_publishes_is_a_clear_422(client, world) -> None:
    r = client.post(S, headers=world.clin_a.headers, json={
        "patient_id": world.patient_a, "device": {"kind": "lsl", "serial": "nobody-here"}})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "device", "serial"]
    assert "nobody-here" in r.json()["detail"][0]["msg"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(data: Path, port: int) -> Proc:
    p = Proc(["-m", "server.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
             env={"EXOTUNE_DATA_DIR": str(data), "EXOTUNE_ADMIN_EMAIL": "admin@clinic.example",
                  "EXOTUNE_ADMIN_PASSWORD": "correct horse battery staple"})
    p.wait_for("Uvicorn running")
    return p


def test_kill_9_mid_session_loses_at_most_the_last_second(tmp_path, procs) -> None:
    if any(k.startswith("EXOTUNE_") and k != "EXOTUNE_TEST_POSTGRES_URL" for k in os.environ):
        pytest.skip("the embedded default needs a clean environment")
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    server = _serve(tmp_path, port)
    procs.append(server)
    with httpx.Client(base_url=base, timeout=10) as http:
        token = http.post(f"{API}/auth/login", data={
            "username": "admin@clinic.example", "password": "correct horse battery staple"}
                          ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        patient = http.get(f"{API}/patients", headers=h).json()[0]["id"]
        r = http.post(S, headers=h, json={"patient_id": patient, "device": {
            "kind": "sim", "task": "push", "scenario": "normal"}})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        time.sleep(3.3)
        t_kill = http.get(f"{S}/{sid}", headers=h).json()["live"]["t"]
    server.kill()  # SIGKILL: no shutdown, no flush
    engine = create_engine(f"sqlite:///{tmp_path / 'exotune.db'}")
    with engine.connect() as conn:
        chunks = conn.execute(select(RecordingChunk.seq, RecordingChunk.t0,
                                     RecordingChunk.samples).where(
            RecordingChunk.session_id == sid).order_by(RecordingChunk.seq)).all()
    engine.dispose()
    assert [c.seq for c in chunks] == list(range(len(chunks)))
    assert all(c.samples == 1000 for c in chunks)  # only whole seconds: the partial one is lost
    recorded_until = chunks[-1].t0 + chunks[-1].samples / 1000.0
    assert t_kill - recorded_until <= 1.0 + 0.05, (t_kill, recorded_until)
    # restart: the session reads interrupted, its recording intact up to the last second
    server2 = _serve(tmp_path, port)
    procs.append(server2)
    with httpx.Client(base_url=base, timeout=10) as http:
        token = http.post(f"{API}/auth/login", data={
            "username": "admin@clinic.example", "password": "correct horse battery staple"}
                          ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        s = http.get(f"{S}/{sid}", headers=h).json()
        assert s["status"] == "interrupted" and s["live"] is None
        csv = http.get(f"{S}/{sid}/recording.csv", headers=h)
        assert csv.status_code == 200
        body = [ln for ln in csv.text.splitlines() if ln and not ln.startswith("#")]
        assert len(body) - 1 == 1000 * len(chunks)  # the column names, then every sample


