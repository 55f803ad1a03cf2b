"""Recording chunks (float32, one second each) and session events; rows are never changed."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Float, ForeignKey, Integer, LargeBinary, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base, UTCDateTime, utcnow


class RecordingChunk(Base):
    __tablename__ = "recording_chunks"
    __table_args__ = (UniqueConstraint("session_id", "stream", "seq",
                                       name="uq_recording_chunks_session_stream_seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("device_sessions.id"), index=True)
    stream: Mapped[str] = mapped_column(String(32))
    seq: Mapped[int] = mapped_column(Integer)
    t0: Mapped[float] = mapped_column(Float)  # device time of the first sample, s
    samples: Mapped[int] = mapped_column(Integer)
    channels: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)  # little-endian float32, row-major


class SessionEvent(Base):
    __tablename__ = "session_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("device_sessions.id"), index=True)
    t: Mapped[float] = mapped_column(Float)  # device time, s
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    kind: Mapped[str] = mapped_column(String(32))
    data: Mapped[str] = mapped_column(Text, default="{}")  # JSON
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"), nullable=True)
