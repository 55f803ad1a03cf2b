"""Typed FastAPI dependencies: settings, database session, current user, role checks."""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Iterator
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, Response, status
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy.orm import Session

from server.core.config import Settings
from server.core.security import decode_token
from server.users.models import User

oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/login", auto_error=False)


# Dependencies that touch no database are async: FastAPI runs each sync dependency in the
# thread pool, and those hand-offs cost more than their work. Those that use a connection stay
# sync: on the event loop, waiting for a pooled connection that only the loop can give back
# (when a request's session closes) would deadlock under load.


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_db(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_db)]

_UNAUTHORIZED = HTTPException(status.HTTP_401_UNAUTHORIZED, "not authenticated: log in and "
                              "send the token as 'Authorization: Bearer <token>'",
                              headers={"WWW-Authenticate": "Bearer"})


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


def _needs_user(dependant: Dependant) -> bool:
    return any(d.call is get_current_user or _needs_user(d) for d in dependant.dependencies)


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


def require_roles(*roles: str) -> Callable[[User], Coroutine[Any, Any, User]]:
    """A dependency that admits only users with one of ``roles`` (403 otherwise)."""

    async def check(user: CurrentUser) -> User:
        if user.role not in roles:
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"this needs the role {' or '.join(roles)}; you are {user.role}")
        return user

    return check


AdminUser = Annotated[User, Depends(require_roles("admin"))]
EditorUser = Annotated[User, Depends(require_roles("admin", "clinician"))]


def client_address(request: Request) -> str:
    return request.client.host if request.client else ""
