"""Profile versions: immutable, checked on every save, one active per patient."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

from fastapi import HTTPException, status
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter
from sqlalchemy import Integer, Text, and_, bindparam, func, insert, select
from sqlalchemy.engine import Connection, Engine, Row
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from core_fuzzy.findings import Finding
from server.audit.models import AuditEntry
from server.audit.service import record, record_now
from server.core.db import UTCDateTime, utcnow
from server.core.schemas import unknown_reference
from server.patients.models import Patient
from server.patients.service import IN_CARE_TEAM
from server.profiles.checker import checker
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


class Actor(Protocol):
    """Who makes a change, as the audit log names them: an ORM ``User``, or the lighter
    ``server.core.deps.Actor`` of the fast routes."""

    @property
    def id(self) -> int: ...

    @property
    def email(self) -> str: ...


@functools.lru_cache(maxsize=4096)
def _finding_out(controller: str, finding: Finding) -> FindingOut:
    # The same findings come back save after save (an unchanged controller); building the
    # response model of each is ~8 us. Findings are frozen (hashable); the FindingOut is
    # shared, and nothing changes one after it is made.
    return FindingOut.of(controller, finding)


def findings(profile: TuningProfile) -> list[FindingOut]:
    out = []
    for name in ("f_Ed", "f_Eo"):
        spec = getattr(profile.controllers, name)
        out += [_finding_out(name, f) for f in checker.check(spec)]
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


_WARNINGS = TypeAdapter(list[FindingOut])


def profile_json(*, version: int, base_version: int | None, author_id: int | None,
                 reason: str, created_at: datetime, active: bool, spec_json: str,
                 warnings: list[FindingOut]) -> bytes:
    """A ProfileOut as JSON, byte for byte what serialising the model gives, around the stored
    spec text as it is.

    The spec was validated and written by ``TuningProfile.model_dump_json`` when it was saved
    (versions are never modified), so parsing it into the model and dumping it again -- which
    is what returning a ProfileOut costs, twice over with FastAPI's response validation -- gives
    back the same text, at ~0.3 ms a request."""
    head = ProfileSummary(version=version, base_version=base_version, author_id=author_id,
                          reason=reason, created_at=created_at,
                          active=active).model_dump_json().encode()
    return b"".join((head[:-1], b',"spec":', spec_json.encode(), b',"warnings":',
                     _WARNINGS.dump_json(warnings), b"}"))


def list_versions(db: Session, patient: Patient) -> list[ProfileSummary]:
    rows = db.scalars(select(ProfileVersion).where(ProfileVersion.patient_id == patient.id)
                      .order_by(ProfileVersion.version))
    return [summary(r, patient) for r in rows]


def get_version(db: Session, patient: Patient, version: int) -> ProfileVersion:
    row = db.scalar(select(ProfileVersion).where(ProfileVersion.patient_id == patient.id,
                                                 ProfileVersion.version == version))
    if row is None:
        raise _no_version(patient.id, version)
    return row


def _no_version(patient_id: int, version: int) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND,
                         f"patient {patient_id} has no profile version {version}")


def _no_patient(patient_id: int) -> HTTPException:
    # The message of patients.service.get_visible: one outside the care teams does not exist.
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no patient {patient_id}")


# --- reading one version: the user, the care-team check and the row in one query -----------

_MEMBER = IN_CARE_TEAM
_READ = (
    select(User.role, User.is_active, Patient.id.label("patient_id"), Patient.active_version,
           _MEMBER.label("member"), ProfileVersion.version, ProfileVersion.base_version,
           ProfileVersion.author_id, ProfileVersion.reason, ProfileVersion.created_at,
           ProfileVersion.spec)
    .select_from(User)
    .outerjoin(Patient, Patient.id == bindparam("patient_id", type_=Integer))
    .outerjoin(ProfileVersion, and_(ProfileVersion.patient_id == Patient.id,
                                    ProfileVersion.version == bindparam("version",
                                                                        type_=Integer)))
    .where(User.id == bindparam("user_id", type_=Integer)))


@dataclass(frozen=True, slots=True)
class VersionRead:
    """What ``GET .../profiles/{version}`` needs, read in one query: the user (None if there
    is no such user), and the patient and version the path names."""

    user_id: int
    patient_id: int
    version: int
    row: Row[Any] | None

    @property
    def user_active(self) -> bool:
        return self.row is not None and bool(self.row.is_active)

    def response_json(self) -> bytes:
        """The version as ProfileOut JSON; 404 if the patient is not there for this user
        (as get_visible) or has no such version."""
        row = self.row
        assert row is not None  # an unknown user got 401 before
        if row.patient_id is None or (row.role != "admin" and not row.member):
            raise _no_patient(self.patient_id)
        if row.version is None:
            raise _no_version(self.patient_id, self.version)
        return profile_json(version=row.version, base_version=row.base_version,
                            author_id=row.author_id, reason=row.reason,
                            created_at=row.created_at,
                            active=row.active_version == row.version, spec_json=row.spec,
                            warnings=[])


def read_version(conn: Connection, user_id: int, patient_id: int, version: int) -> VersionRead:
    row = conn.execute(_READ, {"user_id": user_id, "patient_id": patient_id,
                               "version": version}).first()
    return VersionRead(user_id, patient_id, version, row)


# --- diffs ---------------------------------------------------------------------------------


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


_ABSENT = object()


def _walk(old: Any, new: Any, prefix: str, out: list[tuple[str, Any, Any]]) -> None:
    """Append the (path, old, new) of every leaf under ``prefix`` that differs, as comparing
    ``flatten`` of both would, without flattening subtrees that are equal (a save usually
    changes a few of a profile's ~230 leaves)."""
    if old is not _ABSENT and new is not _ABSENT and old == new:
        return  # equal (==, as leaves compare) all the way down: no leaf differs
    if isinstance(old, dict) and isinstance(new, dict):
        for k in old.keys() | new.keys():
            _walk(old.get(k, _ABSENT), new.get(k, _ABSENT),
                  f"{prefix}.{k}" if prefix else str(k), out)
        return
    if isinstance(old, list) and isinstance(new, list) and old and new:
        for i in range(max(len(old), len(new))):
            _walk(old[i] if i < len(old) else _ABSENT,
                  new[i] if i < len(new) else _ABSENT, f"{prefix}[{i}]", out)
        return
    # Leaves, empty lists, a side that is absent, or two different kinds: the leaf-by-leaf
    # rule itself on this subtree.
    a = flatten(old, prefix) if old is not _ABSENT else {}
    b = flatten(new, prefix) if new is not _ABSENT else {}
    for k in a.keys() | b.keys():
        if a.get(k) != b.get(k):
            out.append((k, a.get(k), b.get(k)))


def changes(old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """Leaf-by-leaf differences between two JSON documents as (path, old, new), by path.

    The same list as comparing ``flatten(old)`` with ``flatten(new)`` key by key, for
    documents where no two leaves flatten to one path -- true of model dumps, whose keys are
    field names (no ``.`` or ``[``)."""
    out: list[tuple[str, Any, Any]] = []
    _walk(old, new, "", out)
    out.sort(key=lambda c: c[0])
    return out


def diff(old: Any, new: Any) -> list[Change]:
    """Leaf-by-leaf differences between two JSON documents."""
    return [Change(path=p, old=a, new=b) for p, a, b in changes(old, new)]


def _dump(profile: TuningProfile) -> Any:
    return profile.model_dump(mode="json", by_alias=True)


# --- saving --------------------------------------------------------------------------------


def _lost_race(base_version: int | None) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT,
                         f"another version based on {base_version} was saved first; "
                         "reload and apply your change again")


def _stale(patient_id: int, base_version: int | None, latest: int | None) -> HTTPException:
    return HTTPException(
        status.HTTP_409_CONFLICT,
        f"base_version {base_version} is stale: the latest version of patient "
        f"{patient_id} is {latest}; reload it and apply your change again")


def require_latest(db: Session, patient: Patient, base_version: int | None) -> int | None:
    """The patient's latest version, when ``base_version`` is it (409 otherwise)."""
    latest = latest_version(db, patient.id)
    if base_version != latest:
        raise _stale(patient.id, base_version, latest)
    return latest


@dataclass(frozen=True, slots=True)
class Saved:
    """A version just saved, and what the save answers."""

    version: int
    base_version: int | None
    author_id: int | None
    reason: str
    created_at: datetime
    active: bool
    spec_json: str
    warnings: list[FindingOut]

    def response_json(self) -> bytes:
        return profile_json(version=self.version, base_version=self.base_version,
                            author_id=self.author_id, reason=self.reason,
                            created_at=self.created_at, active=self.active,
                            spec_json=self.spec_json, warnings=self.warnings)

    def out(self, profile: TuningProfile) -> ProfileOut:
        return ProfileOut(version=self.version, base_version=self.base_version,
                          author_id=self.author_id, reason=self.reason,
                          created_at=self.created_at, active=self.active, spec=profile,
                          warnings=self.warnings)


_INSERT_VERSION = insert(ProfileVersion)

#: The version and its audit entry in one statement (PostgreSQL: an INSERT in a WITH), which
#: run in autocommit is also its own transaction: one round trip instead of four (BEGIN, two
#: INSERTs, COMMIT), and each round trip costs ~0.1 ms of CPU on both sides. The entry is
#: selected from the new version's row, so it exists exactly when the version does.
_NEW_VERSION = insert(ProfileVersion).values(
    patient_id=bindparam("patient_id", type_=Integer),
    version=bindparam("version", type_=Integer),
    base_version=bindparam("base_version", type_=Integer),
    author_id=bindparam("author_id", type_=Integer),
    reason=bindparam("reason", type_=Text), spec=bindparam("spec", type_=Text),
    created_at=bindparam("created_at", type_=UTCDateTime),
).returning(ProfileVersion.id).cte("new_version")
_AUDIT_COLUMNS = ("at", "action", "actor_id", "actor_email", "patient_id", "target", "old",
                  "new", "reason", "address")
_AUDIT_TYPES = {"at": UTCDateTime(), "actor_id": Integer(), "patient_id": Integer()}
_INSERT_VERSION_AND_AUDIT = insert(AuditEntry).from_select(
    list(_AUDIT_COLUMNS),
    select(*(bindparam(f"audit_{c}", type_=_AUDIT_TYPES.get(c, Text())) for c in _AUDIT_COLUMNS))
    .select_from(_NEW_VERSION)).add_cte(_NEW_VERSION)


def _audit_json(value: Any) -> str:
    # How server.audit.service.record writes old and new, so both paths store the same text.
    return json.dumps(value, sort_keys=True, default=str)


def _insert(conn: Connection, db: Session | None, patient: Patient | int,
            active_version: int | None, latest: int | None, base_version: int | None,
            base_spec: str | None, reason: str, profile: TuningProfile, actor: Actor | None,
            address: str, action: str, one_statement: bool = False) -> Saved:
    """Check ``profile`` and add it as the version after ``latest`` (the caller has found
    ``base_version`` to be the latest), with its audit entry, on ``conn`` (``db``'s, when the
    caller has a Session); activate it if the patient has no active version. Everything is
    computed before the first write, so the write lock (SQLite) or the row locks (PostgreSQL)
    are held only for the inserts and the commit. ``one_statement``: ``conn`` is a PostgreSQL
    connection in autocommit and the patient has an active version; both rows go in with one
    statement, committed when this returns."""
    patient_id = patient if isinstance(patient, int) else patient.id
    found = findings(profile)
    errors = [f for f in found if f.severity == "error"]
    if errors:
        raise CheckError(errors)
    if base_version is not None and base_spec is None:
        raise _no_version(patient_id, base_version)
    spec_json = profile.model_dump_json(by_alias=True)
    version = (latest or 0) + 1
    author_id = actor.id if actor else None
    created_at = utcnow()
    found_changes = (changes(json.loads(base_spec), _dump(profile))
                     if base_spec is not None else [])
    audit_new = {"version": version, "changes": [
        {"path": p, "old": a, "new": b} for p, a, b in found_changes[:500]]}
    actor_email = actor.email if actor else "system"
    target = f"patient:{patient_id}/profile:{version}"
    if one_statement:
        assert active_version is not None
        try:
            conn.execute(_INSERT_VERSION_AND_AUDIT, {
                "patient_id": patient_id, "version": version, "base_version": base_version,
                "author_id": author_id, "reason": reason, "spec": spec_json,
                "created_at": created_at, "audit_at": utcnow(), "audit_action": action,
                "audit_actor_id": author_id, "audit_actor_email": actor_email,
                "audit_patient_id": patient_id, "audit_target": target,
                "audit_old": _audit_json({"version": base_version}),
                "audit_new": _audit_json(audit_new), "audit_reason": reason,
                "audit_address": address})
        except IntegrityError:
            raise _lost_race(base_version) from None
        return Saved(version=version, base_version=base_version, author_id=author_id,
                     reason=reason, created_at=created_at,
                     active=active_version == version, spec_json=spec_json,
                     warnings=[f for f in found if f.severity == "warning"])
    try:
        conn.execute(_INSERT_VERSION, {
            "patient_id": patient_id, "version": version, "base_version": base_version,
            "author_id": author_id, "reason": reason, "spec": spec_json,
            "created_at": created_at})
    except IntegrityError:
        (db or conn).rollback()
        raise _lost_race(base_version) from None
    record_now(conn, action=action, actor_id=author_id, actor_email=actor_email,
               patient_id=patient_id, target=target, old={"version": base_version},
               new=audit_new, reason=reason, address=address)
    if active_version is None:
        if db is not None and isinstance(patient, Patient):
            set_active(db, patient, version, "first version of the patient", actor, address)
        else:
            # A patient's first version (rare): the ORM path, in conn's transaction.
            with Session(bind=conn) as joined:
                orm_patient = joined.get(Patient, patient_id)
                assert orm_patient is not None
                set_active(joined, orm_patient, version, "first version of the patient",
                           actor, address)
                joined.flush()
        active_version = version
    return Saved(version=version, base_version=base_version, author_id=author_id,
                 reason=reason, created_at=created_at, active=active_version == version,
                 spec_json=spec_json, warnings=[f for f in found if f.severity == "warning"])


def create_version(db: Session, patient: Patient, base_version: int | None, reason: str,
                   profile: TuningProfile, actor: Actor | None, address: str = "",
                   action: str = "profile.create") -> ProfileOut:
    latest = require_latest(db, patient, base_version)
    db.flush()  # rows this session added (a new patient) exist before the version refers to them
    base_spec = (get_version(db, patient, base_version).spec
                 if base_version is not None else None)
    saved = _insert(db.connection(), db, patient, patient.active_version, latest, base_version,
                    base_spec, reason, profile, actor, address, action)
    return saved.out(profile)


# --- saving with the user and the patient read in one query, before the body ----------------

#: What a save needs, read with the user (outer query) in the authenticating dependency:
#: the user's role, whether they see the patient, its active and latest versions and the
#: latest one's spec -- the base's, whenever the save is not stale (base = latest).
_SAVE_READ = (
    select(User.email, User.role, User.is_active, Patient.id.label("patient_id"),
           Patient.active_version, _MEMBER.label("member"),
           select(func.max(ProfileVersion.version))
           .where(ProfileVersion.patient_id == Patient.id).scalar_subquery().label("latest"),
           select(ProfileVersion.spec)
           .where(ProfileVersion.patient_id == Patient.id)
           .order_by(ProfileVersion.version.desc()).limit(1)
           .scalar_subquery().label("latest_spec"))
    .select_from(User)
    .outerjoin(Patient, Patient.id == bindparam("patient_id", type_=Integer))
    .where(User.id == bindparam("user_id", type_=Integer)))


@dataclass(frozen=True, slots=True)
class SaveRead:
    """What ``POST .../profiles`` needs before its inserts, read in one query: the user
    (``row`` None if there is no such user) and the patient the path names."""

    user_id: int
    patient_id: int
    row: Row[Any] | None

    @property
    def user_active(self) -> bool:
        return self.row is not None and bool(self.row.is_active)


def read_for_save(conn: Connection, user_id: int, patient_id: int) -> SaveRead:
    row = conn.execute(_SAVE_READ, {"user_id": user_id, "patient_id": patient_id}).first()
    return SaveRead(user_id, patient_id, row)


def save_read(engine: Engine, read: SaveRead, actor: Actor, base_version: int | None,
              reason: str, profile: TuningProfile, address: str = "") -> Saved:
    """``create_version`` without the ORM, for a user and patient read already
    (``read_for_save``): the same checks in the same order (404 not visible, 409 stale base,
    422 check errors, 409 lost race), and the inserts, committed.

    On PostgreSQL a save of a patient who has a version is then one statement (both rows)
    in autocommit, its own transaction: with the read, two round trips for the whole
    request instead of six (a SELECT for the user, BEGIN, a SELECT, two INSERTs, COMMIT);
    each costs ~0.1 ms of CPU in the server and in PostgreSQL. Reading before the checks
    does not change what may happen: under READ COMMITTED the transaction's own SELECT did
    not hold its snapshot for the INSERTs either. What keeps two saves of one base apart
    is the unique (patient, version) pair: the second gets 409."""
    row = read.row
    assert row is not None and row.is_active  # an unknown or inactive user got 401 before
    if row.patient_id is None or (row.role != "admin" and not row.member):
        raise _no_patient(read.patient_id)
    if base_version != row.latest:
        raise _stale(read.patient_id, base_version, row.latest)
    with engine.connect() as conn:
        # A patient's first version also activates it, through the ORM: in a transaction.
        one_statement = (conn.dialect.name == "postgresql"
                         and row.active_version is not None)
        if one_statement:
            conn.execution_options(isolation_level="AUTOCOMMIT")
        saved = _insert(conn, None, read.patient_id, row.active_version, row.latest,
                        base_version, row.latest_spec, reason, profile, actor, address,
                        "profile.create", one_statement=one_statement)
        conn.commit()
    return saved


def set_active(db: Session, patient: Patient, version: int, reason: str, actor: Actor | None,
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
