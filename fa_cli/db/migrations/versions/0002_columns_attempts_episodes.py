"""Filter columns on jobs, the attempts table, and training episodes in compact rows.

- ``jobs`` gains ``frame_stack``, ``noise_type``, ``noise_dims`` and ``noise_mode``,
  filled from each job's config, so filters and reports select in SQL.
- ``attempts``: one row per worker's go at a job (provenance, outcome, log).
- Training episodes were one ``train`` metrics row each (about 4,300 rows for a
  1M-step LunarLander run); they become one ``episodes`` row per stretch between
  eval points, the episodes as columns: ``{"t": [...], "r": [...], "l": [...]}``.
- Eval rows that hold a mean attention matrix gain the split the report now shows:
  the attention mass real-feature queries and noisy queries put on noisy keys
  (exact from the head- and sample-averaged matrix, since both are linear in it).
- The pre-Alembic ``schema_version`` table goes; ``alembic_version`` replaces it.

Revision ID: 0002
Revises: 0001
"""

import json
from bisect import bisect_left

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def _now(dialect: str) -> sa.TextClause:
    if dialect == "sqlite":
        return sa.text("((julianday('now') - 2440587.5) * 86400.0)")
    return sa.text("extract(epoch from clock_timestamp())::float8")


def _json(value):
    return json.loads(value) if isinstance(value, str) else value


def upgrade() -> None:
    bind = op.get_bind()
    for name, kind in (("frame_stack", sa.Integer), ("noise_type", sa.String(16)), ("noise_dims", sa.Integer),
                       ("noise_mode", sa.String(16))):
        op.add_column("jobs", sa.Column(name, kind))
    jobs = sa.table("jobs", sa.column("id"), sa.column("config", sa.JSON), sa.column("noisy_positions", sa.JSON), sa.column("steps_done"),
                    sa.column("frame_stack"), sa.column("noise_type"), sa.column("noise_dims"), sa.column("noise_mode"))
    job_rows = bind.execute(sa.select(jobs.c.id, jobs.c.config, jobs.c.noisy_positions, jobs.c.steps_done)).all()
    for job_id, config, _, _ in job_rows:
        config = _json(config)
        noise = config.get("noise", {})
        bind.execute(
            jobs.update().where(jobs.c.id == job_id).values(
                frame_stack=int(config["frame_stack"]), noise_type=noise.get("type", "none"),
                noise_dims=int(noise.get("dims", 0)), noise_mode=noise.get("mode", "append"),
            )
        )

    op.create_table(
        "attempts",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("owner", sa.String(256), nullable=False),
        sa.Column("started_at", sa.Float, nullable=False, server_default=_now(bind.dialect.name)),
        sa.Column("ended_at", sa.Float),
        sa.Column("start_step", sa.Integer, nullable=False),
        sa.Column("end_step", sa.Integer),
        sa.Column("outcome", sa.String(32)),
        sa.Column("provenance", sa.JSON, nullable=False),
        sa.Column("log", sa.Text),
    )
    op.create_index("ix_attempts_job", "attempts", ["job_id", "attempt"])

    metrics = sa.table("metrics", sa.column("id"), sa.column("job_id"), sa.column("kind"), sa.column("timestep"),
                       sa.column("value"), sa.column("data", sa.JSON), sa.column("attempt"))
    for job_id, _, noisy, steps_done in job_rows:
        evals = bind.execute(
            sa.select(metrics.c.id, metrics.c.timestep, metrics.c.data)
            .where(metrics.c.job_id == job_id, metrics.c.kind == "eval").order_by(metrics.c.timestep)
        ).all()
        _split_attention(bind, metrics, evals, _json(noisy) or [])
        episodes = bind.execute(
            sa.select(metrics.c.timestep, metrics.c.value, metrics.c.data, metrics.c.attempt)
            .where(metrics.c.job_id == job_id, metrics.c.kind == "train").order_by(metrics.c.timestep, metrics.c.id)
        ).all()
        if not episodes:
            continue
        # Each episode goes to the stretch that ends at the first eval point at or after it.
        ends = sorted({t for _, t, _ in evals} | {max(int(steps_done or 0), episodes[-1][0])})
        stretches: dict[int, list] = {}
        for t, r, data, attempt in episodes:
            end = ends[bisect_left(ends, t)]
            stretches.setdefault(end, []).append((t, r, int((_json(data) or {}).get("length", 0)), attempt))
        rows = [
            {"job_id": job_id, "kind": "episodes", "timestep": end, "attempt": max(e[3] for e in chunk),
             "value": sum(e[1] for e in chunk) / len(chunk),
             "data": {"t": [e[0] for e in chunk], "r": [round(e[1], 3) for e in chunk], "l": [e[2] for e in chunk]}}
            for end, chunk in sorted(stretches.items())
        ]
        bind.execute(metrics.insert(), rows)
        bind.execute(metrics.delete().where(metrics.c.job_id == job_id, metrics.c.kind == "train"))
    op.drop_table("schema_version")


def _split_attention(bind, metrics, evals, noisy: list[int]) -> None:
    for row_id, _, data in evals:
        data = _json(data) or {}
        attention = data.get("attention")
        matrix = attention.get("matrix") if attention else None
        if not matrix or not noisy or max(noisy) >= len(matrix):
            continue
        noisy_set = set(noisy)
        real_rows = [row for i, row in enumerate(matrix) if i not in noisy_set]
        noisy_rows = [row for i, row in enumerate(matrix) if i in noisy_set]
        mass = lambda rows: sum(sum(row[j] for j in noisy) for row in rows) / len(rows)  # noqa: E731
        attention["real_to_noisy"] = mass(real_rows) if real_rows else None
        attention["noisy_to_noisy"] = mass(noisy_rows)
        bind.execute(metrics.update().where(metrics.c.id == row_id).values(data=data))
