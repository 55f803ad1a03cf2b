"""Every table, imported in one place for migrations and metadata."""

from server.audit.models import AuditEntry
from server.core.db import Base
from server.experiments.models import Experiment
from server.patients.models import Patient
from server.profiles.models import ProfileVersion
from server.recordings.models import RecordingChunk, SessionEvent
from server.sessions.models import DeviceSession
from server.users.models import CareTeam, CareTeamMember, User

__all__ = ["AuditEntry", "Base", "CareTeam", "CareTeamMember", "DeviceSession", "Experiment",
           "Patient", "ProfileVersion", "RecordingChunk", "SessionEvent", "User"]
