"""air handlers: AHU observations, AHU decisions, AHU overrides; transitions gain the AHU context

``ahu_observations`` (one row per AHU per tick: SAT setpoint and measured SAT, mixed and outdoor air,
fan power and supply flow where the BMS has them, valid / degraded reason) and ``ahu_decisions``
(who decided the SAT setpoint - the rule, an operator override, hold or the AHU's own logic - what
was proposed, what the SAT guard let through and why, written / outranked) are time series: on
PostgreSQL they are partitioned exactly like 0004's tables (``PARTITION BY LIST (site_id)``, each
site's partition ``PARTITION BY RANGE (tick_time)`` by month, no default partition, primary key
(id, site_id, tick_time), no foreign key: the site trigger drops a deleted site's partitions, now of
these tables too). The site partitions of every existing site and the months its ticks already
have are created here; later months come from the write path and ``regula db maintain``
(service/store/partitions.py lists these tables). On SQLite they are plain tables.

``ahu_overrides`` (an operator's SAT setpoint with expiry; small, not partitioned) and three
nullable columns on ``transitions``: the AHU serving the zone and its SAT setpoint / measured SAT
at the time the policy decided (``ahu_id``, ``ahu_sat_setpoint_c``, ``ahu_supply_air_temp_c``);
NULL for the rows already stored and for zones no AHU serves. Nothing is copied: adding nullable
columns keeps every stored row as it is (on PostgreSQL the columns reach every partition).

Revision ID: 0005
Revises: 0004
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op
from sqlalchemy import text

revision: str = "0005"
down_revision: Union[str, None] = "0004"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

ZONE_TABLES = ("ticks", "observations", "decisions", "transitions")
AHU_TABLES = ("ahu_observations", "ahu_decisions")
TRANSITION_COLUMNS = (("ahu_id", sa.String(length=64)), ("ahu_sat_setpoint_c", sa.Float()),
                      ("ahu_supply_air_temp_c", sa.Float()))

_DROP_SITE_PARTITIONS = """
CREATE OR REPLACE FUNCTION regula_drop_site_partitions() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE t text;
BEGIN
    FOREACH t IN ARRAY ARRAY[{tables}] LOOP
        EXECUTE format('DROP TABLE IF EXISTS %I', t || '_s' || OLD.id);
    END LOOP;
    RETURN OLD;
END $$
"""


def _drop_site_partitions(tables) -> str:
    return _DROP_SITE_PARTITIONS.format(tables=", ".join(f"'{t}'" for t in tables))


def _columns(table: str) -> list:
    if table == "ahu_observations":
        return [
            sa.Column("sat_setpoint_c", sa.Float(), nullable=True),
            sa.Column("supply_air_temp_c", sa.Float(), nullable=True),
            sa.Column("mixed_air_temp_c", sa.Float(), nullable=True),
            sa.Column("outdoor_air_temp_c", sa.Float(), nullable=True),
            sa.Column("fan_power_w", sa.Float(), nullable=True),
            sa.Column("supply_airflow_cfm", sa.Float(), nullable=True),
            sa.Column("valid", sa.Boolean(), nullable=False),
            sa.Column("degraded_reason", sa.String(length=200), nullable=True),
        ]
    return [
        sa.Column("controller", sa.String(length=32), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("proposed_sat_setpoint_c", sa.Float(), nullable=True),
        sa.Column("sat_setpoint_c", sa.Float(), nullable=True),
        sa.Column("clamps", sa.JSON(), nullable=False),
        sa.Column("reason", sa.String(length=200), nullable=True),
        sa.Column("override_id", sa.Integer(), nullable=True),
        sa.Column("written", sa.Boolean(), nullable=False),
        sa.Column("write_error", sa.String(length=300), nullable=True),
        sa.Column("outranked", sa.Boolean(), nullable=False),
    ]


_UNIQUE = {"ahu_observations": "uq_ahu_obs_site_ahu_time", "ahu_decisions": "uq_ahu_dec_site_ahu_time"}


def _add_month(year: int, month: int) -> tuple[int, int]:
    return (year + 1, 1) if month == 12 else (year, month + 1)


def upgrade() -> None:
    conn = op.get_bind()
    pg = conn.dialect.name == "postgresql"
    for table in AHU_TABLES:
        key = ["site_id", "ahu_id", "tick_time"]
        if pg:  # as 0004 left the zone tables: bigint ids, keys holding both partition keys, no FK
            op.create_table(
                table,
                sa.Column("id", sa.BigInteger(), autoincrement=True, nullable=False),
                sa.Column("site_id", sa.Integer(), nullable=False),
                sa.Column("ahu_id", sa.String(length=64), nullable=False),
                sa.Column("tick_time", sa.DateTime(), nullable=False),
                *_columns(table),
                sa.PrimaryKeyConstraint("id", "site_id", "tick_time", name=f"{table}_pkey"),
                sa.UniqueConstraint(*key, name=_UNIQUE[table]),
                postgresql_partition_by="LIST (site_id)",
            )
        else:
            op.create_table(
                table,
                sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
                sa.Column("site_id", sa.Integer(), nullable=False),
                sa.Column("ahu_id", sa.String(length=64), nullable=False),
                sa.Column("tick_time", sa.DateTime(), nullable=False),
                *_columns(table),
                sa.ForeignKeyConstraint(["site_id"], ["sites.id"], ondelete="CASCADE"),
                sa.PrimaryKeyConstraint("id"),
                sa.UniqueConstraint(*key, name=_UNIQUE[table]),
            )
    op.create_table(
        "ahu_overrides",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=False),
        sa.Column("ahu_id", sa.String(length=64), nullable=False),
        sa.Column("sat_setpoint_c", sa.Float(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created_by", sa.String(length=200), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("starts_at", sa.DateTime(), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=False),
        sa.Column("cancelled_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(["site_id"], ["sites.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_ahu_overrides_site_ahu", "ahu_overrides", ["site_id", "ahu_id"])
    for name, type_ in TRANSITION_COLUMNS:
        op.add_column("transitions", sa.Column(name, type_, nullable=True))
    if not pg:
        return
    # Partitions for the sites already stored: the site's own, and the months its ticks have.
    sites = sorted(conn.execute(text("SELECT id FROM sites")).scalars())
    months = sorted(conn.execute(text(
        "SELECT DISTINCT site_id, CAST(EXTRACT(year FROM tick_time) AS int), "
        "CAST(EXTRACT(month FROM tick_time) AS int) FROM ticks")).all())
    for table in AHU_TABLES:
        for site_id in sites:
            conn.execute(text(f'CREATE TABLE "{table}_s{site_id}" PARTITION OF "{table}" FOR VALUES IN ({site_id}) '
                              f"PARTITION BY RANGE (tick_time)"))
        for site_id, year, month in months:
            if site_id not in sites:  # pragma: no cover - 0004 keeps no rows of an unknown site
                continue
            ny, nm = _add_month(year, month)
            conn.execute(text(
                f'CREATE TABLE "{table}_s{site_id}_m{year:04d}{month:02d}" PARTITION OF "{table}_s{site_id}" '
                f"FOR VALUES FROM ('{year:04d}-{month:02d}-01') TO ('{ny:04d}-{nm:02d}-01')"))
    conn.execute(text(_drop_site_partitions(ZONE_TABLES + AHU_TABLES)))


def downgrade() -> None:
    conn = op.get_bind()
    pg = conn.dialect.name == "postgresql"
    if pg:
        conn.execute(text(_drop_site_partitions(ZONE_TABLES)))
        for name, _ in TRANSITION_COLUMNS:  # on the partitioned parent: every partition follows
            op.drop_column("transitions", name)
    else:
        with op.batch_alter_table("transitions") as batch:  # SQLite copies the table, every row
            for name, _ in TRANSITION_COLUMNS:
                batch.drop_column(name)
    op.drop_index("ix_ahu_overrides_site_ahu", table_name="ahu_overrides")
    op.drop_table("ahu_overrides")
    for table in reversed(AHU_TABLES):
        op.drop_table(table)  # PostgreSQL: its partitions go with it
