"""Helpers for the server tests: a seeded world of users, teams and patients, tokens, database
snapshots and the route inventory.

Imported by the tests in this directory as ``srvkit`` (pytest puts tests/server on sys.path);
not named conftest so it cannot shadow tests/conftest.py.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import os
import socket
import warnings
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from sqlalchemy import inspect, select, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from server.core.config import Settings
from server.core.security import create_token, hash_password
from server.patients.models import Patient
from server.profiles.models import ProfileVersion
from server.users.models import CareTeam, CareTeamMember, User
from sim_device.settings import TuningProfile

with warnings.catch_warnings():
    # Starlette warns at import that its TestClient will move to httpx2; not ours to fix.
    warnings.filterwarnings("ignore", message=".*starlette.testclient.*")
    from fastapi.testclient import TestClient  # noqa: F401  (re-exported for the tests)

#: Every seeded account has this password (hashed once per run: Argon2 costs ~0.3 s).
PASSWORD = "correct horse battery staple"
SECRET = "s" * 20 + "-test-signing-key-" + "k" * 10
#: Every table the application owns, children after parents.
TABLES = ("users", "care_teams", "care_team_members", "patients", "profile_versions",
          "audit_log", "device_sessions", "recording_chunks", "session_events", "experiments")
API = "/api/v1"


@functools.cache
def password_hash() -> str:
    return hash_password(PASSWORD)


@functools.cache
def default_spec_json() -> str:
    return TuningProfile().model_dump_json(by_alias=True)


def default_spec() -> dict[str, Any]:
    """The paper's profile as the JSON the API takes (a fresh copy each time)."""
    return copy.deepcopy(json.loads(default_spec_json()))


def make_settings(url: str, **overrides: Any) -> Settings:
    return Settings(database_url=url, secret_key=SECRET, environment="production",
                    **overrides)


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@dataclass
class Account:
    id: int
    email: str
    role: str
    token: str

    @property
    def headers(self) -> dict[str, str]:
        return bearer(self.token)


@dataclass
class World:
    """Two care teams A and B, each with a clinician, a viewer and a patient whose version 1
    (the paper's profile) is active; an admin in no team."""

    admin: Account
    clin_a: Account
    view_a: Account
    clin_b: Account
    view_b: Account
    team_a: int
    team_b: int
    patient_a: int
    patient_b: int
    code_a: str = "PA-001"
    code_b: str = "PB-001"
    accounts: dict[str, Account] = field(default_factory=dict)


def seed(sessions: sessionmaker[Session], settings: Settings) -> World:
    """Insert the world directly (no audit entries, no hashing per user)."""
    now = datetime.now(UTC)
    with sessions() as db:
        users = {}
        for key, role in (("admin", "admin"), ("clin_a", "clinician"), ("view_a", "viewer"),
                          ("clin_b", "clinician"), ("view_b", "viewer")):
            u = User(email=f"{key.replace('_', '.')}@clinic.example", full_name=key, role=role,
                     password_hash=password_hash(), is_active=True, created_at=now)
            db.add(u)
            users[key] = u
        ta, tb = CareTeam(name="Team A", created_at=now), CareTeam(name="Team B", created_at=now)
        db.add_all([ta, tb])
        db.flush()
        db.add_all([CareTeamMember(team_id=ta.id, user_id=users["clin_a"].id),
                    CareTeamMember(team_id=ta.id, user_id=users["view_a"].id),
                    CareTeamMember(team_id=tb.id, user_id=users["clin_b"].id),
                    CareTeamMember(team_id=tb.id, user_id=users["view_b"].id)])
        pa = Patient(code="PA-001", team_id=ta.id, notes="patient of team A", created_at=now)
        pb = Patient(code="PB-001", team_id=tb.id, notes="patient of team B", created_at=now)
        db.add_all([pa, pb])
        db.flush()
        for p in (pa, pb):
            db.add(ProfileVersion(patient_id=p.id, version=1, base_version=None, author_id=None,
                                  reason="seeded", spec=default_spec_json(), created_at=now))
            p.active_version = 1
        db.commit()
        acc = {k: Account(u.id, u.email, u.role, token_for(settings, u.id))
               for k, u in users.items()}
        return World(admin=acc["admin"], clin_a=acc["clin_a"], view_a=acc["view_a"],
                     clin_b=acc["clin_b"], view_b=acc["view_b"], team_a=ta.id, team_b=tb.id,
                     patient_a=pa.id, patient_b=pb.id, accounts=acc)


def token_for(settings: Settings, user_id: int, minutes: int | None = None) -> str:
    return create_token(user_id, settings.signing_key, minutes or settings.token_minutes)


def add_user(sessions: sessionmaker[Session], settings: Settings, email: str, role: str,
             team_id: int | None = None, active: bool = True) -> Account:
    with sessions() as db:
        u = User(email=email, full_name="", role=role, password_hash=password_hash(),
                 is_active=active, created_at=datetime.now(UTC))
        db.add(u)
        db.flush()
        if team_id is not None:
            db.add(CareTeamMember(team_id=team_id, user_id=u.id))
        db.commit()
        return Account(u.id, u.email, u.role, token_for(settings, u.id))


def login(client: Any, email: str, password: str = PASSWORD) -> Any:
    return client.post(f"{API}/auth/login", data={"username": email, "password": password})


# --- the database -------------------------------------------------------------------------


def snapshot(engine: Engine) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table (alembic_version included), in primary-key order; but the
    recording chunks, which a running session adds every second whatever else happens."""
    out = {}
    names = set(inspect(engine).get_table_names())
    with engine.connect() as conn:
        for table in (*TABLES, "alembic_version"):
            if table not in names or table == "recording_chunks":
                continue
            rows = conn.execute(text(f"SELECT * FROM {table}")).all()
            out[table] = sorted((tuple(r) for r in rows), key=repr)
    return out


def counts(engine: Engine) -> dict[str, int]:
    with engine.connect() as conn:
        return {t: conn.execute(text(f"SELECT count(*) FROM {t}")).scalar_one() for t in TABLES}


def audit_rows(engine: Engine, action: str | None = None) -> list[dict[str, Any]]:
    from server.audit.models import AuditEntry

    q = select(AuditEntry).order_by(AuditEntry.id)
    if action is not None:
        q = q.where(AuditEntry.action == action)
    with Session(engine) as db:
        return [{"id": e.id, "at": e.at, "actor_id": e.actor_id, "actor_email": e.actor_email,
                 "action": e.action, "patient_id": e.patient_id, "target": e.target,
                 "old": json.loads(e.old) if e.old else None,
                 "new": json.loads(e.new) if e.new else None, "reason": e.reason,
                 "address": e.address} for e in db.scalars(q)]


# --- routes -------------------------------------------------------------------------------


def app_routes(app: FastAPI) -> set[tuple[str, str]]:
    """(method, path) of every HTTP route the app serves, HEAD left out."""
    try:  # FastAPI >= 0.16x nests included routers; iter_route_contexts flattens them
        from fastapi.routing import iter_route_contexts

        contexts: Any = iter_route_contexts(app.routes)
    except ImportError:
        contexts = app.routes
    out = set()
    for route in contexts:
        methods = getattr(route, "methods", None) or set()
        path = getattr(route, "path_format", None) or route.path  # {version:int} -> {version}
        for m in methods:
            if m != "HEAD":
                out.add((m, path))
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def is_utc_json(stamp: str) -> bool:
    """An ISO timestamp in JSON that states UTC ('Z' or '+00:00')."""
    return stamp.endswith(("Z", "+00:00")) and datetime.fromisoformat(
        stamp.replace("Z", "+00:00")).utcoffset().total_seconds() == 0


def names_field(response: Any, *field: Any) -> bool:
    """A 422 whose detail lists an error at a location containing ``field`` (contiguous)."""
    if response.status_code != 422 or not isinstance(response.json().get("detail"), list):
        return False
    n = len(field)
    for error in response.json()["detail"]:
        loc = tuple(error["loc"])
        if any(loc[i:i + n] == field for i in range(len(loc) - n + 1)):
            return True
    return False


def is_missing_reference(response: Any, field: str) -> bool:
    """An id in the body that names nothing (or nothing one may see): 404, or 422 naming the
    field; both are fine, as long as it is not a 403 or a success."""
    return response.status_code == 404 or names_field(response, "body", field)


# --- processes ------------------------------------------------------------------------------


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` now."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError):
                stat = Path(f"/proc/{entry}/stat").read_text()
                if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry))
    return out


def running(pid: int) -> bool:
    """``pid`` exists and is not a zombie (an orphan nobody reaped has ended all the same)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")
