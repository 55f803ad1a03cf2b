"""Device sessions, recording chunks, session events (chunks and events insert-only) and
experiment jobs.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

PROTECTED = {"recording_chunks": "recordings are never modified or deleted",
             "session_events": "session events are never modified or deleted"}


def upgrade() -> None:
    op.create_table(
        "device_sessions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("patient_id", sa.Integer, sa.ForeignKey(
            "patients.id", name="fk_device_sessions_patient_id_patients"), nullable=False),
        sa.Column("profile_version", sa.Integer, nullable=False),
        sa.Column("started_by", sa.Integer, sa.ForeignKey(
            "users.id", name="fk_device_sessions_started_by_users"), nullable=True),
        sa.Column("device_kind", sa.String(16), nullable=False),
        sa.Column("device", sa.Text, nullable=False),
        sa.Column("tuner", sa.Boolean, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("channels", sa.Text, nullable=False),
        sa.Column("rate_hz", sa.Float, nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("end_reason", sa.Text, nullable=False),
    )
    op.create_index("ix_device_sessions_patient_id", "device_sessions", ["patient_id"])
    op.create_index("ix_device_sessions_status", "device_sessions", ["status"])
    op.create_table(
        "recording_chunks",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("session_id", sa.Integer, sa.ForeignKey(
            "device_sessions.id", name="fk_recording_chunks_session_id_device_sessions"),
            nullable=False),
        sa.Column("stream", sa.String(32), nullable=False),
        sa.Column("seq", sa.Integer, nullable=False),
        sa.Column("t0", sa.Float, nullable=False),
        sa.Column("samples", sa.Integer, nullable=False),
        sa.Column("channels", sa.Integer, nullable=False),
        sa.Column("payload", sa.LargeBinary, nullable=False),
        sa.UniqueConstraint("session_id", "stream", "seq",
                            name="uq_recording_chunks_session_stream_seq"),
    )
    op.create_index("ix_recording_chunks_session_id", "recording_chunks", ["session_id"])
    op.create_table(
        "session_events",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("session_id", sa.Integer, sa.ForeignKey(
            "device_sessions.id", name="fk_session_events_session_id_device_sessions"),
            nullable=False),
        sa.Column("t", sa.Float, nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("data", sa.Text, nullable=False),
        sa.Column("user_id", sa.Integer, sa.ForeignKey(
            "users.id", name="fk_session_events_user_id_users"), nullable=True),
    )
    op.create_index("ix_session_events_session_id", "session_events", ["session_id"])
    op.create_table(
        "experiments",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("patient_id", sa.Integer, sa.ForeignKey(
            "patients.id", name="fk_experiments_patient_id_patients"), nullable=False),
        sa.Column("profile_version", sa.Integer, nullable=False),
        sa.Column("patients", sa.Integer, nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("progress", sa.Float, nullable=False),
        sa.Column("created_by", sa.Integer, sa.ForeignKey(
            "users.id", name="fk_experiments_created_by_users"), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("error", sa.Text, nullable=False),
        sa.Column("result", sa.Text, nullable=True),
        sa.Column("figure", sa.LargeBinary, nullable=True),
    )
    op.create_index("ix_experiments_patient_id", "experiments", ["patient_id"])
    dialect = op.get_bind().dialect.name
    for table, message in PROTECTED.items():
        if dialect == "sqlite":
            for event in ("UPDATE", "DELETE"):
                op.execute(f"CREATE TRIGGER {table}_no_{event.lower()} BEFORE {event} ON "
                           f"{table} BEGIN SELECT RAISE(ABORT, '{message}'); END")
        else:
            op.execute(f"CREATE FUNCTION {table}_immutable() RETURNS trigger LANGUAGE plpgsql "
                       f"AS $$ BEGIN RAISE EXCEPTION '{message}'; END $$")
            op.execute(f"CREATE TRIGGER {table}_immutable BEFORE UPDATE OR DELETE ON {table} "
                       f"FOR EACH ROW EXECUTE FUNCTION {table}_immutable()")


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    for table in PROTECTED:
        if dialect == "sqlite":
            for event in ("update", "delete"):
                op.execute(f"DROP TRIGGER IF EXISTS {table}_no_{event}")
        else:
            op.execute(f"DROP TRIGGER IF EXISTS {table}_immutable ON {table}")
            op.execute(f"DROP FUNCTION IF EXISTS {table}_immutable()")
    op.drop_table("experiments")
    op.drop_table("session_events")
    op.drop_table("recording_chunks")
    op.drop_table("device_sessions")
