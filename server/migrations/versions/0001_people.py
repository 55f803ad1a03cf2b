"""Users, care teams and patients.

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "users",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("email", sa.String(254), nullable=False),
        sa.Column("full_name", sa.String(200), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.Column("password_hash", sa.String(255), nullable=False),
        sa.Column("is_active", sa.Boolean, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("role IN ('admin', 'clinician', 'viewer')", name="ck_users_role"),
        sa.UniqueConstraint("email", name="uq_users_email"),
    )
    op.create_table(
        "care_teams",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(120), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("name", name="uq_care_teams_name"),
    )
    op.create_table(
        "care_team_members",
        sa.Column("team_id", sa.Integer, sa.ForeignKey(
            "care_teams.id", ondelete="CASCADE",
            name="fk_care_team_members_team_id_care_teams"), primary_key=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey(
            "users.id", ondelete="CASCADE", name="fk_care_team_members_user_id_users"),
            primary_key=True),
    )
    op.create_table(
        "patients",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("code", sa.String(64), nullable=False),
        sa.Column("team_id", sa.Integer, sa.ForeignKey(
            "care_teams.id", name="fk_patients_team_id_care_teams"), nullable=False),
        sa.Column("notes", sa.Text, nullable=False),
        sa.Column("active_version", sa.Integer, nullable=True),
        sa.Column("created_by", sa.Integer, sa.ForeignKey(
            "users.id", name="fk_patients_created_by_users"), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("code", name="uq_patients_code"),
    )
    op.create_index("ix_patients_team_id", "patients", ["team_id"])


def downgrade() -> None:
    op.drop_index("ix_patients_team_id", "patients")
    op.drop_table("patients")
    op.drop_table("care_team_members")
    op.drop_table("care_teams")
    op.drop_table("users")
