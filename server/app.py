"""The FastAPI application: routers, health, error shapes, request limits."""

from __future__ import annotations

import contextlib
import logging
import math
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy import text
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.audit.endpoints import router as audit_router
from server.core.config import Settings
from server.core.db import UNAVAILABLE, database_unavailable, make_engine, make_sessionmaker
from server.core.migrate import is_current, upgrade
from server.core.ratelimit import SlidingWindow
from server.experiments.endpoints import recover as recover_experiments
from server.experiments.endpoints import router as experiments_router
from server.experiments.runner import ExperimentRunner
from server.patients.endpoints import router as patients_router
from server.profiles.endpoints import router as profiles_router
from server.profiles.service import CheckError
from server.sessions.endpoints import devices_router
from server.sessions.endpoints import router as sessions_router
from server.sessions.manager import SessionManager
from server.users.endpoints import router as users_router

log = logging.getLogger(__name__)

MAX_BODY = 2 * 1024 * 1024
METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")

DESCRIPTION = """\
Clinicians, patients, versioned tuning profiles, real-time device sessions with their
recordings, and the audit log of exotune.

Log in with `POST /api/v1/auth/login` (form fields `username` = email, `password`) and send
the token as `Authorization: Bearer <token>`. A clinician sees only the patients of their care
teams; viewers read, clinicians and admins also write; users, care teams and the audit log are
for admins.
"""


@dataclass
class LoginLimits:
    by_account: SlidingWindow
    by_address: SlidingWindow


class BodyLimit:
    """Refuse request bodies above MAX_BODY with 413: at once when Content-Length says so, and
    as soon as a body sent without one (chunked) grows past it, before any route has it."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > MAX_BODY:
                await _too_large(scope, receive, send)
                return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > MAX_BODY:
                    # FastAPI's HTTPException: FastAPI re-raises it where it reads a body (JSON
                    # or form; any other error there becomes a 400) and the handler answers.
                    raise HTTPException(413, f"request body over {MAX_BODY} bytes")
            return message

        await self.app(scope, counted, send)


async def _too_large(scope: Scope, receive: Receive, send: Send) -> None:
    response = JSONResponse({"detail": f"request body over {MAX_BODY} bytes"}, status_code=413)
    await response(scope, receive, send)


#: Credentials in a URL's query: the telemetry websocket takes its token there (a browser cannot
#: set headers on a websocket), and servers log every request's path with its query.
_SECRET_QUERY = re.compile(r"(?i)([?&](?:access_token|token|ticket|password|secret)=)[^&\s\"]*")
#: A JWT anywhere (three base64url parts, the first an encoded '{"').
_JWT = re.compile(r"eyJ[\w-]{4,}\.[\w-]{4,}\.[\w-]*")
#: The loggers that write request lines (uvicorn's access log; websocket handshakes go to its
#: error log).
REQUEST_LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error")


def redact(text: str) -> str:
    """``text`` with credentials in query strings and anything shaped like a JWT replaced."""
    return _JWT.sub("[redacted]", _SECRET_QUERY.sub(r"\1[redacted]", text))


class RedactSecrets(logging.Filter):
    """Removes credentials from the request lines servers log (the record's message and its
    arguments: uvicorn passes the path as an argument)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def redact_request_logs() -> None:
    """Install :class:`RedactSecrets` on the request loggers (once). A filter on the logger
    survives uvicorn's logging set-up, which replaces handlers but keeps filters."""
    for name in REQUEST_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactSecrets) for f in logger.filters):
            logger.addFilter(RedactSecrets())


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON can carry it: a 422 echoes the input, and the input can hold
    what JSON cannot (the literals NaN and Infinity that Python's parser takes; lone
    surrogates from \\ud800-style escapes), which would turn the 422 into a 500."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """The methods some route serves at the path of ``scope`` (for a 405's Allow header).

    Starlette lists only the methods of the first route whose path matches, and FastAPI has one
    route per method, so ``OPTIONS /api/v1/users`` would advertise GET but not POST."""
    allowed = []
    for method in METHODS:
        probe = {**scope, "method": method}
        if any(route.matches(probe)[0] is Match.FULL for route in app.router.routes):
            allowed.append(method)
    return allowed


def create_app(settings: Settings | None = None, *, migrate: bool | None = None) -> FastAPI:
    """The app on ``settings``' database; the embedded default migrates itself."""
    settings = settings if settings is not None else Settings()
    redact_request_logs()
    engine = make_engine(settings.url)
    if migrate if migrate is not None else settings.embedded:
        upgrade(engine)
    sessions = make_sessionmaker(engine)
    manager = SessionManager(sessions, max_sessions=settings.max_sessions,
                             rt_priority=settings.session_rt_priority,
                             loop_process=settings.device_process)

    experiments = ExperimentRunner(settings.url)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        try:
            manager.recover()
            recover_experiments(sessions)
        except Exception:  # an unreachable database: /readyz says so, the API still starts
            log.exception("could not mark interrupted sessions and experiments")
        yield
        manager.shutdown()
        experiments.shutdown()
        with contextlib.suppress(Exception):
            recover_experiments(sessions)

    app = FastAPI(title="exotune", version="0.1.0", description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = sessions
    app.state.session_manager = manager
    app.state.experiments = experiments
    app.state.login_limits = LoginLimits(
        SlidingWindow(settings.login_max_failures_per_account, settings.login_window_s),
        SlidingWindow(settings.login_max_attempts_per_address, 60.0))
    #: Called with a user's id once an admin has deactivated them: what else holds a login of
    #: theirs (the dashboard) ends it. Tokens need nothing: every request re-reads the user.
    app.state.on_user_deactivated = []
    app.add_middleware(BodyLimit)
    # The hot routes' routers first: a request is matched against the routes in order, at
    # ~3 us a route in FastAPI 0.168 (a GET of a version or of a session is matched 45-50 us
    # sooner so).
    for router in (profiles_router, sessions_router, users_router, patients_router,
                   audit_router, devices_router, experiments_router):
        app.include_router(router)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 405:
            exc.headers = {**(exc.headers or {}),
                           "Allow": ", ".join(allowed_methods(app, request.scope))}
        return await http_exception_handler(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": json_safe(jsonable_encoder(exc.errors()))},
                            status_code=422)

    for unavailable in UNAVAILABLE:  # the database went away: 503, not a 500 traceback
        app.add_exception_handler(unavailable, database_unavailable)

    @app.exception_handler(CheckError)
    async def _check_failed(_: Request, exc: CheckError) -> JSONResponse:
        return exc.response()

    @app.get("/healthz", tags=["health"])
    async def healthz() -> dict[str, str]:
        """The process is alive."""  # async: a sync route's thread hand-off costs ~0.7 ms
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], responses={503: {"description": "not ready"}})
    def readyz() -> JSONResponse:
        """The database answers and its schema is at the latest migration."""
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            current = is_current(engine)
        except Exception as exc:  # any database failure means not ready
            return JSONResponse({"status": "unavailable", "detail": type(exc).__name__},
                                status_code=503)
        if not current:
            return JSONResponse({"status": "migrations pending",
                                 "detail": "run `exotune db upgrade`"}, status_code=503)
        return JSONResponse({"status": "ready"})

    return app
