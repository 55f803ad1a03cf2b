"""Starting and reading experiment jobs: what the REST API and the dashboard both call."""

from __future__ import annotations

import json
from typing import Any, Protocol

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.audit.service import record
from server.core.schemas import unknown_reference
from server.experiments.models import Experiment
from server.patients.service import get_visible
from server.profiles.models import ProfileVersion
from server.users.models import EDITOR_ROLES, User

#: Job states in which a job still waits for or holds the runner.
LIVE = ("queued", "running")


class Runner(Protocol):
    """Where a queued job goes (server.experiments.runner.ExperimentRunner)."""

    def submit(self, experiment_id: int) -> Any: ...


def start(db: Session, user: User, patient_id: int, version: int | None, patients: int,
          seed: int, address: str, runner: Runner, max_experiments: int) -> Experiment:
    """Queue the paper protocol for one of a patient's profile versions (None: the active
    one): the row, its ``experiment.start`` audit entry, committed, then handed to
    ``runner``. A patient outside the user's care teams, or a version it lacks, is an
    unknown reference (422); a full queue is 409; a viewer gets 403."""
    if user.role not in EDITOR_ROLES:
        # The API's EditorUser dependency refuses first; this keeps other callers honest.
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            f"this needs the role {' or '.join(EDITOR_ROLES)}")
    try:
        patient = get_visible(db, user, patient_id)
    except HTTPException:
        raise unknown_reference(("body", "patient_id"), f"no patient {patient_id}",
                                patient_id) from None
    version = version or patient.active_version
    if version is None or db.scalar(select(ProfileVersion.id).where(
            ProfileVersion.patient_id == patient.id, ProfileVersion.version == version)) \
            is None:
        raise unknown_reference(("body", "profile_version"),
                                f"patient {patient.id} has no profile version {version}",
                                version)
    waiting = db.scalar(select(func.count()).select_from(Experiment).where(
        Experiment.status.in_(LIVE)))
    if waiting >= max_experiments:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"{waiting} experiments are waiting or running, the most this "
                            "server queues (EXOTUNE_MAX_EXPERIMENTS): try again when one is "
                            "done")
    row = Experiment(patient_id=patient.id, profile_version=version, patients=patients,
                     seed=seed, status="queued", progress=0.0, created_by=user.id, error="")
    db.add(row)
    db.flush()
    record(db, action="experiment.start", actor_id=user.id, actor_email=user.email,
           patient_id=patient.id, target=f"experiment:{row.id}",
           new={"profile_version": version, "patients": patients, "seed": seed},
           address=address)
    db.commit()
    runner.submit(row.id)
    return row


def result_of(row: Experiment) -> dict[str, Any] | None:
    """The results JSON of a finished job (None before)."""
    return json.loads(row.result) if row.result else None
