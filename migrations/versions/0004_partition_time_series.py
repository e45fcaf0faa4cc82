"""partition the time-series tables by site, then by month (PostgreSQL; no-op on SQLite)

ticks, observations, decisions and transitions become ``PARTITION BY LIST (site_id)``, each site's
partition ``PARTITION BY RANGE (tick_time)`` by month (names ``<table>_s<site>_m<YYYYMM>``, see
service/store/partitions.py). Converted in place in the migration's transaction: the plain table is
renamed aside, the partitioned one created with the same columns, the partitions every stored
(site, month) needs created, every row copied, the counts compared, the plain table dropped.
Constraints: the unique natural keys keep their names (they contain both partition keys); the
primary key becomes (id, site_id, tick_time), as a partitioned table's unique indexes must include
the partition keys; ``id`` becomes bigint (a fleet passes 2**31 rows within months), its sequence kept.
There is no default partition: a row no partition takes is refused, never misfiled.
The foreign key site_id -> sites is replaced by what the partitions already guarantee: a site's
partition exists only for a site row (service/store/partitions.py checks it), so a row of an unknown
site has nowhere to go; and ON DELETE CASCADE becomes a trigger on sites that drops the deleted
site's partitions. The per-row foreign-key check was over half of the server's time for a large
tick's COPY (10,000 zones, 3 tables: 0.95 s -> 0.41 s, see docs/bench/fleet_ingest.md).

Revision ID: 0004
Revises: 0003
"""
from typing import Sequence, Union

from alembic import op
from sqlalchemy import text

revision: str = "0004"
down_revision: Union[str, None] = "0003"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

# table -> (unique natural key name, its columns, other indexes {name: columns})
TABLES = {
    "ticks": ("uq_ticks_site_time", "site_id, tick_time", {}),
    "observations": ("uq_obs_site_zone_time", "site_id, zone_id, tick_time", {}),
    "decisions": ("uq_dec_site_zone_time", "site_id, zone_id, tick_time", {}),
    "transitions": ("uq_tr_site_zone_time", "site_id, zone_id, tick_time", {"ix_tr_site_time": "site_id, tick_time"}),
}


DROP_SITE_PARTITIONS = """
CREATE FUNCTION regula_drop_site_partitions() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE t text;
BEGIN
    FOREACH t IN ARRAY ARRAY['ticks', 'observations', 'decisions', 'transitions'] LOOP
        EXECUTE format('DROP TABLE IF EXISTS %I', t || '_s' || OLD.id);
    END LOOP;
    RETURN OLD;
END $$
"""


def _columns(conn, table: str) -> str:
    names = conn.execute(text(
        "SELECT attname FROM pg_attribute WHERE attrelid = CAST(:t AS regclass) AND attnum > 0 "
        "AND NOT attisdropped ORDER BY attnum"), {"t": table}).scalars()
    return ", ".join(f'"{n}"' for n in names)


def _move_aside(conn, table: str, suffix: str) -> str:
    uq, _, indexes = TABLES[table]
    old = f"{table}__{suffix}"
    conn.execute(text(f'ALTER TABLE "{table}" RENAME TO "{old}"'))
    conn.execute(text(f'ALTER TABLE "{old}" RENAME CONSTRAINT "{table}_pkey" TO "{old}_pkey"'))
    conn.execute(text(f'ALTER TABLE "{old}" RENAME CONSTRAINT "{uq}" TO "{uq}__{suffix}"'))
    for name in indexes:
        conn.execute(text(f'ALTER INDEX "{name}" RENAME TO "{name}__{suffix}"'))
    return old


def _copy_rows(conn, src: str, dst: str) -> None:
    cols = _columns(conn, src)
    conn.execute(text(f'INSERT INTO "{dst}" ({cols}) SELECT {cols} FROM "{src}"'))
    n_src = conn.execute(text(f'SELECT count(*) FROM "{src}"')).scalar()
    n_dst = conn.execute(text(f'SELECT count(*) FROM "{dst}"')).scalar()
    if n_src != n_dst:  # pragma: no cover - a guard: the transaction rolls back
        raise RuntimeError(f"{dst}: {n_dst} rows after the copy, {n_src} before")


def _add_month(year: int, month: int) -> tuple[int, int]:
    return (year + 1, 1) if month == 12 else (year, month + 1)


def upgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return  # SQLite (the embedded default) keeps plain tables
    for table, (uq, key, indexes) in TABLES.items():
        old = _move_aside(conn, table, "plain")
        conn.execute(text(f'CREATE TABLE "{table}" (LIKE "{old}" INCLUDING DEFAULTS) PARTITION BY LIST (site_id)'))
        conn.execute(text(f'ALTER TABLE "{table}" ALTER COLUMN id TYPE bigint'))
        conn.execute(text(f'ALTER SEQUENCE "{table}_id_seq" AS bigint OWNED BY "{table}".id'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{table}_pkey" PRIMARY KEY (id, site_id, tick_time)'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{uq}" UNIQUE ({key})'))
        for name, cols in indexes.items():
            conn.execute(text(f'CREATE INDEX "{name}" ON "{table}" ({cols})'))
        sites = conn.execute(text(f'SELECT DISTINCT site_id FROM "{old}" UNION SELECT id FROM sites')).scalars()
        for site_id in sorted(sites):
            conn.execute(text(f'CREATE TABLE "{table}_s{site_id}" PARTITION OF "{table}" FOR VALUES IN ({site_id}) '
                              f"PARTITION BY RANGE (tick_time)"))
        months = conn.execute(text(
            f"SELECT DISTINCT site_id, CAST(EXTRACT(year FROM tick_time) AS int), "
            f'CAST(EXTRACT(month FROM tick_time) AS int) FROM "{old}"')).all()
        for site_id, year, month in sorted(months):
            ny, nm = _add_month(year, month)
            conn.execute(text(
                f'CREATE TABLE "{table}_s{site_id}_m{year:04d}{month:02d}" PARTITION OF "{table}_s{site_id}" '
                f"FOR VALUES FROM ('{year:04d}-{month:02d}-01') TO ('{ny:04d}-{nm:02d}-01')"))
        _copy_rows(conn, old, table)
        conn.execute(text(f'DROP TABLE "{old}"'))
        conn.execute(text(f'ANALYZE "{table}"'))
    conn.execute(text(DROP_SITE_PARTITIONS))
    conn.execute(text("CREATE TRIGGER sites_drop_partitions AFTER DELETE ON sites FOR EACH ROW "
                      "EXECUTE FUNCTION regula_drop_site_partitions()"))


def downgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    conn.execute(text("DROP TRIGGER sites_drop_partitions ON sites"))
    conn.execute(text("DROP FUNCTION regula_drop_site_partitions()"))
    for table, (uq, key, indexes) in TABLES.items():
        old = _move_aside(conn, table, "parted")
        conn.execute(text(f'CREATE TABLE "{table}" (LIKE "{old}" INCLUDING DEFAULTS)'))
        conn.execute(text(f'ALTER TABLE "{table}" ALTER COLUMN id TYPE integer'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{table}_pkey" PRIMARY KEY (id)'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{uq}" UNIQUE ({key})'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{table}_site_id_fkey" FOREIGN KEY (site_id) '
                          f"REFERENCES sites (id) ON DELETE CASCADE"))
        for name, cols in indexes.items():
            conn.execute(text(f'CREATE INDEX "{name}" ON "{table}" ({cols})'))
        _copy_rows(conn, old, table)
        conn.execute(text(f'ALTER SEQUENCE "{table}_id_seq" AS integer OWNED BY "{table}".id'))
        conn.execute(text(f'DROP TABLE "{old}" CASCADE'))
