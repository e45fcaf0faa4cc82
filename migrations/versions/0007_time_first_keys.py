"""time-first natural keys on PostgreSQL: (site_id, tick_time, zone_id); no ix_tr_site_time

Fleet ingest (#16 item 2): session 8's perf profile of the backends found btree inserts ~55 % of a
transition row's server CPU. Each tick writes one row per zone at a single tick time, and the unique
natural keys of ``observations``, ``decisions`` and ``transitions`` were (site_id, zone_id,
tick_time): a tick's rows went to one place per zone in each index, n_zones leaf pages touched per
tick and table, each split in turn as its zone's history grows. Keyed (site_id, tick_time, zone_id),
a tick's rows are one run at the end of the index (ticks come in time order): they append to the
rightmost leaf pages. ``transitions`` also carried ``ix_tr_site_time`` (site_id, tick_time), a
second btree every row went into; the new key's prefix is that index (the retrain window's min/max
of tick_time per site reads it), so it goes.

The constraints keep their names (they name the key's columns, not their order) and their column
set, which is what ON CONFLICT (site_id, zone_id, tick_time) infers the arbiter index from: the
store's replay path (staging table, INSERT ... ON CONFLICT DO NOTHING) is unchanged.

Queries by zone (a zone's history in the API, the export ordered by zone then time) read the
time-first key by its (site_id, tick_time) prefix with zone_id checked in the index; the
measurements are in docs/bench/fleet_ingest.md (session 10).

Converted in place, in the migration's transaction: a constraint on a partitioned parent is every
partition's, so dropping it drops theirs and adding it builds each partition's index (the tables
are locked meanwhile: the daemon's writes wait and stay in its spool; 300,000 rows a table took
2.6-4.0 s up, 3.5-6.4 s down on the loaded 2-core VM). The downgrade restores
0006's layout (zone-first keys, ``ix_tr_site_time``). Every row is kept either way.

SQLite (the embedded default) keeps 0001's keys: nothing happens there.

Revision ID: 0007
Revises: 0006
"""
from typing import Sequence, Union

from alembic import op
from sqlalchemy import text

revision: str = "0007"
down_revision: Union[str, None] = "0006"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

# table -> its unique natural key's name (the same before and after)
KEYS = {"observations": "uq_obs_site_zone_time", "decisions": "uq_dec_site_zone_time",
        "transitions": "uq_tr_site_zone_time"}
TIME_FIRST = "site_id, tick_time, zone_id"
ZONE_FIRST = "site_id, zone_id, tick_time"  # 0001 to 0006
SITE_TIME_INDEX = ("ix_tr_site_time", "transitions", "site_id, tick_time")  # 0001 to 0006


def _rekey(conn, columns: str) -> None:
    for table, name in KEYS.items():
        conn.execute(text(f'ALTER TABLE "{table}" DROP CONSTRAINT "{name}"'))
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{name}" UNIQUE ({columns})'))


def upgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    conn.execute(text(f'DROP INDEX "{SITE_TIME_INDEX[0]}"'))
    _rekey(conn, TIME_FIRST)
    for table in KEYS:
        conn.execute(text(f'ANALYZE "{table}"'))


def downgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    _rekey(conn, ZONE_FIRST)
    name, table, columns = SITE_TIME_INDEX
    conn.execute(text(f'CREATE INDEX "{name}" ON "{table}" ({columns})'))
    for table in KEYS:
        conn.execute(text(f'ANALYZE "{table}"'))
