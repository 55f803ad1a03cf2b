"""Routes: device sessions (start, read, stop, e-stop, resume, settings, markers, calibration,
recordings), their telemetry over WebSocket, and the live devices on this machine."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, WebSocket, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response, StreamingResponse
from sqlalchemy import Integer, bindparam, select
from sqlalchemy.engine import Engine, Row
from starlette.websockets import WebSocketDisconnect, WebSocketState

from server.audit.service import record
from server.core.db import UNAVAILABLE, read_connection, utcnow
from server.core.deps import (
    UNAUTHORIZED,
    CurrentUser,
    EditorUser,
    SessionDep,
    TokenFirstRoute,
    authenticates,
    client_address,
    in_thread,
    oauth2,
    user_for,
    user_id_for,
)
from server.core.schemas import (
    BODY_ERRORS,
    ERRORS,
    INVALID,
    MAX_ID,
    IdPath,
    Problem,
    as_json,
    naming,
    path_id,
)
from server.patients.models import Patient
from server.patients.service import IN_CARE_TEAM, get_visible, visible
from server.recordings.export import export_edf, export_filename, iter_csv
from server.recordings.reader import Recording, RecordingCorrupt, read_recording
from server.sessions import service
from server.sessions.manager import SessionManager, session_for
from server.sessions.models import FINAL_STATUSES, DeviceSession
from server.sessions.runtime import SessionError
from server.sessions.schemas import (
    DeviceInfoOut,
    LiveOut,
    MarkerIn,
    MarkerOut,
    SessionOut,
    SessionStart,
    SettingsPatch,
    Status,
)
from server.users.models import User

router = APIRouter(prefix="/api/v1/sessions", tags=["sessions"], route_class=TokenFirstRoute)
devices_router = APIRouter(prefix="/api/v1/devices", tags=["sessions"],
                           route_class=TokenFirstRoute)

CONFLICT = {409: {"model": Problem, "description": "the session is not in a state that "
                                                   "allows this (ended, or in standby "
                                                   "after an e-stop or fault)"}}
READ = {**ERRORS, **INVALID}
ACT = {**ERRORS, **INVALID, **CONFLICT}
#: Telemetry frames the device loop publishes per second; a connection asks for <= this.
MAX_RATE_HZ = 100.0


def manager_of(request: Request | WebSocket) -> SessionManager:
    return request.app.state.session_manager


def _out(row: DeviceSession | _SessionRow, mgr: SessionManager) -> SessionOut:
    live = mgr.get(row.id)
    live_out = None
    state, end_reason, ended_at = row.status, row.end_reason, row.ended_at
    if live is None and row.status not in FINAL_STATUSES:
        # read a moment before its end was written, or while that waits for the database
        end = mgr.ended(row.id)
        if end is not None:
            state, end_reason, ended_at = end
    if live is not None and row.status not in FINAL_STATUSES:
        snap = live.snapshot()
        latest = live.hub.latest()
        live_out = LiveOut(**{**snap.__dict__, "frame": latest.frame if latest else None})
        state = snap.status
        if state in FINAL_STATUSES:  # ended a moment ago; the row is being written
            end_reason = end_reason or live.end_reason
    return SessionOut(
        id=row.id, patient_id=row.patient_id, profile_version=row.profile_version,
        device_kind=row.device_kind, device=json.loads(row.device), tuner=row.tuner,
        status=state,
        channels=json.loads(row.channels), rate_hz=row.rate_hz, started_at=row.started_at,
        ended_at=ended_at, end_reason=end_reason, live=live_out)


def _live(mgr: SessionManager, row: DeviceSession) -> Any:
    live = mgr.get(row.id)
    if live is None or not live.alive:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"session {row.id} is not running (it is {row.status})")
    return live


def _conflict(exc: SessionError) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))


def _audit(db: SessionDep, row: DeviceSession, user: User, action: str, request: Request,
           old: Any = None, new: Any = None, reason: str = "") -> None:
    record(db, action=action, actor_id=user.id, actor_email=user.email,
           patient_id=row.patient_id, target=f"session:{row.id}", old=old, new=new,
           reason=reason, address=client_address(request))
    db.commit()


@router.post("", response_model=SessionOut, status_code=201, responses={
    **ERRORS, **naming("patient, profile version or device"), 409: {
        "model": Problem, "description": "the server runs as many sessions as it may"}})
def start_session(data: SessionStart, user: EditorUser, db: SessionDep,
                  request: Request) -> SessionOut:
    """Start a session: the device loop runs at its rate in the background from now on."""
    mgr = manager_of(request)
    row = mgr.start(db, user, data, client_address(request))
    return _out(row, mgr)


@router.get("", response_model=list[SessionOut], responses=READ)
def list_sessions(
    user: CurrentUser, db: SessionDep, request: Request,
    patient_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    status_: Annotated[Status | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> list[SessionOut]:
    """Newest first, of the patients the user sees; filter by patient and status."""
    patients = visible(db, user).with_only_columns(Patient.id).order_by(None)
    q = select(DeviceSession).where(DeviceSession.patient_id.in_(patients))
    if patient_id is not None:
        q = q.where(DeviceSession.patient_id == patient_id)
    if status_ is not None:
        if status_ in ("running", "standby"):
            live_ids = [s.id for s in manager_of(request).all()
                        if s.snapshot().status == status_]
            q = q.where(DeviceSession.id.in_(live_ids))
        else:
            q = q.where(DeviceSession.status == status_)
    rows = db.scalars(q.order_by(DeviceSession.id.desc()).limit(limit).offset(offset)).all()
    mgr = manager_of(request)
    return [_out(r, mgr) for r in rows]


#: What ``GET /sessions/{id}`` reads in one SELECT: the user, the session and whether the user
#: may see its patient (the clients of a running session poll this route).
_READ_ONE = (
    select(User.is_active, User.role, IN_CARE_TEAM.label("member"),
           *(c.label(f"s_{c.name}") for c in DeviceSession.__table__.columns))
    .select_from(User)
    .outerjoin(DeviceSession, DeviceSession.id == bindparam("session_id", type_=Integer))
    .outerjoin(Patient, Patient.id == DeviceSession.patient_id)
    .where(User.id == bindparam("user_id", type_=Integer)))


@dataclass(frozen=True, slots=True)
class _SessionRow:
    """A session's columns as ``_out`` reads them (from ``_READ_ONE``'s row)."""

    id: int
    patient_id: int
    profile_version: int
    started_by: int | None
    device_kind: str
    device: str
    tuner: bool
    status: str
    channels: str
    rate_hz: float
    started_at: datetime
    ended_at: datetime | None
    end_reason: str


def _read_one(engine: Engine, user_id: int, session_id: int) -> Row[Any] | None:
    with read_connection(engine) as conn:
        return conn.execute(_READ_ONE, {"user_id": user_id, "session_id": session_id}).first()


@authenticates
async def _session_read(request: Request,
                        token: Annotated[str | None, Depends(oauth2)]) -> tuple[int, int, Any]:
    """The user (401 if the token names no active user) and, in the same query, the session
    in the path, read before FastAPI validates the path (401 before 422) on the read
    threads: one hand-off and one SELECT instead of four ORM queries on the thread pool."""
    user_id = user_id_for(request.app.state.settings, token)
    engine = request.app.state.engine
    session_id = path_id(request.path_params.get("session_id")) or 0
    row = await in_thread("read", lambda: _read_one(engine, user_id, session_id))
    if row is None or not row.is_active:
        raise UNAUTHORIZED
    return user_id, session_id, row


@router.get("/{session_id}", response_model=SessionOut, responses=READ)
async def read_session(session_id: IdPath,
                       found: Annotated[tuple[int, int, Any], Depends(_session_read)],
                       request: Request) -> Response:
    """The session, with its live state and latest telemetry frame while it runs."""
    user_id, read_id, row = found
    if read_id != session_id:  # the dependency could not read the path: read again
        engine = request.app.state.engine
        row = await in_thread("read", lambda: _read_one(engine, user_id, session_id))
        if row is None or not row.is_active:
            raise UNAUTHORIZED
    if row.s_id is None or (row.role != "admin" and not row.member):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {session_id}")
    session = _SessionRow(**{f.removeprefix("s_"): getattr(row, f)
                             for f in row._fields if f.startswith("s_")})
    # One serialisation (pydantic's, in Rust) instead of FastAPI validating the returned
    # model again and encoding it: response_model still documents the route.
    return Response(_out(session, manager_of(request)).model_dump_json(),
                    media_type="application/json")


@router.post("/{session_id}/stop", response_model=SessionOut, responses=ACT)
def stop_session(session_id: IdPath, user: EditorUser, db: SessionDep,
                 request: Request) -> SessionOut:
    """End the session: the device goes to standby and the recording is closed."""
    row = session_for(db, user, session_id)
    mgr = manager_of(request)
    mgr.stop(db, row, user, client_address(request))
    return _out(row, mgr)


@authenticates
async def bearer_token(token: Annotated[str | None, Depends(oauth2)]) -> str | None:
    """The request's bearer token, for a route that looks its user up itself; marked so that
    TokenFirstRoute still refuses a missing or bad token (401) before anything else."""
    return token


ESTOP_WITHOUT_DATABASE = {202: {"model": Problem, "description": (
    "the database is unavailable, and the e-stop was applied all the same: the device is in "
    "standby; its audit entry is written once the database is back")}}


@router.post("/{session_id}/estop", response_model=SessionOut,
             responses={**ACT, **ESTOP_WITHOUT_DATABASE})
def estop_session(session_id: IdPath, db: SessionDep, request: Request,
                  token: Annotated[str | None, Depends(bearer_token)]) -> Any:
    """Emergency stop: the device is in standby within one chunk (10 ms) when this answers.
    Any user who can see the session may press it, viewers included; leaving standby
    needs an explicit resume by a clinician.

    It does not wait for the database: when the database is unavailable, a valid login
    (its signature and expiry; the account and care team cannot be read then) e-stops a
    session running here all the same and gets 202; the audit entry follows once the
    database is back. Making a device safe must not depend on the database."""
    mgr = manager_of(request)
    settings = request.app.state.settings
    try:
        user = user_for(db, settings, token)
        row = session_for(db, user, session_id)
    except UNAVAILABLE:
        user_id = user_id_for(settings, token)  # 401 for a missing or bad token
        live = mgr.get(session_id)
        if live is None or not live.alive:
            raise  # nothing of that id runs here: 503
        before = live.snapshot()
        at = utcnow()
        try:
            live.estop(user_id)
        except SessionError as exc:
            raise _conflict(exc) from None
        service.audit_later(request.app.state.engine, at, service.estop_audit(
            session_id, user_id, client_address(request), before))
        return _estopped_without_database(session_id)
    _live(mgr, row)
    if not service.estop(db, mgr, row, user, client_address(request)):
        return _estopped_without_database(session_id)
    return _out(row, mgr)


def _estopped_without_database(session_id: int) -> JSONResponse:
    return JSONResponse({"detail": f"e-stop applied: session {session_id} is in standby. The "
                                   "database is unavailable: the e-stop's audit entry is "
                                   "written when it is back"}, status_code=202)


@router.post("/{session_id}/resume", response_model=SessionOut, responses=ACT)
def resume_session(session_id: IdPath, user: EditorUser, db: SessionDep,
                   request: Request) -> SessionOut:
    """Leave standby (after an e-stop, a fault or a standby setting) to the last mode."""
    row = session_for(db, user, session_id)
    mgr = manager_of(request)
    live = _live(mgr, row)
    before = live.snapshot()
    try:
        mode = live.resume(user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    _audit(db, row, user, "session.resume", request,
           old={"standby_reason": before.standby_reason, "faults": before.faults},
           new={"mode": mode})
    return _out(row, mgr)


#: SettingsPatch refuses (422) a change that names no setting with a value; its generated
#: schema, every field optional and nullable, admits one, so the route's body schema adds it.
SOME_SETTING: dict[str, Any] = {"anyOf": [
    {"required": [name], "properties": {name: {"not": {"type": "null"}}}}
    for name in SettingsPatch.model_fields if name != "reason"]}


@router.patch("/{session_id}/settings", response_model=SessionOut,
              responses={**ACT, **BODY_ERRORS}, openapi_extra={"requestBody": {"content": {
                  "application/json": {"schema": SOME_SETTING}}}})
def change_settings(session_id: IdPath, data: SettingsPatch, user: EditorUser, db: SessionDep,
                    request: Request) -> SessionOut:
    """Change gains, mode, thresholds, movement type or the tuner of a running session."""
    row = session_for(db, user, session_id)
    mgr = manager_of(request)
    live = _live(mgr, row)
    try:
        diff = live.update(data.changes(), user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    if diff:
        _audit(db, row, user, "session.settings", request,
               old={k: v[0] for k, v in diff.items()}, new={k: v[1] for k, v in diff.items()},
               reason=data.reason)
    return _out(row, mgr)


@router.post("/{session_id}/markers", response_model=MarkerOut, status_code=201,
             responses={**ACT, **BODY_ERRORS})
def add_marker(session_id: IdPath, data: MarkerIn, user: EditorUser, db: SessionDep,
               request: Request) -> MarkerOut:
    """A marker at the current device time, stored with the recording."""
    row = session_for(db, user, session_id)
    live = _live(manager_of(request), row)
    try:
        t = live.marker(data.label, data.note, user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    return MarkerOut(t=t, label=data.label)


@router.post("/{session_id}/calibrate", response_model=SessionOut, status_code=202,
             responses=ACT)
def calibrate_session(session_id: IdPath, user: EditorUser, db: SessionDep,
                      request: Request) -> SessionOut:
    """Start the guided calibration (rest, then maximum bicep and tricep contraction, with
    the device in standby); progress is in ``live.calibration`` and in telemetry frames."""
    row = session_for(db, user, session_id)
    mgr = manager_of(request)
    live = _live(mgr, row)
    if live.snapshot().standby_reason in ("estop", "fault"):
        raise HTTPException(status.HTTP_409_CONFLICT, "the session is in standby after an "
                            "e-stop or fault: resume it first")
    try:
        live.calibrate(user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    _audit(db, row, user, "session.calibrate", request, new={"started": True})
    return _out(row, mgr)


def _recording(db: SessionDep, row: DeviceSession) -> Recording:
    try:
        recording = read_recording(db, row.id, allow_gaps=True)
    except RecordingCorrupt as exc:
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from None
    if recording.n_samples == 0:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"session {row.id} has no recorded second yet")
    return recording


EXPORT = {**as_json({**ERRORS, **INVALID}), 409: {
    "description": "nothing recorded yet", "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/Problem"}}}}}


@router.get("/{session_id}/recording.csv", response_class=StreamingResponse, responses={
    200: {"content": {"text/csv": {}}, "description": "one row per sample; a header block "
                                                      "with each channel's unit and the "
                                                      "events"}, **EXPORT})
def recording_csv(session_id: IdPath, user: CurrentUser, db: SessionDep) -> StreamingResponse:
    """The recording so far (all of it once the session ended), as CSV."""
    recording = _recording(db, session_for(db, user, session_id))
    name = export_filename(recording, "csv")
    return StreamingResponse(iter_csv(recording), media_type="text/csv; charset=utf-8",
                             headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.get("/{session_id}/recording.edf", response_class=Response, responses={
    200: {"content": {"application/octet-stream": {}},
          "description": "EDF+: sEMG, envelopes, pressures, joint angle, gains; settings, "
                         "markers and faults as annotations; the patient code only"},
    **EXPORT})
def recording_edf(session_id: IdPath, user: CurrentUser, db: SessionDep) -> Response:
    """The recording so far (all of it once the session ended), as EDF+."""
    recording = _recording(db, session_for(db, user, session_id))
    name = export_filename(recording, "edf")
    return Response(export_edf(recording), media_type="application/octet-stream",
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})


@devices_router.get("", response_model=list[DeviceInfoOut], responses=READ)
def list_devices(_: EditorUser,
                 timeout: Annotated[float, Query(ge=0.1, le=5.0)] = 1.0) -> list[DeviceInfoOut]:
    """The live devices (LSL streams of type EXO) visible on this machine."""
    from server.devices.lsl import discover
    return [DeviceInfoOut.model_validate(d, from_attributes=True) for d in discover(timeout)]


# --- telemetry ---------------------------------------------------------------------------------

WS_UNAUTHORIZED = 4401
WS_NOT_FOUND = 4404
WS_BAD_REQUEST = 4400
#: RFC 6455's "try again later": the database that says who may subscribe is unavailable.
WS_TRY_AGAIN = 1013


def _ws_token(ws: WebSocket) -> str | None:
    auth = ws.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip() or None
    return ws.query_params.get("token") or None


@router.websocket("/{session_id}/telemetry")
async def telemetry(ws: WebSocket, session_id: int) -> None:
    """JSON telemetry frames (DESIGN.md's fields) at ``rate`` Hz (default 50, at most 100).
    The token goes in ``Authorization: Bearer`` or the ``token`` query parameter. Closes
    with 4401 (not authenticated), 4404 (no such session you may see), 4400 (bad rate), 1013
    (the database is unavailable: try again later), or 1000 when the session ends. A reader
    too slow for its rate skips old frames; a connection open when the database goes away
    keeps its frames."""
    try:
        rate = float(ws.query_params.get("rate", "50"))
    except ValueError:
        rate = float("nan")
    app = ws.app

    def authorise() -> tuple[int, DeviceSession | None]:
        with app.state.sessions() as db:
            try:
                user = user_for(db, app.state.settings, _ws_token(ws))
            except HTTPException:
                return WS_UNAUTHORIZED, None
            try:
                row = session_for(db, user, session_id)
                get_visible(db, user, row.patient_id)
            except HTTPException:
                return WS_NOT_FOUND, None
            return 0, row

    try:
        code, row = await run_in_threadpool(authorise)
    except UNAVAILABLE:
        code, row = WS_TRY_AGAIN, None
    if code:
        await ws.close(code)
        return
    if not (0.0 < rate <= MAX_RATE_HZ):
        await ws.close(WS_BAD_REQUEST, f"rate must be in (0, {MAX_RATE_HZ:g}] Hz")
        return
    live = manager_of(ws).get(session_id)
    await ws.accept()
    if live is None:
        await ws.send_text(json.dumps({"session_id": session_id, "ended": True,
                                       "status": row.status if row else "unknown"}))
        await ws.close(1000)
        return
    sub = live.hub.subscribe()
    period = 1.0 / rate
    next_due = 0.0
    closed = asyncio.Event()

    async def watch_close() -> None:
        # Any end of the receive side (disconnect, a closed stream) ends the connection.
        with contextlib.suppress(Exception):
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
        closed.set()

    watcher = asyncio.create_task(watch_close())
    try:
        while not closed.is_set():
            now = time.monotonic()
            if now < next_due:
                # Paced: asleep until due rather than woken by every frame only to skip it.
                # What came meanwhile is older than the next frame will be: that is sent.
                await asyncio.sleep(min(next_due - now, 0.5))
                if time.monotonic() >= next_due:
                    sub.take()
                continue
            items = await sub.next(timeout=0.5)
            if not items:
                if live.hub.closed:
                    break
                continue
            now = time.monotonic()
            # Send the newest frame; a reader that cannot keep up skips the older ones. On a
            # steady schedule, unless more than a period behind (the start, a slow reader).
            next_due = now + period if now - next_due > period else next_due + period
            try:
                await ws.send_text(items[-1].text)
            except (WebSocketDisconnect, RuntimeError):
                break
        if ws.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await ws.send_text(json.dumps({"session_id": session_id, "ended": True}))
                await ws.close(1000)
    finally:
        sub.close()
        watcher.cancel()
