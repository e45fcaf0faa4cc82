"""time-first natural key for transitions on PostgreSQL: (site_id, tick_time, zone_id); no ix_tr_site_time

Fleet ingest (#16 item 2): session 8's perf profile of the backends found btree inserts ~55 % of a
transition row's server CPU. Each tick writes one row per zone at a single tick time, and the unique
natural key of ``transitions`` was (site_id, zone_id, tick_time): a tick's rows went to one place
per zone in the index, n_zones leaf pages touched per tick, each split in turn as its zone's history
grows; and every row also went into ``ix_tr_site_time`` (site_id, tick_time). Keyed (site_id,
tick_time, zone_id), a tick's rows are one run at the end of the index (ticks come in time order):
they append to the rightmost leaf pages, and the key's prefix is ix_tr_site_time (the retrain
window's min/max of tick_time per site reads it), so that index goes: one index a row, appended.

Only ``transitions``: ``observations`` and ``decisions`` keep their zone-first keys, because the
API reads them by zone (a zone's history, a zone's decision page). Measured with all three
time-first (docs/bench/fleet_ingest.md, session 10): those reads went from 1-3 ms to 5-30 ms at 500
zones, one of them to a sequential scan growing with the history; a second, zone-first index to
serve them cost +3.4 us a row, most of what the reorder saved on those two tables. Nothing reads
transitions by zone but the export, which sorts either way.

The constraint keeps its name (it names the key's columns, not their order) and its column set,
which is what ON CONFLICT (site_id, zone_id, tick_time) infers the arbiter index from: the store's
replay path (staging table, INSERT ... ON CONFLICT DO NOTHING) is unchanged.

Converted in place, in the migration's transaction: a constraint on a partitioned parent is every
partition's, so dropping it drops theirs and adding it builds each partition's index (the table is
locked meanwhile: the daemon's writes wait and stay in its spool; 300,000 rows a table took
about 1-1.5 s a table up and down on the loaded 2-core VM, measured with all three tables). The
downgrade restores 0006's layout (zone-first key, ``ix_tr_site_time``). Every row is kept either way.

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

# table -> its unique natural key's name (the same before and after): transitions only (see above)
KEYS = {"transitions": "uq_tr_site_zone_time"}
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
