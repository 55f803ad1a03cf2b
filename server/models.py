"""Every table, imported in one place for migrations and metadata."""

from server.audit.models import AuditEntry
from server.core.db import Base
from server.patients.models import Patient
from server.profiles.models import ProfileVersion
from server.users.models import CareTeam, CareTeamMember, User

__all__ = ["AuditEntry", "Base", "CareTeam", "CareTeamMember", "Patient", "ProfileVersion",
           "User"]
