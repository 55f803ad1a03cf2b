"""Typed FastAPI dependencies: settings, database session, current user, role checks."""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import queue
import threading
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import anyio.to_thread
from anyio import CancelScope, CapacityLimiter
from fastapi import Depends, HTTPException, Request, Response, status
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy import bindparam, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from server.core.config import Settings
from server.core.db import read_connection
from server.core.security import decode_token
from server.users.models import User

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")

oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/login", auto_error=False)


# Dependencies that touch no database are async: FastAPI runs each sync dependency in the
# thread pool, and each hand-off costs 30-100 us of CPU (more than most of their work). Those
# that use a connection stay sync: on the event loop, waiting for a pooled connection that only
# the loop can give back (when a request's session closes) would deadlock under load.


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> AsyncIterator[Session]:
    """A session for the request, closed after it.

    Async, because making a Session touches no connection (it checks one out at its first
    query, in whatever sync code runs that): a sync generator would cost two thread-pool
    hand-offs, to enter and to exit. Closing gives a connection back with a ROLLBACK, which is
    I/O, so a session that holds one is closed in the thread pool -- on its own limiter, as
    FastAPI does for sync context managers, so that a full thread pool cannot keep
    connections from going back to the pool."""
    session = request.app.state.sessions()
    try:
        yield session
    finally:
        if session.in_transaction():
            with CancelScope(shield=True):
                await anyio.to_thread.run_sync(session.close, limiter=CapacityLimiter(1))
        else:
            session.close()


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_db)]

_UNAUTHORIZED = HTTPException(status.HTTP_401_UNAUTHORIZED, "not authenticated: log in and "
                              "send the token as 'Authorization: Bearer <token>'",
                              headers={"WWW-Authenticate": "Bearer"})
#: The 401 of every route: no token, a bad one, or one naming no active user.
UNAUTHORIZED = _UNAUTHORIZED


def user_for(db: Session, settings: Settings, token: str | None) -> User:
    """The active user a bearer token names (401 for none, a bad one, or an inactive user)."""
    if not token:
        raise _UNAUTHORIZED
    user_id = decode_token(token, settings.signing_key)
    if user_id is None:
        raise _UNAUTHORIZED
    user = db.get(User, user_id)
    if user is None or not user.is_active:
        raise _UNAUTHORIZED
    return user


def get_current_user(db: SessionDep, settings: SettingsDep,
                     token: Annotated[str | None, Depends(oauth2)]) -> User:
    return user_for(db, settings, token)


def authenticates(dependency: F) -> F:
    """Mark a dependency that authenticates the request (401 without a valid token) without
    going through get_current_user, so TokenFirstRoute checks the token first for it too."""
    dependency.authenticates = True  # type: ignore[attr-defined]
    return dependency


def _needs_user(dependant: Dependant) -> bool:
    return any(d.call is get_current_user or getattr(d.call, "authenticates", False)
               or _needs_user(d) for d in dependant.dependencies)


class TokenFirstRoute(APIRoute):
    """A route that checks the bearer token before the body is read, when it needs a user.

    FastAPI parses the body before it resolves dependencies, so without this a request with no
    (or a bad) token but a body that is not JSON would get 422/400 instead of 401."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if not _needs_user(self.dependant):
            return handler

        async def token_first(request: Request) -> Response:
            # Signature and expiry only (no database here, see above); the user itself is
            # looked up by get_current_user.
            token = await oauth2(request)
            if not token or decode_token(token, request.app.state.settings.signing_key) is None:
                raise _UNAUTHORIZED
            return await handler(request)

        return token_first


CurrentUser = Annotated[User, Depends(get_current_user)]


#: Who may change a patient's clinical parameters.
EDITOR_ROLES = ("admin", "clinician")


def require_role(role: str, roles: tuple[str, ...]) -> None:
    """403 unless ``role`` is one of ``roles``."""
    if role not in roles:
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            f"this needs the role {' or '.join(roles)}; you are {role}")


def require_roles(*roles: str) -> Callable[[User], Coroutine[Any, Any, User]]:
    """A dependency that admits only users with one of ``roles`` (403 otherwise)."""

    async def check(user: CurrentUser) -> User:
        require_role(user.role, roles)
        return user

    return check


AdminUser = Annotated[User, Depends(require_roles("admin"))]
EditorUser = Annotated[User, Depends(require_roles(*EDITOR_ROLES))]


def client_address(request: Request) -> str:
    return request.client.host if request.client else ""


# --- the hot routes: few threads, the user without the ORM, in one query -------------------


class Workers:
    """A few threads of their own for the hot routes (reading and saving profile versions).

    Few, because their work is mostly Python, which holds the interpreter lock: more threads
    do not make it faster, they make it slower -- each DB call lets the lock go, and getting
    it back behind other busy threads waits up to the 5 ms switch interval, so with FastAPI's
    40 threads a saturated server spends its time handing the lock around (saves with checks
    at 150/s on this busy 2-core machine: p99 330 ms with 40 threads, 40 ms with 2). And their
    own, because a hand-off through anyio's pool costs 30-100 us of CPU (cancel scopes, the
    capacity limiter, its worker bookkeeping); a job on a SimpleQueue and its result through
    ``call_soon_threadsafe`` costs ~11 us. A job whose awaiting request is cancelled still runs
    to its end (its own ``with`` blocks close what it opened); its result is dropped."""

    def __init__(self, name: str, threads: int) -> None:
        self.name = name
        self.threads = threads
        self._jobs: queue.SimpleQueue[tuple[Callable[[], Any], contextvars.Context,
                                            asyncio.Future[Any],
                                            asyncio.AbstractEventLoop]] = queue.SimpleQueue()
        self._started = 0
        self._start_lock = threading.Lock()

    async def run(self, func: Callable[[], T]) -> T:
        if self._started < self.threads:
            self._start()
        loop = asyncio.get_running_loop()
        future: asyncio.Future[T] = loop.create_future()
        self._jobs.put((func, contextvars.copy_context(), future, loop))
        return await future

    def _start(self) -> None:
        with self._start_lock:
            while self._started < self.threads:
                threading.Thread(target=self._work, name=f"exotune-{self.name}-{self._started}",
                                 daemon=True).start()
                self._started += 1

    def _work(self) -> None:
        while True:
            func, context, future, loop = self._jobs.get()
            try:
                result = context.run(func)
            except BaseException as exc:  # delivered to the awaiting request, as raised
                outcome: tuple[Any, BaseException | None] = (None, exc)
            else:
                outcome = (result, None)
            with contextlib.suppress(RuntimeError):  # that loop has closed: nobody waits
                loop.call_soon_threadsafe(_settle, future, *outcome)
            del func, context, future, loop, outcome


def _settle(future: asyncio.Future[Any], result: Any, exc: BaseException | None) -> None:
    if future.cancelled():
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


#: Reads and writes have their own threads: a save waiting for SQLite's write lock never holds
#: up a read.
HOT_WORKERS = {"read": Workers("read", 2), "write": Workers("write", 2)}


async def in_thread(kind: str, func: Callable[[], T]) -> T:
    """``func()`` on the hot routes' ``kind`` ("read"/"write") threads."""
    return await HOT_WORKERS[kind].run(func)


@dataclass(frozen=True, slots=True)
class Actor:
    """The logged-in user as authorisation and the audit log need it (id, email, role), read
    with one Core query: loading the ORM ``User`` costs ~0.2 ms more, for nothing a route that
    only checks the role and names the actor uses."""

    id: int
    email: str
    role: str


_ACTOR = select(User.id, User.email, User.role, User.is_active).where(
    User.id == bindparam("user_id"))


def user_id_for(settings: Settings, token: str | None) -> int:
    """The user id in a valid bearer token (401 for none or a bad one); the user itself is
    not looked up. No I/O: the event loop may call it."""
    user_id = decode_token(token, settings.signing_key) if token else None
    if user_id is None:
        raise _UNAUTHORIZED
    return user_id


def actor_by_id(engine: Engine, user_id: int) -> Actor:
    """``user_for`` without the ORM, for a user id from a valid token: the active user, or
    401."""
    with read_connection(engine) as conn:
        row = conn.execute(_ACTOR, {"user_id": user_id}).first()
    if row is None or not row.is_active:
        raise _UNAUTHORIZED
    return Actor(row.id, row.email, row.role)


def require_actor(*roles: str) -> Callable[[Request, str | None], Coroutine[Any, Any, Actor]]:
    """A dependency giving the Actor when their role is one of ``roles`` (401, then 403): one
    query, in one hand-off to the hot routes' read threads."""

    @authenticates
    async def actor(request: Request, token: Annotated[str | None, Depends(oauth2)]) -> Actor:
        user_id = user_id_for(request.app.state.settings, token)
        engine = request.app.state.engine
        found = await in_thread("read", lambda: actor_by_id(engine, user_id))
        require_role(found.role, roles)
        return found

    return actor


#: The logged-in admin or clinician (401, then 403), as an Actor.
EditorActor = Annotated[Actor, Depends(require_actor(*EDITOR_ROLES))]
