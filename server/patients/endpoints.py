"""Routes: patients of the user's care teams."""

from __future__ import annotations

from fastapi import APIRouter, Request

from server.core.deps import CurrentUser, EditorUser, SessionDep, TokenFirstRoute, client_address
from server.core.schemas import BODY_ERRORS, ERRORS, INVALID, IdPath, Problem, naming
from server.patients import service
from server.patients.schemas import PatientCreate, PatientOut, PatientUpdate

router = APIRouter(prefix="/api/v1/patients", tags=["patients"], route_class=TokenFirstRoute)


@router.get("", response_model=list[PatientOut], responses=ERRORS)
def list_patients(user: CurrentUser, db: SessionDep) -> list[PatientOut]:
    """Patients of your care teams (all patients for an admin)."""
    return [PatientOut.model_validate(p) for p in db.scalars(service.visible(db, user))]


@router.post("", response_model=PatientOut, status_code=201,
             responses={**ERRORS, **naming("care team (team_id)"),
                        409: {"model": Problem, "description": "code in use"}})
def create_patient(data: PatientCreate, user: EditorUser, db: SessionDep,
                   request: Request) -> PatientOut:
    patient = service.create(db, data, user, client_address(request))
    db.commit()
    return PatientOut.model_validate(patient)


@router.get("/{patient_id}", response_model=PatientOut, responses={**ERRORS, **INVALID})
def read_patient(patient_id: IdPath, user: CurrentUser, db: SessionDep) -> PatientOut:
    return PatientOut.model_validate(service.get_visible(db, user, patient_id))


@router.patch("/{patient_id}", response_model=PatientOut,
              responses={**ERRORS, **BODY_ERRORS,
                         409: {"model": Problem, "description": "code in use"}})
def update_patient(patient_id: IdPath, data: PatientUpdate, user: EditorUser, db: SessionDep,
                   request: Request) -> PatientOut:
    patient = service.update(db, service.get_visible(db, user, patient_id), data, user,
                             client_address(request))
    db.commit()
    return PatientOut.model_validate(patient)
