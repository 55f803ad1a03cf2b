"""First run: an admin (from the environment, or with a printed one-time password) and a demo
patient whose active profile is the paper's, so a new user can start at once."""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from server.core.config import Settings
from server.patients import service as patients
from server.patients.models import Patient
from server.patients.schemas import PatientCreate
from server.profiles import service as profiles
from server.users import service as users
from server.users.models import User
from server.users.schemas import UserCreate
from sim_device.settings import TuningProfile

DEMO_TEAM = "Demo clinic"
DEMO_PATIENT = "DEMO-001"
DEFAULT_ADMIN = "admin@exotune.local"


@dataclass(frozen=True)
class Bootstrap:
    admin_email: str | None  # set when an admin was created now
    generated_password: str | None  # set when it was generated (print it once)
    demo_patient_id: int | None


def bootstrap(sessions: sessionmaker[Session], settings: Settings) -> Bootstrap:
    with sessions() as db:
        created_email = generated = None
        if db.scalar(select(func.count()).select_from(User)) == 0:
            password = (settings.admin_password.get_secret_value()
                        if settings.admin_password else None)
            if password is None:
                password = generated = secrets.token_urlsafe(12)
            created_email = settings.admin_email or DEFAULT_ADMIN
            users.create_user(db, UserCreate(email=created_email, full_name="Administrator",
                                             role="admin", password=password), actor=None)
            db.flush()
        demo_id = None
        if settings.create_demo and db.scalar(select(func.count()).select_from(Patient)) == 0:
            admin = db.scalar(select(User).where(User.role == "admin").order_by(User.id))
            team = users.create_team(db, DEMO_TEAM, actor=None)
            if admin is not None:
                users.add_member(db, team, admin, actor=None)
            patient = patients.create(db, PatientCreate(
                code=DEMO_PATIENT, team_id=team.id,
                notes="Demo patient with the paper's tuning profile."), actor=None)
            profiles.create_version(db, patient, None, "the paper's presets (DESIGN.md "
                                    "defaults)", TuningProfile(), actor=None)
            demo_id = patient.id
        db.commit()
        return Bootstrap(created_email, generated, demo_id)
