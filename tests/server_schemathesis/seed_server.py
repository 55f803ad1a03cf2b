"""A seeded exotune server on a fresh, migrated SQLite file, for the schemathesis run (the
test module needs it at import time to load the schema).

The database holds an admin (whose token the run sends), a clinician and a viewer, two care
teams, and in the first team a patient with two profile versions (so reads, diffs and exports
reach the deep code, not only 404s).
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI
from sqlalchemy import text
from sqlalchemy.engine import Engine

from server.app import create_app
from server.core.config import Settings
from server.core.security import create_token
from server.patients import service as patients
from server.patients.schemas import PatientCreate
from server.profiles import service as profiles
from server.users import service as users
from server.users.schemas import UserCreate
from sim_device.settings import DeviceSettings, TuningProfile

#: Every table the app writes; the audit log is compared by row count (it only grows).
TABLES = ("users", "care_teams", "care_team_members", "patients", "profile_versions")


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
    login: tuple[str, str] = ("admin@clinic.example", "admin password 1")

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


def db_fingerprint(engine: Engine) -> str:
    """A digest of every row of every table the API can change (and the audit log's size)."""
    digest = hashlib.sha256()
    with engine.connect() as conn:
        for table in TABLES:
            for row in conn.execute(text(f"SELECT * FROM {table} ORDER BY 1, 2")):
                digest.update(repr(tuple(row)).encode())
            digest.update(b"|")
        digest.update(repr(conn.execute(text("SELECT COUNT(*) FROM audit_log")).scalar()).encode())
    return digest.hexdigest()


def seed(db_path: Path) -> Seeded:
    settings = Settings(database_url=f"sqlite:///{db_path}", secret_key="x" * 40)
    app = create_app(settings, migrate=True)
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
    token = create_token(ids[0][0], settings.signing_key, settings.token_minutes)
    return Seeded(app=app, engine=app.state.engine, admin_id=ids[0][0], user_ids=ids[0],
                  team_ids=ids[1], patient_id=ids[2], versions=(1, 2), token=token)


_server: Seeded | None = None
_tmp: tempfile.TemporaryDirectory[str] | None = None


def server() -> Seeded:
    """The one seeded server of this test run (built on first use, in a temporary folder)."""
    global _server, _tmp
    if _server is None:
        _tmp = tempfile.TemporaryDirectory(prefix="exotune-schemathesis-")
        _server = seed(Path(_tmp.name) / "exotune.db")
    return _server
