"""Datasets in the blob store: datasets.stored_in ("database" | "store"), datasets.data nullable.
Existing rows keep their bytes in `data` and read as before (stored_in "database"); new uploads go
to the content-addressed blob store (service/blobstore.py) with only metadata and sha256 here
(issue 13).

Revision ID: 0004
Revises: 0003
Create Date: 2027-02-10
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("stored_in", sa.String(length=16), server_default="database", nullable=False)
        )
        batch_op.alter_column("data", existing_type=sa.LargeBinary(), nullable=True)


def downgrade() -> None:
    # rows whose bytes are only in the blob store cannot go back into a NOT NULL column
    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.alter_column("data", existing_type=sa.LargeBinary(), nullable=False)
        batch_op.drop_column("stored_in")
