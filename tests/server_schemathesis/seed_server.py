"""A seeded exotune server on a fresh, migrated SQLite file, for the schemathesis run (the
test module needs it at import time to load the schema).

The database holds an admin (whose token the run sends), a clinician and a viewer, two care
teams, and in the first team a patient with two profile versions (so reads, diffs and exports
reach the deep code, not only 404s); for that patient a stopped device session with a few
seconds recorded, an interrupted one with nothing recorded, a finished experiment with its
figure and a failed one without. Live sessions (one running, one e-stopped) are started per
test item by :func:`start_live_sessions`: schemathesis ends the app's lifespan after every
item, and the lifespan's shut-down stops every live session.
"""

from __future__ import annotations

import hashlib
import json
import struct
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

from fastapi import FastAPI
from sqlalchemy import text
from sqlalchemy.engine import Engine

from server.app import create_app
from server.core.config import Settings
from server.core.security import create_token
from server.devices.base import Device
from server.devices.lsl import LslDevice
from server.devices.sim import SimDevice
from server.experiments.models import Experiment
from server.patients import service as patients
from server.patients.schemas import PatientCreate
from server.profiles import service as profiles
from server.recordings.writer import RecordingWriter
from server.sessions.models import DeviceSession
from server.sessions.schemas import LslDeviceIn, SessionStart, SimDeviceIn
from server.users import service as users
from server.users.models import User
from server.users.schemas import UserCreate
from sim_device.settings import DeviceSettings, TuningProfile

#: Every table the API changes, compared row by row; the audit log is compared by row count
#: (it only grows). Not recording_chunks: a live session adds one every second whatever the
#: requests do. Session events and rows change only on actions (their writes are waited for,
#: see settle() in the test module).
TABLES = ("users", "care_teams", "care_team_members", "patients", "profile_versions",
          "device_sessions", "session_events")
#: Of an experiment, what its POST wrote: the child process running the job updates status,
#: progress, finished_at, error, result and figure in the background.
EXPERIMENT_COLUMNS = "id, patient_id, profile_version, patients, seed, created_by, created_at"
#: At most this many live sessions (each a 1 kHz loop on this 2-core machine) and queued
#: experiments (each run in a child process): the fuzzer meets the caps' 409 soon, and the
#: cost of what it starts stays bounded.
MAX_SESSIONS = 4
MAX_EXPERIMENTS = 2
#: Seconds of device time in the stopped session's recording (two full chunks and a part).
RECORDED_S = 2.5
#: How long an LSL device named in a start request is looked for: nothing publishes here,
#: and the default 5 s per request would dominate the run.
LSL_TIMEOUT_S = 0.3


@dataclass(frozen=True)
class Seeded:
    app: FastAPI
    engine: Engine
    admin_id: int
    user_ids: tuple[int, ...]
    team_ids: tuple[int, ...]
    patient_id: int
    versions: tuple[int, ...]
    token: str
    #: role -> session id: "stopped" (recorded) and "empty" (interrupted, nothing recorded)
    #: from the seed; "running" and "estopped" while start_live_sessions' sessions live
    sessions: dict[str, int] = field(default_factory=dict)
    #: the finished experiment (with a figure) and the failed one (without)
    experiment_ids: tuple[int, ...] = ()
    login: tuple[str, str] = ("admin@clinic.example", "admin password 1")

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


def db_fingerprint(engine: Engine) -> str:
    """A digest of every row of every table the API can change (and the audit log's size)."""
    digest = hashlib.sha256()
    with engine.connect() as conn:
        for query in (*(f"SELECT * FROM {table} ORDER BY 1, 2" for table in TABLES),
                      f"SELECT {EXPERIMENT_COLUMNS} FROM experiments ORDER BY 1"):
            for row in conn.execute(text(query)):
                digest.update(repr(tuple(row)).encode())
            digest.update(b"|")
        digest.update(repr(conn.execute(text("SELECT COUNT(*) FROM audit_log")).scalar()).encode())
    return digest.hexdigest()


def device_factory(spec: SimDeviceIn | LslDeviceIn, profile: TuningProfile) -> Device:
    """The server's devices, two settings aside that only cost time: the simulator
    calibrates as fast as it computes (paced like a person, an accepted calibrate would keep
    its session busy 9 s, and the run waits for a calibration's end before the next request),
    and an LSL device is looked for LSL_TIMEOUT_S."""
    if isinstance(spec, SimDeviceIn):
        return SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed, profile.device,
                         noise_seed=spec.virtual_patient_seed, realtime_calibration=False)
    return LslDevice(spec.serial, timeout=LSL_TIMEOUT_S)


def tiny_png() -> bytes:
    """A valid 8x8 grey PNG, standing in for the Fig. 4 plot a finished job stores."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))
    rows = b"".join(b"\x00" + bytes(range(0, 256, 32)) for _ in range(8))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 8, 8, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def _recorded_sessions(app: FastAPI, patient_id: int, admin_id: int) -> tuple[int, int]:
    """A stopped session whose recording (RECORDED_S of the simulator, written by the
    server's own writer) the CSV and EDF routes export, and an interrupted one with nothing
    recorded (their 409). Built directly: a real session would take RECORDED_S of wall time."""
    spec = SimDeviceIn(kind="sim", scenario="normal")
    device = SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed,
                       realtime_calibration=False)
    started = datetime.now(UTC) - timedelta(seconds=10)
    ids = []
    with app.state.sessions() as db:
        for status, reason in (("stopped", "stopped by admin@clinic.example"),
                               ("interrupted", "the server stopped while the session ran")):
            row = DeviceSession(
                patient_id=patient_id, profile_version=2, started_by=admin_id,
                device_kind="sim", device=spec.model_dump_json(), tuner=True, status=status,
                channels=json.dumps(list(device.channels)), rate_hz=float(device.rate_hz),
                started_at=started, ended_at=started + timedelta(seconds=RECORDED_S),
                end_reason=reason)
            db.add(row)
            db.flush()
            ids.append(row.id)
        db.commit()
    with RecordingWriter(app.state.sessions, ids[0], device.channels, device.rate_hz) as rec:
        rec.event("start", 0.0, {"profile_version": 2, "tuner": True}, admin_id)
        rec.append(device.read(round(RECORDED_S * device.rate_hz)))
        rec.event("marker", 1.0, {"label": "cup lifted", "note": ""}, admin_id)
        rec.event("stop", RECORDED_S, {"reason": "stopped"}, None)
    return ids[0], ids[1]


def _experiments(app: FastAPI, patient_id: int, admin_id: int) -> tuple[int, int]:
    """A finished experiment with its figure (a real, small PNG) and a failed one without
    (the figure's 409); no job of the server ever ran them."""
    now = datetime.now(UTC)
    result = {"seed": 0, "cells": [], "tables_md": "| scenario | vertical | horizontal | push |"}
    with app.state.sessions() as db:
        done = Experiment(patient_id=patient_id, profile_version=1, patients=0, seed=0,
                          status="done", progress=1.0, created_by=admin_id, created_at=now,
                          finished_at=now, error="", result=json.dumps(result),
                          figure=tiny_png())
        failed = Experiment(patient_id=patient_id, profile_version=2, patients=3, seed=7,
                            status="failed", progress=0.4, created_by=admin_id,
                            created_at=now, finished_at=now,
                            error="RuntimeError: the simulation diverged")
        db.add_all((done, failed))
        db.commit()
        return done.id, failed.id


def start_live_sessions(seeded: Seeded, *, recorded: bool = False) -> None:
    """Start the live sessions the run maps session ids onto (it reads their ids from
    ``seeded.sessions``): one running, one e-stopped (so that resume can succeed); with
    ``recorded``, return once the running one has its first second in the database."""
    mgr = seeded.app.state.session_manager
    with seeded.app.state.sessions() as db:
        admin = db.get(User, seeded.admin_id)
        assert admin is not None
        for role, seed_ in (("running", 1), ("estopped", 2)):
            start = SessionStart(patient_id=seeded.patient_id, tuner=True, device=SimDeviceIn(
                kind="sim", scenario="normal", virtual_patient_seed=seed_))
            seeded.sessions[role] = mgr.start(db, admin, start, "seed").id
    live = mgr.get(seeded.sessions["estopped"])
    assert live is not None
    live.estop(seeded.admin_id)  # returns once the loop has applied it
    assert live.snapshot().status == "standby"
    running = mgr.get(seeded.sessions["running"])
    assert running is not None
    deadline = time.monotonic() + 10.0
    while recorded and running.recorder.stats.chunks_written < 1:
        assert time.monotonic() < deadline, "the running session recorded nothing in 10 s"
        time.sleep(0.02)


def seed(db_path: Path) -> Seeded:
    settings = Settings(database_url=f"sqlite:///{db_path}", secret_key="x" * 40,
                        max_sessions=MAX_SESSIONS, max_experiments=MAX_EXPERIMENTS)
    app = create_app(settings, migrate=True)
    app.state.session_manager.device_factory = device_factory
    with app.state.sessions() as db:
        admin = users.create_user(db, UserCreate(email="admin@clinic.example", full_name="Admin",
                                                 role="admin", password="admin password 1"),
                                  actor=None)
        clinician = users.create_user(db, UserCreate(
            email="ot.lee@clinic.example", full_name="Sam Lee", role="clinician",
            password="clinician password 1"), actor=admin)
        viewer = users.create_user(db, UserCreate(
            email="viewer@clinic.example", full_name="Val Viewer", role="viewer",
            password="viewer password 1"), actor=admin)
        team = users.create_team(db, "Upper-limb clinic", actor=admin)
        other = users.create_team(db, "Other clinic", actor=admin)
        db.flush()
        users.add_member(db, team, clinician, actor=admin)
        users.add_member(db, team, viewer, actor=admin)
        patient = patients.create(db, PatientCreate(code="P-0042", team_id=team.id,
                                                    notes="Left arm, post-stroke"), actor=admin)
        patients.create(db, PatientCreate(code="P-OTHER", team_id=other.id), actor=admin)
        profiles.create_version(db, patient, None, "the paper's presets", TuningProfile(),
                                actor=admin)
        profiles.create_version(db, patient, 1, "higher bicep gain",
                                TuningProfile(device=DeviceSettings(gain_bicep=12.0)),
                                actor=clinician)
        db.commit()
        ids = (admin.id, clinician.id, viewer.id), (team.id, other.id), patient.id
    stopped, empty = _recorded_sessions(app, ids[2], ids[0][0])
    experiment_ids = _experiments(app, ids[2], ids[0][0])
    token = create_token(ids[0][0], settings.signing_key, settings.token_minutes)
    return Seeded(app=app, engine=app.state.engine, admin_id=ids[0][0], user_ids=ids[0],
                  team_ids=ids[1], patient_id=ids[2], versions=(1, 2), token=token,
                  sessions={"stopped": stopped, "empty": empty},
                  experiment_ids=experiment_ids)


_server: Seeded | None = None
_tmp: tempfile.TemporaryDirectory[str] | None = None


def server() -> Seeded:
    """The one seeded server of this test run (built on first use, in a temporary folder)."""
    global _server, _tmp
    if _server is None:
        _tmp = tempfile.TemporaryDirectory(prefix="exotune-schemathesis-")
        _server = seed(Path(_tmp.name) / "exotune.db")
    return _server
