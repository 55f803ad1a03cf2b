"""One verified browser tab: its viser handle, who uses it, their database access, and the
signals its views use to talk to each other (patient picked, profile saved)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import viser
from fastapi import HTTPException
from pydantic import ValidationError
from sqlalchemy.orm import Session

from clinic_ui.logins import DEACTIVATED
from clinic_ui.state import UiState
from core_fuzzy.spec import ControllerSpec
from server.patients.schemas import PatientOut
from server.profiles.service import CheckError
from server.users.models import EDITOR_ROLES, User

log = logging.getLogger(__name__)
T = TypeVar("T")


class Refused(Exception):
    """An action this tab may not take (the message is shown to the person)."""


@dataclass(frozen=True)
class Viewer:
    """The person behind a tab, as verified when it connected."""

    user_id: int
    email: str
    full_name: str
    role: str
    sid: str
    address: str

    @property
    def can_edit(self) -> bool:
        return self.role in EDITOR_ROLES

    @property
    def name(self) -> str:
        return self.full_name or self.email


class Signal(Generic[T]):
    """Listeners called in order with one value."""

    def __init__(self) -> None:
        self._listeners: list[Callable[[T], None]] = []

    def connect(self, listener: Callable[[T], None]) -> None:
        self._listeners.append(listener)

    def emit(self, value: T) -> None:
        for listener in list(self._listeners):
            listener(value)


class ClientContext:
    """What every view of one tab shares."""

    def __init__(self, client: viser.ClientHandle, viewer: Viewer, state: UiState) -> None:
        self.client = client
        self.viewer = viewer
        self.state = state
        # viser runs callbacks on a thread pool; one tab's edits must apply one at a time.
        self.lock = threading.RLock()
        self.patient: PatientOut | None = None
        self.patient_changed: Signal[PatientOut | None] = Signal()
        #: A version was saved or activated for the current patient.
        self.profile_changed: Signal[int | None] = Signal()
        #: A patient was created (its id), so pickers list it.
        self.patients_changed: Signal[int] = Signal()
        #: A view asks the tuner to load a version into the editor.
        self.load_version: Signal[int] = Signal()
        #: A controller file was read: (controller name, spec, file name) for the editor.
        self.import_controller: Signal[tuple[str, ControllerSpec, str]] = Signal()
        self.closed = False

    @property
    def address(self) -> str:
        return self.viewer.address

    @contextmanager
    def db(self) -> Iterator[tuple[Session, User]]:
        """A database session and the user re-read in it, so that a role change or a
        deactivation takes effect at the next action, as it does for the API."""
        with self.state.sessions() as db:
            user = db.get(User, self.viewer.user_id)
            if user is None or not user.is_active:
                self.state.logins.end(self.viewer.sid, DEACTIVATED)
                raise Refused("your account is no longer active")
            yield db, user

    def require_editor(self, user: User) -> None:
        """The REST API's rule for writes (EditorUser): admins and clinicians, not viewers."""
        if user.role not in EDITOR_ROLES:
            raise Refused(f"this needs the role {' or '.join(EDITOR_ROLES)}; you are "
                          f"{user.role}")

    def require_editor_role(self) -> None:
        """The same rule for edits that stay in this tab (a draft), from the role verified
        when the tab connected; saving re-reads the user."""
        if not self.viewer.can_edit:
            raise Refused(f"this needs the role {' or '.join(EDITOR_ROLES)}; you are "
                          f"{self.viewer.role}")

    def select_patient(self, patient: PatientOut | None) -> None:
        self.patient = patient
        self.patient_changed.emit(patient)

    def notify(self, title: str, body: str, *, error: bool = False) -> None:
        self.client.add_notification(title, body, color="red" if error else "blue",
                                     auto_close_seconds=None if error else 4.0,
                                     with_close_button=True)

    def action(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A viser callback for ``fn`` that ignores the server's own value changes, counts
        as activity, runs under this tab's lock and shows refusals and service errors
        (404, 409, failed checks, invalid input) as messages instead of losing them."""

        def callback(event: Any) -> None:
            if getattr(event, "client", None) is None or self.closed:
                return  # the server set the value itself, or the tab is going away
            if self.state.logins.touch(self.viewer.sid) is None:
                return  # the login ended: the proxy is closing this tab
            with self.lock:
                try:
                    fn(event)
                except Refused as exc:
                    self.notify("Not allowed", str(exc), error=True)
                except CheckError as exc:
                    self.notify("The checks found errors", str(exc), error=True)
                except HTTPException as exc:
                    self.notify("Could not do that", str(exc.detail), error=True)
                except ValidationError as exc:
                    self.notify("Invalid value", "; ".join(
                        e["msg"].removeprefix("Value error, ") for e in exc.errors()),
                        error=True)
                except Exception:
                    log.exception("dashboard action failed")
                    self.notify("Something went wrong", "The action failed; it was logged.",
                                error=True)

        return callback
