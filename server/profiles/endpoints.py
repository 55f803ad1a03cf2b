"""Routes: a patient's profile versions, diffs, activation, controller export and import."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Request, Response, status
from fastapi.responses import PlainTextResponse
from sqlalchemy.engine import Engine

from core_fuzzy import formats
from core_fuzzy.errors import FormatError
from server.core.db import read_connection
from server.core.deps import (
    EDITOR_ROLES,
    UNAUTHORIZED,
    Actor,
    CurrentUser,
    EditorUser,
    SessionDep,
    TokenFirstRoute,
    authenticates,
    client_address,
    in_thread,
    oauth2,
    require_role,
    user_id_for,
)
from server.core.schemas import (
    BODY_ERRORS,
    ERRORS,
    INVALID,
    IdPath,
    Invalid,
    Problem,
    as_json,
    naming,
    path_id,
)
from server.patients.schemas import PatientOut
from server.patients.service import get_visible
from server.profiles import service
from server.profiles.checker import checker
from server.profiles.schemas import (
    ActivateRequest,
    CheckFailed,
    DiffOut,
    ImportRequest,
    ProfileCreate,
    ProfileOut,
    ProfileSummary,
)
from sim_device.settings import TuningProfile

router = APIRouter(prefix="/api/v1/patients/{patient_id}/profiles", tags=["profiles"],
                   route_class=TokenFirstRoute)

VersionPath = Annotated[int, Path(ge=1, le=2_147_483_647)]
#: ``{version:int}`` in the paths: only digits are a version, so ``/profiles/active`` (PUT) is
#: not also read as a version (GET) and a 405 lists the methods the path really has.
SAVE_ERRORS = {**ERRORS, **BODY_ERRORS,
               409: {"model": Problem, "description": "base_version is not the latest"},
               422: {"model": Invalid | CheckFailed | Problem,
                     "description": "invalid input (`detail` names each field), a file that "
                                    "does not parse, or the rule-base checks found errors"}}
READ_ERRORS = {**ERRORS, **INVALID}
#: The export answers in plain text, its errors in JSON.
EXPORT_ERRORS = as_json({**ERRORS, 422: {
    "model": Invalid | Problem,
    "description": "invalid input (`detail` names each field), or the controller cannot be "
                   "written in that format"}})
FILENAME = re.compile(r"^(f_Ed|f_Eo)\.(fis|fcl|fll)$")
MEDIA = {"fis": "text/plain", "fcl": "text/plain", "fll": "text/plain"}


@router.get("", response_model=list[ProfileSummary], responses=READ_ERRORS)
def list_versions(patient_id: IdPath, user: CurrentUser, db: SessionDep) -> list[ProfileSummary]:
    return service.list_versions(db, get_visible(db, user, patient_id))


# The two hot routes -- reading a version and saving one -- answer with the JSON bytes
# (``profile_json``) and do their database work in as few thread-pool hand-offs as the order of
# the answers allows: FastAPI resolves dependencies (401, 403) before it validates the path and
# body (422), and the database work comes after both. ``response_model`` still documents them.


def _read(engine: Engine, user_id: int, patient_id: int, version: int) -> service.VersionRead:
    with read_connection(engine) as conn:
        return service.read_version(conn, user_id, patient_id, version)


@authenticates
async def _read_for_request(
        request: Request,
        token: Annotated[str | None, Depends(oauth2)]) -> service.VersionRead:
    """The user (401 if the token names no active user) and, in the same query, the patient
    and version in the path, read before FastAPI has validated the path: authentication has
    to come first (401 before a 422), and reading the version here too saves a second
    thread-pool hand-off. A path this cannot read is read again once validated."""
    user_id = user_id_for(request.app.state.settings, token)
    checker.warm()  # so that the checks' child process is up by the first save
    engine = request.app.state.engine
    patient_id = path_id(request.path_params.get("patient_id")) or 0
    version = path_id(request.path_params.get("version")) or 0
    found = await in_thread("read", lambda: _read(engine, user_id, patient_id, version))
    if not found.user_active:
        raise UNAUTHORIZED
    return found


@router.get("/{version:int}", response_model=ProfileOut, responses=READ_ERRORS)
async def read_version(
        patient_id: IdPath, version: VersionPath,
        found: Annotated[service.VersionRead, Depends(_read_for_request)],
        request: Request) -> Response:
    if (found.patient_id, found.version) != (patient_id, version):
        engine, user_id = request.app.state.engine, found.user_id
        found = await in_thread("read", lambda: _read(engine, user_id, patient_id, version))
    return Response(found.response_json(), media_type="application/json")


def _read_save(engine: Engine, user_id: int, patient_id: int) -> service.SaveRead:
    with read_connection(engine) as conn:
        return service.read_for_save(conn, user_id, patient_id)


@authenticates
async def _read_for_save(
        request: Request,
        token: Annotated[str | None, Depends(oauth2)]) -> service.SaveRead:
    """The user (401 if the token names no active user, 403 if they may not edit) and, in
    the same query, what the save needs of the patient in the path (``_read_for_request``
    for saves): the save itself is then its inserts alone."""
    user_id = user_id_for(request.app.state.settings, token)
    checker.warm()
    engine = request.app.state.engine
    patient_id = path_id(request.path_params.get("patient_id")) or 0
    found = await in_thread("read", lambda: _read_save(engine, user_id, patient_id))
    if not found.user_active:
        raise UNAUTHORIZED
    assert found.row is not None
    require_role(found.row.role, EDITOR_ROLES)
    return found


@router.post("", response_model=ProfileOut, status_code=201, responses=SAVE_ERRORS)
async def create_version(
        patient_id: IdPath, data: ProfileCreate,
        found: Annotated[service.SaveRead, Depends(_read_for_save)],
        request: Request) -> Response:
    """Save a new version. Checks run first; warnings come back with the saved version."""
    engine, address = request.app.state.engine, client_address(request)
    if found.patient_id != patient_id:  # the dependency could not read the path: read again
        user_id = found.user_id
        found = await in_thread("read", lambda: _read_save(engine, user_id, patient_id))
    row = found.row
    assert row is not None
    actor = Actor(found.user_id, row.email, row.role)

    def save() -> bytes:
        return service.save_read(engine, found, actor, data.base_version, data.reason,
                                 data.spec, address).response_json()

    return Response(await in_thread("write", save), status_code=201,
                    media_type="application/json")


@router.get("/{version:int}/diff/{other}", response_model=DiffOut, responses=READ_ERRORS)
def diff_versions(patient_id: IdPath, version: VersionPath, other: VersionPath,
                  user: CurrentUser, db: SessionDep) -> DiffOut:
    """What changed from ``version`` to ``other``, leaf by leaf."""
    patient = get_visible(db, user, patient_id)
    a = TuningProfile.model_validate_json(service.get_version(db, patient, version).spec)
    b = TuningProfile.model_validate_json(service.get_version(db, patient, other).spec)
    return DiffOut(from_version=version, to_version=other,
                   changes=service.diff(a.model_dump(mode="json", by_alias=True),
                                        b.model_dump(mode="json", by_alias=True)))


@router.put("/active", response_model=PatientOut,
            responses={**ERRORS, **naming("version of the patient (version)")})
def set_active(patient_id: IdPath, data: ActivateRequest, user: EditorUser, db: SessionDep,
               request: Request) -> PatientOut:
    """Make a version the patient's active one (one it does not have: 422 on ``version``)."""
    patient = get_visible(db, user, patient_id)
    service.set_active(db, patient, data.version, data.reason, user, client_address(request))
    db.commit()
    return PatientOut.model_validate(patient)


@router.get("/{version:int}/controllers/{filename}", response_class=PlainTextResponse,
            responses={**EXPORT_ERRORS, 200: {
                "content": {"text/plain": {}}, "description": "the controller file",
                "headers": {"Content-Disposition": {
                    "description": 'attachment; filename="<code>_v<version>_<filename>"',
                    "schema": {"type": "string"}}}}})
def export_controller(
        patient_id: IdPath, version: VersionPath, user: CurrentUser, db: SessionDep,
        filename: Annotated[str, Path(pattern=FILENAME.pattern,
                                      description="f_Ed or f_Eo, then .fis, .fcl or .fll")],
) -> PlainTextResponse:
    """One controller of a version as a MATLAB .fis, IEC 61131-7 FCL or fuzzylite FLL file."""
    match = FILENAME.match(filename)
    if match is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no controller file {filename!r}")
    name, fmt = match.groups()
    patient = get_visible(db, user, patient_id)
    profile = TuningProfile.model_validate_json(service.get_version(db, patient, version).spec)
    try:
        text = formats.dumps(getattr(profile.controllers, name), fmt)
    except FormatError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    return PlainTextResponse(text, media_type=MEDIA[fmt], headers={
        "Content-Disposition": f'attachment; filename="{patient.code}_v{version}_{filename}"'})


@router.post("/import", response_model=ProfileOut, status_code=201, responses=SAVE_ERRORS)
def import_controller(patient_id: IdPath, data: ImportRequest, user: EditorUser,
                      db: SessionDep, request: Request) -> ProfileOut:
    """A new version whose ``controller`` is read from the file in ``content``."""
    patient = get_visible(db, user, patient_id)
    service.require_latest(db, patient, data.base_version)  # 409 before anything else
    base = (TuningProfile.model_validate_json(
        service.get_version(db, patient, data.base_version).spec)
        if data.base_version is not None else TuningProfile())
    try:
        spec = formats.loads(data.content, data.format, source=f"{data.controller}.{data.format}")
    except FormatError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    if len(spec.inputs) != 2:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            f"{data.controller} needs two inputs; the file has "
                            f"{len(spec.inputs)}")
    controllers = base.controllers.model_copy(update={data.controller: spec})
    profile = TuningProfile.model_validate(
        {**base.model_dump(by_alias=True), "controllers": controllers.model_dump(by_alias=True)})
    out = service.create_version(db, patient, data.base_version, data.reason, profile, user,
                                 client_address(request), action="profile.import")
    db.commit()
    return out
