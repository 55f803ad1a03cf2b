"""Profile versions (never updated or deleted)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import ForeignKey, Integer, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base, UTCDateTime, utcnow


class ProfileVersion(Base):
    __tablename__ = "profile_versions"
    # The unique pair is what turns two concurrent saves on one base into one 409.
    __table_args__ = (UniqueConstraint("patient_id", "version",
                                       name="uq_profile_versions_patient_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    base_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    author_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"), nullable=True)
    reason: Mapped[str] = mapped_column(Text)
    spec: Mapped[str] = mapped_column(Text)  # TuningProfile JSON
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
