"""Profile versions: immutable, checked on every save, one active per patient."""

from __future__ import annotations

import json
from typing import Any

from fastapi import HTTPException, status
from fastapi.responses import JSONResponse
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from core_fuzzy.checks import check
from server.audit.service import record
from server.core.schemas import unknown_reference
from server.patients.models import Patient
from server.profiles.models import ProfileVersion
from server.profiles.schemas import Change, CheckFailed, FindingOut, ProfileOut, ProfileSummary
from server.users.models import User
from sim_device.settings import TuningProfile


class CheckError(Exception):
    """A save whose controllers have error-level findings (-> 422 with the findings)."""

    def __init__(self, findings: list[FindingOut]) -> None:
        self.findings = findings
        first = findings[0]
        where = f"{first.controller}" + (f" rule {first.rule}" if first.rule else "") + (
            f" {first.variable}.{first.term}" if first.term else "")
        super().__init__(f"the profile has {len(findings)} error(s); first, in {where}: "
                         f"{first.message}")

    def response(self) -> JSONResponse:
        body = CheckFailed(detail=str(self), findings=self.findings)
        return JSONResponse(status_code=422, content=body.model_dump(mode="json"))


def findings(profile: TuningProfile) -> list[FindingOut]:
    out = []
    for name in ("f_Ed", "f_Eo"):
        spec = getattr(profile.controllers, name)
        out += [FindingOut.of(name, f) for f in check(spec)]
    return out


def latest_version(db: Session, patient_id: int) -> int | None:
    return db.scalar(select(func.max(ProfileVersion.version)).where(
        ProfileVersion.patient_id == patient_id))


def summary(row: ProfileVersion, patient: Patient) -> ProfileSummary:
    out = ProfileSummary.model_validate(row)
    out.active = patient.active_version == row.version
    return out


def full(row: ProfileVersion, patient: Patient,
         warnings: list[FindingOut] | None = None) -> ProfileOut:
    return ProfileOut(**summary(row, patient).model_dump(),
                      spec=TuningProfile.model_validate_json(row.spec), warnings=warnings or [])


def list_versions(db: Session, patient: Patient) -> list[ProfileSummary]:
    rows = db.scalars(select(ProfileVersion).where(ProfileVersion.patient_id == patient.id)
                      .order_by(ProfileVersion.version))
    return [summary(r, patient) for r in rows]


def get_version(db: Session, patient: Patient, version: int) -> ProfileVersion:
    row = db.scalar(select(ProfileVersion).where(ProfileVersion.patient_id == patient.id,
                                                 ProfileVersion.version == version))
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"patient {patient.id} has no profile version {version}")
    return row


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list):
        out = {}
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}[{i}]"))
        if not value:
            out[prefix] = []
        return out
    return {prefix: value}


def diff(old: Any, new: Any) -> list[Change]:
    """Leaf-by-leaf differences between two JSON documents."""
    a, b = flatten(old), flatten(new)
    return [Change(path=k, old=a.get(k), new=b.get(k))
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _dump(profile: TuningProfile) -> Any:
    return profile.model_dump(mode="json", by_alias=True)


def require_latest(db: Session, patient: Patient, base_version: int | None) -> int | None:
    """The patient's latest version, when ``base_version`` is it (409 otherwise)."""
    latest = latest_version(db, patient.id)
    if base_version != latest:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"base_version {base_version} is stale: the latest version of patient "
            f"{patient.id} is {latest}; reload it and apply your change again")
    return latest


def create_version(db: Session, patient: Patient, base_version: int | None, reason: str,
                   profile: TuningProfile, actor: User | None, address: str = "",
                   action: str = "profile.create") -> ProfileOut:
    latest = require_latest(db, patient, base_version)
    found = findings(profile)
    errors = [f for f in found if f.severity == "error"]
    if errors:
        raise CheckError(errors)
    base_spec = (json.loads(get_version(db, patient, base_version).spec)
                 if base_version is not None else None)
    row = ProfileVersion(patient_id=patient.id, version=(latest or 0) + 1,
                         base_version=base_version, author_id=actor.id if actor else None,
                         reason=reason, spec=profile.model_dump_json(by_alias=True))
    db.add(row)
    try:
        db.flush()
    except IntegrityError:
        db.rollback()
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"another version based on {base_version} was saved first; "
                            "reload and apply your change again") from None
    changes = diff(base_spec, _dump(profile)) if base_spec is not None else []
    record(db, action=action, actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", patient_id=patient.id,
           target=f"patient:{patient.id}/profile:{row.version}",
           old={"version": base_version},
           new={"version": row.version,
                "changes": [c.model_dump(mode="json") for c in changes][:500]},
           reason=reason, address=address)
    if patient.active_version is None:
        set_active(db, patient, row.version, "first version of the patient", actor, address)
    return full(row, patient, [f for f in found if f.severity == "warning"])


def set_active(db: Session, patient: Patient, version: int, reason: str, actor: User | None,
               address: str = "") -> None:
    if db.scalar(select(ProfileVersion.id).where(ProfileVersion.patient_id == patient.id,
                                                 ProfileVersion.version == version)) is None:
        raise unknown_reference(("body", "version"),
                                f"patient {patient.id} has no profile version {version}", version)
    old = patient.active_version
    patient.active_version = version
    record(db, action="profile.activate", actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", patient_id=patient.id,
           target=f"patient:{patient.id}", old={"active_version": old},
           new={"active_version": version}, reason=reason, address=address)
