"""Initial registry schema: tasks, datasets, blobs, experts, router versions, aliases, jobs,
evaluations, expert-id allocations and stages (see service/models.py).

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0001'
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('blobs',
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('kind', sa.String(length=32), nullable=False),
    sa.Column('data', sa.LargeBinary(), nullable=False),
    sa.Column('meta', sa.JSON(), nullable=False),
    sa.Column('versions', sa.JSON(), nullable=False),
    sa.Column('size_bytes', sa.BigInteger(), nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('sha256', name=op.f('pk_blobs'))
    )
    with op.batch_alter_table('blobs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_blobs_kind'), ['kind'], unique=False)

    op.create_table('datasets',
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('filename', sa.String(length=255), nullable=True),
    sa.Column('size_bytes', sa.BigInteger(), nullable=False),
    sa.Column('n_demos', sa.Integer(), nullable=False),
    sa.Column('n_samples', sa.Integer(), nullable=False),
    sa.Column('obs_dims', sa.JSON(), nullable=False),
    sa.Column('action_dim', sa.Integer(), nullable=False),
    sa.Column('env_args', sa.JSON(), nullable=False),
    sa.Column('data', sa.LargeBinary(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('sha256', name=op.f('pk_datasets'))
    )
    op.create_table('expert_id_allocations',
    sa.Column('job_id', sa.String(length=36), nullable=False),
    sa.Column('start', sa.Integer(), nullable=False),
    sa.Column('count', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('job_id', name=op.f('pk_expert_id_allocations'))
    )
    counter = op.create_table('expert_id_counter',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('next_id', sa.Integer(), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_expert_id_counter'))
    )
    # the single counter row: expert ids are handed out from 0, and only ever increase
    op.bulk_insert(counter, [{'id': 1, 'next_id': 0}])
    op.create_table('jobs',
    sa.Column('id', sa.String(length=36), nullable=False),
    sa.Column('kind', sa.String(length=16), nullable=False),
    sa.Column('task', sa.String(length=64), nullable=False),
    sa.Column('status', sa.String(length=16), nullable=False),
    sa.Column('progress', sa.JSON(), nullable=False),
    sa.Column('history', sa.JSON(), nullable=False),
    sa.Column('params', sa.JSON(), nullable=False),
    sa.Column('result', sa.JSON(), nullable=True),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('broker_task_id', sa.String(length=64), nullable=True),
    sa.Column('cancel_requested', sa.Boolean(), nullable=False),
    sa.Column('attempts', sa.Integer(), nullable=False),
    sa.Column('lock_key', sa.String(length=128), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_jobs')),
    sa.UniqueConstraint('lock_key', name=op.f('uq_jobs_lock_key'))
    )
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_jobs_status'), ['status'], unique=False)
        batch_op.create_index(batch_op.f('ix_jobs_task'), ['task'], unique=False)

    op.create_table('tasks',
    sa.Column('name', sa.String(length=64), nullable=False),
    sa.Column('env', sa.String(length=128), nullable=True),
    sa.Column('obs_dims', sa.JSON(), nullable=False),
    sa.Column('action_dim', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('name', name=op.f('pk_tasks'))
    )
    op.create_table('experts',
    sa.Column('layer', sa.Integer(), nullable=False),
    sa.Column('expert_id', sa.Integer(), nullable=False),
    sa.Column('blob_sha', sa.String(length=64), nullable=False),
    sa.Column('trunk_sha', sa.String(length=64), nullable=False),
    sa.Column('parent_trunk_sha', sa.String(length=64), nullable=True),
    sa.Column('bank', sa.JSON(), nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=False),
    sa.Column('stage', sa.String(length=16), nullable=False),
    sa.Column('datasets', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['blob_sha'], ['blobs.sha256'], name=op.f('fk_experts_blob_sha_blobs')),
    sa.ForeignKeyConstraint(['trunk_sha'], ['blobs.sha256'], name=op.f('fk_experts_trunk_sha_blobs')),
    sa.PrimaryKeyConstraint('layer', 'expert_id', name=op.f('pk_experts'))
    )
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_experts_job_id'), ['job_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_experts_trunk_sha'), ['trunk_sha'], unique=False)

    op.create_table('router_versions',
    sa.Column('task', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('router_sha', sa.String(length=64), nullable=False),
    sa.Column('obs_encoder_sha', sa.String(length=64), nullable=False),
    sa.Column('normalizer_sha', sa.String(length=64), nullable=False),
    sa.Column('golden_sha', sa.String(length=64), nullable=False),
    sa.Column('trunk_sha', sa.String(length=64), nullable=False),
    sa.Column('spec', sa.JSON(), nullable=False),
    sa.Column('candidates', sa.JSON(), nullable=False),
    sa.Column('usage', sa.JSON(), nullable=False),
    sa.Column('params', sa.JSON(), nullable=False),
    sa.Column('stage', sa.String(length=16), nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=False),
    sa.Column('dataset_sha', sa.String(length=64), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['golden_sha'], ['blobs.sha256'], name=op.f('fk_router_versions_golden_sha_blobs')),
    sa.ForeignKeyConstraint(['normalizer_sha'], ['blobs.sha256'], name=op.f('fk_router_versions_normalizer_sha_blobs')),
    sa.ForeignKeyConstraint(['obs_encoder_sha'], ['blobs.sha256'], name=op.f('fk_router_versions_obs_encoder_sha_blobs')),
    sa.ForeignKeyConstraint(['router_sha'], ['blobs.sha256'], name=op.f('fk_router_versions_router_sha_blobs')),
    sa.ForeignKeyConstraint(['task'], ['tasks.name'], name=op.f('fk_router_versions_task_tasks')),
    sa.ForeignKeyConstraint(['trunk_sha'], ['blobs.sha256'], name=op.f('fk_router_versions_trunk_sha_blobs')),
    sa.PrimaryKeyConstraint('task', 'version', name=op.f('pk_router_versions'))
    )
    with op.batch_alter_table('router_versions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_router_versions_job_id'), ['job_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_router_versions_trunk_sha'), ['trunk_sha'], unique=False)

    op.create_table('stages',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=False),
    sa.Column('stage', sa.String(length=16), nullable=False),
    sa.Column('trunk_sha', sa.String(length=64), nullable=False),
    sa.Column('parent_trunk_sha', sa.String(length=64), nullable=True),
    sa.Column('model_config', sa.JSON(), nullable=False),
    sa.Column('tasks', sa.JSON(), nullable=False),
    sa.Column('experts', sa.JSON(), nullable=False),
    sa.Column('golden_check', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['trunk_sha'], ['blobs.sha256'], name=op.f('fk_stages_trunk_sha_blobs')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_stages')),
    sa.UniqueConstraint('job_id', name=op.f('uq_stages_job_id'))
    )
    with op.batch_alter_table('stages', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_stages_stage'), ['stage'], unique=False)

    op.create_table('aliases',
    sa.Column('task', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['task', 'version'], ['router_versions.task', 'router_versions.version'], name='fk_alias_version'),
    sa.ForeignKeyConstraint(['task'], ['tasks.name'], name='fk_alias_task'),
    sa.PrimaryKeyConstraint('task', name=op.f('pk_aliases'))
    )
    op.create_table('evaluations',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=False),
    sa.Column('task', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('episodes', sa.Integer(), nullable=False),
    sa.Column('success_rate', sa.Float(), nullable=False),
    sa.Column('ci_low', sa.Float(), nullable=False),
    sa.Column('ci_high', sa.Float(), nullable=False),
    sa.Column('results', sa.JSON(), nullable=False),
    sa.Column('trace', sa.JSON(), nullable=True),
    sa.Column('summary', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['task', 'version'], ['router_versions.task', 'router_versions.version'], name='fk_eval_version'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_evaluations')),
    sa.UniqueConstraint('job_id', name=op.f('uq_evaluations_job_id'))
    )
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_evaluations_task'), ['task'], unique=False)

    op.create_table('router_candidates',
    sa.Column('task', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('layer', sa.Integer(), nullable=False),
    sa.Column('expert_id', sa.Integer(), nullable=False),
    sa.Column('frequency', sa.Float(), nullable=False),
    sa.ForeignKeyConstraint(['layer', 'expert_id'], ['experts.layer', 'experts.expert_id'], name='fk_rc_expert'),
    sa.ForeignKeyConstraint(['task', 'version'], ['router_versions.task', 'router_versions.version'], name='fk_rc_version'),
    sa.PrimaryKeyConstraint('task', 'version', 'layer', 'expert_id', name=op.f('pk_router_candidates'))
    )
    with op.batch_alter_table('router_candidates', schema=None) as batch_op:
        batch_op.create_index('ix_router_candidates_expert', ['expert_id', 'layer'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('router_candidates', schema=None) as batch_op:
        batch_op.drop_index('ix_router_candidates_expert')

    op.drop_table('router_candidates')
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_evaluations_task'))

    op.drop_table('evaluations')
    op.drop_table('aliases')
    with op.batch_alter_table('stages', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_stages_stage'))

    op.drop_table('stages')
    with op.batch_alter_table('router_versions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_router_versions_trunk_sha'))
        batch_op.drop_index(batch_op.f('ix_router_versions_job_id'))

    op.drop_table('router_versions')
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_experts_trunk_sha'))
        batch_op.drop_index(batch_op.f('ix_experts_job_id'))

    op.drop_table('experts')
    op.drop_table('tasks')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_jobs_task'))
        batch_op.drop_index(batch_op.f('ix_jobs_status'))

    op.drop_table('jobs')
    op.drop_table('expert_id_counter')
    op.drop_table('expert_id_allocations')
    op.drop_table('datasets')
    with op.batch_alter_table('blobs', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_blobs_kind'))

    op.drop_table('blobs')
