"""Routes: login, the current user, users (admin) and care teams (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.security import OAuth2PasswordRequestForm
from sqlalchemy import select

from server.core.deps import (
    AdminUser,
    CurrentUser,
    SessionDep,
    SettingsDep,
    TokenFirstRoute,
    client_address,
)
from server.core.schemas import (
    BODY_ERRORS,
    ERRORS,
    INVALID,
    IdPath,
    Problem,
    naming,
    unknown_reference,
)
from server.core.security import create_token
from server.users import service
from server.users.models import CareTeam, User
from server.users.schemas import (
    MemberAdd,
    TeamCreate,
    TeamOut,
    Token,
    UserCreate,
    UserOut,
    UserUpdate,
)

router = APIRouter(prefix="/api/v1", route_class=TokenFirstRoute)


@router.post("/auth/login", response_model=Token, tags=["auth"],
             responses={**BODY_ERRORS,
                        401: {"model": Problem, "description": "wrong email or password"},
                        429: {"model": Problem, "description": "too many attempts"}})
def login(request: Request, form: Annotated[OAuth2PasswordRequestForm, Depends()],
          db: SessionDep, settings: SettingsDep) -> Token:
    """Exchange email (``username``) and password for a bearer token."""
    user = service.authenticate(db, request.app.state.login_limits, form.username,
                                form.password, client_address(request))
    return Token(access_token=create_token(user.id, settings.signing_key,
                                           settings.token_minutes))


@router.get("/auth/me", response_model=UserOut, tags=["auth"], responses=ERRORS)
def me(user: CurrentUser, db: SessionDep) -> UserOut:
    """The logged-in user."""
    return service.user_out(db, user)


@router.get("/users", response_model=list[UserOut], tags=["users"], responses=ERRORS)
def list_users(_: AdminUser, db: SessionDep) -> list[UserOut]:
    return [service.user_out(db, u) for u in db.scalars(select(User).order_by(User.id))]


@router.post("/users", response_model=UserOut, status_code=201, tags=["users"],
             responses={**ERRORS, **BODY_ERRORS,
                        409: {"model": Problem, "description": "email in use"}})
def create_user(data: UserCreate, actor: AdminUser, db: SessionDep,
                request: Request) -> UserOut:
    user = service.create_user(db, data, actor, client_address(request))
    db.commit()
    return service.user_out(db, user)


@router.get("/users/{user_id}", response_model=UserOut, tags=["users"],
            responses={**ERRORS, **INVALID})
def read_user(user_id: IdPath, _: AdminUser, db: SessionDep) -> UserOut:
    return service.user_out(db, service.get_user(db, user_id))


@router.patch("/users/{user_id}", response_model=UserOut, tags=["users"],
              responses={**ERRORS, **BODY_ERRORS,
                         409: {"model": Problem, "description": "not allowed"}})
def update_user(user_id: IdPath, data: UserUpdate, actor: AdminUser, db: SessionDep,
                request: Request) -> UserOut:
    user = service.get_user(db, user_id)
    was_active = user.is_active
    user = service.update_user(db, user, data, actor, client_address(request))
    db.commit()
    if was_active and not user.is_active:
        for hook in getattr(request.app.state, "on_user_deactivated", ()):
            hook(user.id)
    return service.user_out(db, user)


@router.get("/care-teams", response_model=list[TeamOut], tags=["care teams"], responses=ERRORS)
def list_teams(user: CurrentUser, db: SessionDep) -> list[TeamOut]:
    """All teams for an admin; one's own teams otherwise."""
    teams = db.scalars(select(CareTeam).order_by(CareTeam.id))
    mine = set(service.team_ids(db, user.id))
    return [service.team_out(db, t) for t in teams if user.role == "admin" or t.id in mine]


@router.post("/care-teams", response_model=TeamOut, status_code=201, tags=["care teams"],
             responses={**ERRORS, **BODY_ERRORS,
                        409: {"model": Problem, "description": "name in use"}})
def create_team(data: TeamCreate, actor: AdminUser, db: SessionDep,
                request: Request) -> TeamOut:
    team = service.create_team(db, data.name, actor, client_address(request))
    db.commit()
    return service.team_out(db, team)


@router.post("/care-teams/{team_id}/members", response_model=TeamOut, tags=["care teams"],
             responses={**ERRORS, **naming("user (user_id)")})
def add_member(team_id: IdPath, data: MemberAdd, actor: AdminUser, db: SessionDep,
               request: Request) -> TeamOut:
    team = service.get_team(db, team_id)
    user = db.get(User, data.user_id)
    if user is None:
        raise unknown_reference(("body", "user_id"), f"no user {data.user_id}", data.user_id)
    service.add_member(db, team, user, actor, client_address(request))
    db.commit()
    return service.team_out(db, team)


@router.delete("/care-teams/{team_id}/members/{user_id}", response_model=TeamOut,
               tags=["care teams"], responses={**ERRORS, **INVALID})
def remove_member(team_id: IdPath, user_id: IdPath, actor: AdminUser, db: SessionDep,
                  request: Request) -> TeamOut:
    team = service.get_team(db, team_id)
    service.remove_member(db, team, user_id, actor, client_address(request))
    db.commit()
    return service.team_out(db, team)
