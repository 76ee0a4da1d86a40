"""Camera frames of a dataset: datasets.image_shapes, camera key -> [H, W, 3] (issue 15). NULL for
rows from before it, read as no cameras: learning with a camera key of such a dataset is refused,
and uploading the file again (same sha256, same row) does not refill it.

Revision ID: 0005
Revises: 0004
Create Date: 2027-03-01
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.add_column(sa.Column("image_shapes", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.drop_column("image_shapes")
