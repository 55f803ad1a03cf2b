"""Device sessions: one row per session, its state updated as it runs."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Boolean, Float, ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base, UTCDateTime, utcnow

#: Session states. ``running`` and ``standby`` are live; the others are final.
LIVE_STATUSES = ("running", "standby")
FINAL_STATUSES = ("stopped", "interrupted", "failed")
STATUSES = LIVE_STATUSES + FINAL_STATUSES


class DeviceSession(Base):
    __tablename__ = "device_sessions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    profile_version: Mapped[int] = mapped_column(Integer)
    started_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"), nullable=True)
    device_kind: Mapped[str] = mapped_column(String(16))  # "sim" | "lsl"
    device: Mapped[str] = mapped_column(Text)  # the request's device JSON
    tuner: Mapped[bool] = mapped_column(Boolean)
    status: Mapped[str] = mapped_column(String(16), index=True)
    channels: Mapped[str] = mapped_column(Text)  # JSON list of recorded channel names
    rate_hz: Mapped[float] = mapped_column(Float)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    end_reason: Mapped[str] = mapped_column(Text, default="")
