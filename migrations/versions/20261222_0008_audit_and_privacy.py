"""audit log, the fleet's blur setting, deletion marks on map and model versions (issue 19)

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22 04:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "audit_log",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("fleet_id", sa.String(length=32), nullable=False),
        sa.Column("actor_key_id", sa.String(length=32), nullable=True),
        sa.Column("actor_role", sa.String(length=16), nullable=False),
        sa.Column("action", sa.String(length=64), nullable=False),
        sa.Column("target_type", sa.String(length=32), nullable=False),
        sa.Column("target_id", sa.String(length=200), nullable=True),
        sa.Column("detail", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"],
            ["fleets.id"],
            name=op.f("fk_audit_log_fleet_id_fleets"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit_log")),
    )
    with op.batch_alter_table("audit_log", schema=None) as batch_op:
        batch_op.create_index(
            "ix_audit_log_fleet_created", ["fleet_id", "created_at", "id"], unique=False
        )
    with op.batch_alter_table("fleets", schema=None) as batch_op:
        # Existing fleets keep the safe default: frames are blurred unless an admin says not.
        batch_op.add_column(
            sa.Column("blur_frames", sa.Boolean(), nullable=False, server_default=sa.true())
        )
    with op.batch_alter_table("map_versions", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("needs_rebuild", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch_op.add_column(sa.Column("rebuild_reason", sa.Text(), nullable=True))
    with op.batch_alter_table("model_versions", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column(
                "trained_on_deleted_drives",
                sa.JSON(),
                nullable=False,
                server_default=sa.text("'[]'"),
            )
        )


def downgrade() -> None:
    with op.batch_alter_table("model_versions", schema=None) as batch_op:
        batch_op.drop_column("trained_on_deleted_drives")
    with op.batch_alter_table("map_versions", schema=None) as batch_op:
        batch_op.drop_column("rebuild_reason")
        batch_op.drop_column("needs_rebuild")
    with op.batch_alter_table("fleets", schema=None) as batch_op:
        batch_op.drop_column("blur_frames")
    with op.batch_alter_table("audit_log", schema=None) as batch_op:
        batch_op.drop_index("ix_audit_log_fleet_created")
    op.drop_table("audit_log")
