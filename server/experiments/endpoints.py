"""Routes: start the paper protocol as a background job, follow it, read its results."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import Response
from sqlalchemy import select, update

from server.core.db import utcnow
from server.core.deps import CurrentUser, EditorUser, SessionDep, TokenFirstRoute, client_address
from server.core.schemas import (
    ERRORS,
    INVALID,
    MAX_ID,
    IdPath,
    Problem,
    as_json,
    naming,
)
from server.experiments import service
from server.experiments.models import Experiment
from server.experiments.schemas import ExperimentCreate, ExperimentOut
from server.patients.models import Patient
from server.patients.service import get_visible, visible
from server.users.models import User

router = APIRouter(prefix="/api/v1/experiments", tags=["experiments"],
                   route_class=TokenFirstRoute)
API = "/api/v1/experiments"


def _out(row: Experiment) -> ExperimentOut:
    return ExperimentOut(
        id=row.id, patient_id=row.patient_id, profile_version=row.profile_version,
        patients=row.patients, seed=row.seed, status=row.status, progress=row.progress,
        created_at=row.created_at, finished_at=row.finished_at, error=row.error,
        result=json.loads(row.result) if row.result else None,
        figure_url=f"{API}/{row.id}/figure.png" if row.figure is not None else None)


def _visible(db: SessionDep, user: User, experiment_id: int) -> Experiment:
    row = db.get(Experiment, experiment_id)
    if row is not None:
        try:
            get_visible(db, user, row.patient_id)
        except HTTPException:
            row = None
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no experiment {experiment_id}")
    return row


@router.post("", response_model=ExperimentOut, status_code=202,
             responses={**ERRORS, **naming("patient or profile version"), 409: {
                 "model": Problem, "description": "too many experiments waiting"}})
def start_experiment(data: ExperimentCreate, user: EditorUser, db: SessionDep,
                     request: Request) -> ExperimentOut:
    """Queue the protocol; follow ``progress`` with GET until ``status`` is done."""
    row = service.start(db, user, data.patient_id, data.profile_version, data.patients,
                        data.seed, client_address(request), request.app.state.experiments,
                        request.app.state.settings.max_experiments)
    return _out(row)


@router.get("", response_model=list[ExperimentOut], responses={**ERRORS, **INVALID})
def list_experiments(user: CurrentUser, db: SessionDep,
                     patient_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
                     limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                     offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
                     ) -> list[ExperimentOut]:
    """Newest first, for the patients the user sees."""
    patients = visible(db, user).with_only_columns(Patient.id).order_by(None)
    q = select(Experiment).where(Experiment.patient_id.in_(patients))
    if patient_id is not None:
        q = q.where(Experiment.patient_id == patient_id)
    rows = db.scalars(q.order_by(Experiment.id.desc()).limit(limit).offset(offset)).all()
    return [_out(r) for r in rows]


@router.get("/{experiment_id}", response_model=ExperimentOut, responses={**ERRORS, **INVALID})
def read_experiment(experiment_id: IdPath, user: CurrentUser, db: SessionDep) -> ExperimentOut:
    return _out(_visible(db, user, experiment_id))


@router.get("/{experiment_id}/figure.png", response_class=Response, responses={
    200: {"content": {"image/png": {}}, "description": "the Fig. 4-style plot"},
    **as_json({**ERRORS, **INVALID}),
    409: {"description": "not done yet", "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/Problem"}}}}})
def experiment_figure(experiment_id: IdPath, user: CurrentUser, db: SessionDep) -> Response:
    """Both pads with the fuzzy tuner and with manual gains, per task and scenario."""
    row = _visible(db, user, experiment_id)
    if row.figure is None:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"experiment {experiment_id} has no figure (it is {row.status})")
    return Response(row.figure, media_type="image/png")


def recover(sessions: object) -> int:
    """Jobs left queued or running by a process that ended read interrupted."""
    with sessions() as db:  # type: ignore[operator]
        n = db.execute(update(Experiment).where(Experiment.status.in_(("queued", "running")))
                       .values(status="interrupted", finished_at=utcnow(),
                               error="the server stopped before the experiment finished")
                       ).rowcount or 0
        db.commit()
    return n
