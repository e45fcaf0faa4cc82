"""Migration 0007 (a time-first natural key for transitions) on a real PostgreSQL, on a store with
data: the unique key of transitions becomes (site_id, tick_time, zone_id) on the parent and every
partition (those made later too), ix_tr_site_time goes, observations and decisions keep their
zone-first keys (the API reads them by zone), every row is kept; the
write path's ON CONFLICT (site_id, zone_id, tick_time) still finds its arbiter (the replay of a
tick duplicates nothing, a duplicate is still refused); the downgrade restores 0006's layout;
SQLite keeps 0001's keys."""

from __future__ import annotations

from datetime import datetime

import pytest
from alembic import command
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from service.store.db import Store, alembic_config
from service.store.models import Decision, Observation, Transition
from tests.test_fleet_store import TICK, misfiled, snapshot, tick_batch

KEYED = ("observations", "decisions", "transitions")
TIME_FIRST = ("site_id", "tick_time", "zone_id")
ZONE_FIRST = ("site_id", "zone_id", "tick_time")


def _indexes(store: Store) -> dict[str, dict[tuple[str, ...], bool]]:
    """Relation (each keyed table and every partition of it) -> {index columns: unique}."""
    with store.engine.connect() as c:
        rows = c.execute(text(
            "SELECT r.relname, i.indisunique, array_agg(a.attname ORDER BY k.ord) "
            "FROM pg_index i JOIN pg_class r ON r.oid = i.indrelid "
            "CROSS JOIN LATERAL unnest(i.indkey) WITH ORDINALITY AS k(attnum, ord) "
            "JOIN pg_attribute a ON a.attrelid = r.oid AND a.attnum = k.attnum "
            "WHERE r.relname ~ '^(observations|decisions|transitions)(_s[0-9]+(_m[0-9]{6})?)?$' "
            "GROUP BY r.relname, i.indexrelid, i.indisunique")).all()
    out: dict[str, dict[tuple[str, ...], bool]] = {}
    for rel, unique, cols in rows:
        out.setdefault(rel, {})[tuple(cols)] = unique
    return out


def _assert_keys(store: Store, key: tuple[str, ...], site_time_index: bool) -> None:
    """``key``: the transitions' natural key (observations and decisions keep the zone-first one)."""
    indexes = _indexes(store)
    assert {t for t in KEYED} <= indexes.keys()
    for rel, idx in indexes.items():
        natural = {cols for cols, unique in idx.items() if unique and "zone_id" in cols}
        assert natural == {key if rel.startswith("transitions") else ZONE_FIRST}, (rel, idx)
        assert (("site_id", "tick_time") in idx) == (site_time_index and rel.startswith("transitions")), (rel, idx)
        if rel.startswith("decisions"):  # the API pages decisions by id: their key stays
            assert idx.get(("id", "site_id", "tick_time")) is True, (rel, idx)


def _insert_copy_of_first(store: Store, table: str, on_conflict: bool) -> int:
    """INSERT a copy of the table's first row (as the staging path's INSERT ... SELECT does): the rows it added."""
    with store.engine.connect() as c:
        cols = ", ".join(f'"{n}"' for n in c.execute(text(
            "SELECT attname FROM pg_attribute WHERE attrelid = CAST(:t AS regclass) AND attnum > 0 "
            "AND NOT attisdropped AND attname <> 'id' ORDER BY attnum"), {"t": table}).scalars())
    conflict = " ON CONFLICT (site_id, zone_id, tick_time) DO NOTHING" if on_conflict else ""
    with store.engine.begin() as c:
        return c.execute(text(f'INSERT INTO "{table}" ({cols}) SELECT {cols} FROM "{table}" ORDER BY id LIMIT 1'
                              + conflict)).rowcount


@pytest.mark.postgres
def test_0007_rekeys_a_store_with_data_in_place_and_back(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade("0006")
    sids = [store.ensure_site(example_site, controller="rbc", name=n) for n in ("a", "b")]
    t0 = datetime(2026, 1, 31, 23, 40)  # across a month boundary; site a with 250 zones a tick
    for k in range(4):
        store.write_tick(tick_batch(sids[0], t0 + k * TICK, 250))
        store.write_tick(tick_batch(sids[1], t0 + k * TICK, 3))
    before = snapshot(store)
    assert {t: len(r) for t, r in before.items()} == {"ticks": 8, **{t: 4 * 253 for t in KEYED}}
    _assert_keys(store, ZONE_FIRST, site_time_index=True)

    store.upgrade()
    with store.engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0007"
    _assert_keys(store, TIME_FIRST, site_time_index=False)
    assert snapshot(store) == before  # every row, every value, every id
    # ON CONFLICT infers the arbiter from the column set, in any order: a replayed tick (COPY
    # refused -> staging -> INSERT ... ON CONFLICT (site_id, zone_id, tick_time)) adds nothing ...
    store.write_tick(tick_batch(sids[0], t0 + 2 * TICK, 250))
    store.write_tick(tick_batch(sids[1], t0 + 2 * TICK, 3))
    assert snapshot(store) == before
    for table in KEYED:
        assert _insert_copy_of_first(store, table, on_conflict=True) == 0
        order = r"site_id, tick_time, zone_id" if table == "transitions" else r"site_id, zone_id, tick_time"
        with pytest.raises(IntegrityError, match=rf"Key \({order}\)"):  # ... a duplicate is refused
            _insert_copy_of_first(store, table, on_conflict=False)
    # New ticks, one in a month whose partitions are made now: they get the time-first key too.
    store.write_tick(tick_batch(sids[0], t0 + 4 * TICK, 250))
    store.write_tick(tick_batch(sids[1], datetime(2026, 4, 1, 0, 3), 3))
    assert store.count(Observation, sids[1]) == store.count(Decision, sids[1]) == store.count(Transition, sids[1]) == 15
    assert misfiled(store) == []
    assert "observations_s%d_m202604" % sids[1] in _indexes(store)
    _assert_keys(store, TIME_FIRST, site_time_index=False)
    after = snapshot(store)

    command.downgrade(alembic_config(pg_url), "0006")
    _assert_keys(store, ZONE_FIRST, site_time_index=True)
    assert snapshot(store) == after
    store.write_tick(tick_batch(sids[0], t0 + 4 * TICK, 250))  # the replay on 0006's keys
    assert snapshot(store) == after
    store.upgrade()
    _assert_keys(store, TIME_FIRST, site_time_index=False)
    assert snapshot(store) == after
    store.close()


def test_0007_leaves_sqlite_keys(tmp_path, example_site):
    store = Store(f"sqlite:///{tmp_path / 'r.db'}")
    store.upgrade()
    sid = store.ensure_site(example_site, controller="rbc")
    batch = tick_batch(sid, datetime(2026, 3, 1), 3)
    store.write_tick(batch)
    store.write_tick(batch)  # the replay: ON CONFLICT on SQLite's keys
    assert store.count(Observation, sid) == store.count(Transition, sid) == 3
    with store.engine.connect() as c:
        for table in KEYED:
            unique = [r[1] for r in c.execute(text(f'PRAGMA index_list("{table}")')) if r[2]]
            keys = {tuple(r[2] for r in c.execute(text(f'PRAGMA index_info("{i}")'))) for i in unique}
            assert ZONE_FIRST in keys and TIME_FIRST not in keys, (table, keys)
        assert c.execute(text("SELECT count(*) FROM sqlite_master WHERE type = 'index' AND name = 'ix_tr_site_time'"
                              )).scalar() == 1
    store.close()

