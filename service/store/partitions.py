"""PostgreSQL partitions of the time-series tables (migrations 0004, 0005): by site, then by month.

Each table ``T`` of ``TIME_SERIES_TABLES`` is ``PARTITION BY LIST (site_id)``; each site's partition
``T_s<site>`` is ``PARTITION BY RANGE (tick_time)`` into months ``T_s<site>_m<YYYYMM>``. There is no
default partition on purpose: a row whose (site, month) has no partition is refused by PostgreSQL
("no partition of relation ... found for row"), never filed somewhere else. The store creates a
tick's partitions before it writes them (``ensure_partitions``); ``regula db maintain`` creates the
coming months for every site and drops whole months older than the retention.

Why site, then month: every query the daemon, the API and the export make names one site (and
mostly a time range), so the planner prunes to that site's months; retention drops whole months
(no DELETE, no bloat); one site's backfill or replay locks only its own partitions.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import date, datetime
from typing import Iterable

from sqlalchemy import Connection, text

TIME_SERIES_TABLES = ("ticks", "observations", "decisions", "transitions", "ahu_observations", "ahu_decisions")
# Serializes partition DDL across processes (two daemons, a daemon and `db maintain`).
_DDL_LOCK_KEY = 0x7265_6775_6C61  # "regula"
_MONTH_RE = re.compile(r"^(?P<table>[a-z_]+)_s(?P<site>\d+)_m(?P<year>\d{4})(?P<month>\d{2})$")


class PartitionError(RuntimeError):
    """A partition could not be created or found (clear message, nothing written)."""


def month_start(t: datetime | date) -> date:
    return date(t.year, t.month, 1)


def add_months(d: date, n: int) -> date:
    k = d.year * 12 + (d.month - 1) + n
    return date(k // 12, k % 12 + 1, 1)


def site_partition(table: str, site_id: int) -> str:
    return f"{table}_s{int(site_id)}"


def month_partition(table: str, site_id: int, month: date) -> str:
    return f"{table}_s{int(site_id)}_m{month.year:04d}{month.month:02d}"


def is_partitioned(conn: Connection) -> bool:
    """Whether the store's time-series tables are partitioned (PostgreSQL at revision >= 0004)."""
    if conn.dialect.name != "postgresql":
        return False
    return bool(conn.execute(text(
        "SELECT EXISTS (SELECT 1 FROM pg_partitioned_table p JOIN pg_class c ON c.oid = p.partrelid "
        "WHERE c.relname = 'observations' AND c.relnamespace = current_schema()::regnamespace)")).scalar())


def _exists(conn: Connection, name: str) -> bool:
    return conn.execute(text("SELECT to_regclass(:n) IS NOT NULL"), {"n": name}).scalar()


def ensure_partitions(conn: Connection, site_id: int, months: Iterable[date]) -> list[str]:
    """Create (if missing) the site's partitions and the given months' partitions of every
    time-series table, inside ``conn``'s transaction. Returns the names created."""
    months = sorted({month_start(m) for m in months})
    site_id = int(site_id)
    wanted = [site_partition(t, site_id) for t in TIME_SERIES_TABLES]
    wanted += [month_partition(t, site_id, m) for t in TIME_SERIES_TABLES for m in months]
    if all(_exists(conn, n) for n in wanted):
        return []
    # A table of a later migration than the store's (0005's AHU tables at revision 0004) has no
    # partitions to make; the zone tables' are made all the same.
    tables = [t for t in TIME_SERIES_TABLES if _exists(conn, t)]
    if not conn.execute(text("SELECT EXISTS (SELECT 1 FROM sites WHERE id = :s)"), {"s": site_id}).scalar():
        raise PartitionError(f"no site with id {site_id} in the store: no partition is created for it")
    conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _DDL_LOCK_KEY})
    created = []
    for table in tables:
        parent = site_partition(table, site_id)
        if not _exists(conn, parent):
            conn.execute(text(f'CREATE TABLE "{parent}" PARTITION OF "{table}" FOR VALUES IN ({site_id}) '
                              f"PARTITION BY RANGE (tick_time)"))
            created.append(parent)
        for m in months:
            name = month_partition(table, site_id, m)
            if not _exists(conn, name):
                conn.execute(text(f"CREATE TABLE \"{name}\" PARTITION OF \"{parent}\" "
                                  f"FOR VALUES FROM ('{m.isoformat()}') TO ('{add_months(m, 1).isoformat()}')"))
                created.append(name)
    return created


@dataclass(frozen=True)
class MonthPartition:
    table: str
    site_id: int
    month: date
    name: str


def month_partitions(conn: Connection) -> list[MonthPartition]:
    """Every month partition of the time-series tables, from the catalog."""
    rows = conn.execute(text(
        "SELECT c.relname FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid "
        "JOIN pg_class p ON p.oid = i.inhparent JOIN pg_inherits i2 ON i2.inhrelid = p.oid "
        "JOIN pg_class r ON r.oid = i2.inhparent WHERE r.relname = ANY(:tables) "
        "AND r.relnamespace = current_schema()::regnamespace ORDER BY c.relname"),
        {"tables": list(TIME_SERIES_TABLES)}).scalars()
    out = []
    for name in rows:
        m = _MONTH_RE.match(name)
        if m and m["table"] in TIME_SERIES_TABLES:
            out.append(MonthPartition(m["table"], int(m["site"]), date(int(m["year"]), int(m["month"]), 1), name))
    return out


def maintain(conn: Connection, now: datetime, ahead_months: int, retention_months: int) -> dict:
    """Create this month and ``ahead_months`` more for every site; with ``retention_months`` > 0,
    drop month partitions that end before the first of (this month - retention_months + 1).
    Returns what it created and dropped (with the rows dropped)."""
    if ahead_months < 0 or retention_months < 0:
        raise PartitionError("ahead and retention months must be >= 0")
    this_month = month_start(now)
    months = [add_months(this_month, k) for k in range(ahead_months + 1)]
    created = []
    for (site_id,) in conn.execute(text("SELECT id FROM sites ORDER BY id")):
        created += ensure_partitions(conn, site_id, months)
    dropped = []
    cutoff = None
    if retention_months > 0:
        cutoff = add_months(this_month, -(retention_months - 1))  # keep the current month and N-1 before
        conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _DDL_LOCK_KEY})
        for part in month_partitions(conn):
            if part.month < cutoff:
                rows = conn.execute(text(f'SELECT count(*) FROM "{part.name}"')).scalar()
                conn.execute(text(f'DROP TABLE "{part.name}"'))
                dropped.append({"partition": part.name, "table": part.table, "site_id": part.site_id,
                                "month": part.month.isoformat()[:7], "rows": int(rows)})
    return {"created": created, "dropped": dropped,
            "kept_from": cutoff.isoformat() if cutoff else None, "months_ahead": [m.isoformat()[:7] for m in months]}
