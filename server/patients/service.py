"""Patients, scoped by care team: a patient outside the user's teams does not exist for them."""

from __future__ import annotations

from fastapi import HTTPException, status
from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from server.audit.service import record
from server.core.schemas import unknown_reference
from server.patients.models import Patient
from server.patients.schemas import PatientCreate, PatientUpdate
from server.users.models import CareTeam, CareTeamMember, User
from server.users.service import team_ids

#: Whether the user of the outer query is in the care team of its patient (a correlated
#: EXISTS, for reads that check visibility in the same SELECT as what they read).
IN_CARE_TEAM = select(CareTeamMember.user_id).where(
    CareTeamMember.user_id == User.id, CareTeamMember.team_id == Patient.team_id).exists()


def visible(db: Session, user: User) -> Select[tuple[Patient]]:
    query = select(Patient).order_by(Patient.id)
    if user.role != "admin":
        query = query.where(Patient.team_id.in_(team_ids(db, user.id)))
    return query


def get_visible(db: Session, user: User, patient_id: int) -> Patient:
    patient = db.get(Patient, patient_id)
    if patient is None or (user.role != "admin"
                           and patient.team_id not in team_ids(db, user.id)):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no patient {patient_id}")
    return patient


def _code_free(db: Session, code: str, but: int | None = None) -> None:
    other = db.scalar(select(Patient).where(Patient.code == code))
    if other is not None and other.id != but:
        raise HTTPException(status.HTTP_409_CONFLICT, f"patient code {code!r} is in use")


def create(db: Session, data: PatientCreate, actor: User | None, address: str = "") -> Patient:
    team = db.get(CareTeam, data.team_id)
    if team is None or (actor is not None and actor.role != "admin"
                        and team.id not in team_ids(db, actor.id)):
        raise unknown_reference(("body", "team_id"), f"no care team {data.team_id}",
                                data.team_id)
    _code_free(db, data.code)
    patient = Patient(code=data.code, team_id=team.id, notes=data.notes,
                      created_by=actor.id if actor else None)
    db.add(patient)
    db.flush()
    record(db, action="patient.create", actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", patient_id=patient.id,
           target=f"patient:{patient.id}",
           new={"code": patient.code, "team_id": patient.team_id, "notes": patient.notes},
           address=address)
    return patient


def update(db: Session, patient: Patient, data: PatientUpdate, actor: User,
           address: str) -> Patient:
    old: dict[str, object] = {}
    new: dict[str, object] = {}
    if data.code is not None and data.code != patient.code:
        _code_free(db, data.code, but=patient.id)
        old["code"], new["code"] = patient.code, data.code
        patient.code = data.code
    if data.notes is not None and data.notes != patient.notes:
        old["notes"], new["notes"] = patient.notes, data.notes
        patient.notes = data.notes
    if old:
        record(db, action="patient.update", actor_id=actor.id, actor_email=actor.email,
               patient_id=patient.id, target=f"patient:{patient.id}", old=old, new=new,
               address=address)
    return patient
