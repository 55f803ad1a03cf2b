"""Users and care teams: the rules, over the database session."""

from __future__ import annotations

from typing import Protocol

from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.audit.service import record
from server.core.ratelimit import SlidingWindow
from server.core.security import DUMMY_HASH, hash_password, verify_password
from server.users.models import CareTeam, CareTeamMember, User
from server.users.schemas import TeamOut, UserCreate, UserOut, UserUpdate


def team_ids(db: Session, user_id: int) -> list[int]:
    return list(db.scalars(select(CareTeamMember.team_id).where(
        CareTeamMember.user_id == user_id).order_by(CareTeamMember.team_id)))


def user_out(db: Session, user: User) -> UserOut:
    out = UserOut.model_validate(user)
    out.team_ids = team_ids(db, user.id)
    return out


def by_email(db: Session, email: str) -> User | None:
    return db.scalar(select(User).where(User.email == email.strip().lower()))


class LoginLimits(Protocol):
    """The app's login counters (``app.state.login_limits``)."""

    by_account: SlidingWindow
    by_address: SlidingWindow


def authenticate(db: Session, limits: LoginLimits, email: str, password: str, address: str,
                 channel: str = "") -> User:
    """The active user with this email and password, for every way in (API token, dashboard
    cookie): rate limits per account and address, the audit entry of each attempt, the same
    cost for an unknown email as for a wrong password. Raises 429 or 401 (after committing
    the audit entry); ``channel`` becomes the entry's target (empty for the API)."""
    email = email.strip().lower()
    # What the audit log keeps of a failed attempt: at most a column's worth, without NULs
    # (PostgreSQL text cannot hold them) and as valid Unicode.
    attempted = email[:254].replace("\x00", "\ufffd").encode("utf-8", "replace").decode()
    wait = max(limits.by_address.blocked(address), limits.by_account.blocked(email))
    if wait > 0:
        record(db, action="auth.login_blocked", actor_id=None, actor_email=attempted,
               target=channel, address=address, reason="too many attempts")
        db.commit()
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"too many login attempts; try again in {int(wait) + 1} s",
                            headers={"Retry-After": str(int(wait) + 1)})
    limits.by_address.hit(address)
    user = by_email(db, email) if len(email) <= 254 else None
    ok = verify_password(user.password_hash if user else DUMMY_HASH, password)
    if not ok or user is None or not user.is_active:
        limits.by_account.hit(email)
        record(db, action="auth.login_failed", actor_id=user.id if user else None,
               actor_email=attempted, target=channel, address=address,
               reason="inactive account" if ok and user is not None else "wrong credentials")
        db.commit()
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong email or password",
                            headers={"WWW-Authenticate": "Bearer"})
    limits.by_account.reset(email)
    record(db, action="auth.login", actor_id=user.id, actor_email=user.email, target=channel,
           address=address)
    db.commit()
    return user


def create_user(db: Session, data: UserCreate, actor: User | None, address: str = "") -> User:
    if by_email(db, data.email) is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"a user with email {data.email} exists")
    user = User(email=data.email, full_name=data.full_name, role=data.role,
                password_hash=hash_password(data.password), is_active=True)
    db.add(user)
    try:
        db.flush()
    except IntegrityError:
        db.rollback()
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"a user with email {data.email} exists") from None
    record(db, action="user.create", actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", target=f"user:{user.id}",
           new={"email": user.email, "role": user.role, "full_name": user.full_name},
           address=address)
    return user


def get_user(db: Session, user_id: int) -> User:
    user = db.get(User, user_id)
    if user is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no user {user_id}")
    return user


def update_user(db: Session, user: User, data: UserUpdate, actor: User, address: str) -> User:
    old: dict[str, object] = {}
    new: dict[str, object] = {}
    for field in ("full_name", "role", "is_active"):
        value = getattr(data, field)
        if value is not None and value != getattr(user, field):
            old[field], new[field] = getattr(user, field), value
            setattr(user, field, value)
    if data.password is not None:
        user.password_hash = hash_password(data.password)
        old["password"], new["password"] = "(set)", "(changed)"
    if user.id == actor.id and (new.get("role") not in (None, "admin")
                                or new.get("is_active") is False):
        raise HTTPException(status.HTTP_409_CONFLICT,
                            "you cannot demote or deactivate your own account")
    if old:
        record(db, action="user.update", actor_id=actor.id, actor_email=actor.email,
               target=f"user:{user.id}", old=old, new=new, address=address)
    return user


def team_out(db: Session, team: CareTeam) -> TeamOut:
    members = list(db.scalars(select(CareTeamMember.user_id).where(
        CareTeamMember.team_id == team.id).order_by(CareTeamMember.user_id)))
    return TeamOut(id=team.id, name=team.name, created_at=team.created_at, member_ids=members)


def create_team(db: Session, name: str, actor: User | None, address: str = "") -> CareTeam:
    if db.scalar(select(CareTeam).where(CareTeam.name == name)) is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"a care team named {name!r} exists")
    team = CareTeam(name=name)
    db.add(team)
    db.flush()
    record(db, action="team.create", actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", target=f"team:{team.id}",
           new={"name": name}, address=address)
    return team


def get_team(db: Session, team_id: int) -> CareTeam:
    team = db.get(CareTeam, team_id)
    if team is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no care team {team_id}")
    return team


def add_member(db: Session, team: CareTeam, user: User, actor: User | None,
               address: str = "") -> None:
    if db.get(CareTeamMember, (team.id, user.id)) is not None:
        return
    db.add(CareTeamMember(team_id=team.id, user_id=user.id))
    record(db, action="team.member_add", actor_id=actor.id if actor else None,
           actor_email=actor.email if actor else "system", target=f"team:{team.id}",
           new={"user_id": user.id}, address=address)


def remove_member(db: Session, team: CareTeam, user_id: int, actor: User,
                  address: str) -> None:
    member = db.get(CareTeamMember, (team.id, user_id))
    if member is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"user {user_id} is not in care team {team.id}")
    db.delete(member)
    record(db, action="team.member_remove", actor_id=actor.id, actor_email=actor.email,
           target=f"team:{team.id}", old={"user_id": user_id}, address=address)
