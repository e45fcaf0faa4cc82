"""The AHU store (migration 0005): ``ahu_observations`` / ``ahu_decisions`` partitioned by site then
month on a real PostgreSQL like 0004's tables (plain on SQLite), ``ahu_overrides``, and the AHU
context on ``transitions``. Upgrade and downgrade on a store with data keep every row; the write
path creates the AHU tables' partitions, ``db maintain`` and the site trigger cover them; the
spool keeps AHU rows and their write outcome through an outage."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from alembic import command
from sqlalchemy import text

from service.store import partitions
from service.store.db import Store, TickBatch, alembic_config
from service.store.models import AhuDecision, AhuObservation, Observation, Tick, Transition
from service.store.spool import UNCONFIRMED, Spool
from tests.test_fleet_store import AHU_COLUMNS, ZONE_TABLES, misfiled, snapshot, tick_batch

TICK = timedelta(minutes=9)
AHU_TABLES = ("ahu_observations", "ahu_decisions")


def with_ahus(batch: TickBatch, ahu_ids=("vav_1", "vav_2")) -> TickBatch:
    """The batch with one AHU observation and decision per AHU and the AHU context on its transitions."""
    sid, t = batch.tick["site_id"], batch.tick["tick_time"]
    batch.ahu_observations = [dict(site_id=sid, ahu_id=a, tick_time=t, sat_setpoint_c=12.8 + k, supply_air_temp_c=13.0 + k,
                                   mixed_air_temp_c=15.0, outdoor_air_temp_c=-3.0, fan_power_w=900.0,
                                   supply_airflow_cfm=4000.0, valid=k == 0, degraded_reason=None if k == 0 else "stale")
                              for k, a in enumerate(ahu_ids)]
    batch.ahu_decisions = [dict(site_id=sid, ahu_id=a, tick_time=t, controller="g36", source="rbc" if k == 0 else "hold",
                                proposed_sat_setpoint_c=14.0 if k == 0 else None, sat_setpoint_c=13.3 if k == 0 else None,
                                clamps=["sat_rate_limit"] if k == 0 else [], reason=None if k == 0 else "stale",
                                override_id=None, written=k == 0, write_error=None, outranked=False)
                           for k, a in enumerate(ahu_ids)]
    for tr in batch.transitions:
        tr.update(ahu_id=ahu_ids[0], ahu_sat_setpoint_c=12.8, ahu_supply_air_temp_c=13.0)
    return batch


def _rows(store: Store, table: str) -> list[dict]:
    """Every row (less 0005's transition columns), in id order."""
    with store.engine.connect() as c:
        return [{k: v for k, v in r._mapping.items() if k not in AHU_COLUMNS}
                for r in c.execute(text(f"SELECT * FROM {table} ORDER BY id"))]


@pytest.mark.postgres
def test_0005_on_postgres_keeps_every_row_up_and_down_and_partitions_the_ahu_tables(pg_url, example_site):
    cfg = alembic_config(pg_url)
    command.upgrade(cfg, "0004")
    store = Store(pg_url)  # today's code on the 0004 schema: zone rows only (no AHU table yet)
    sids = [store.ensure_site(example_site, controller="g36", name=n) for n in ("a", "b")]
    t0 = datetime(2026, 1, 31, 23, 42)
    for k in range(4):  # across a month boundary; site a with 250 zones a tick
        store.write_tick(tick_batch(sids[0], t0 + k * TICK, 250))
        store.write_tick(tick_batch(sids[1], t0 + k * TICK, 3))
    before = snapshot(store)
    assert {t: len(r) for t, r in before.items()} == {"ticks": 8, "observations": 1012, "decisions": 1012,
                                                      "transitions": 1012}

    store.upgrade("0005")  # (0006 changes the transitions' layout: tests/test_migration_0006.py)
    assert snapshot(store) == before  # every zone row, every value, every id
    with store.engine.connect() as c:
        kinds = {t: c.execute(text("SELECT relkind FROM pg_class WHERE relname = :t"), {"t": t}).scalar()
                 for t in AHU_TABLES}
        names = set(c.execute(text("SELECT relname FROM pg_class WHERE relkind IN ('r', 'p')")).scalars())
        # The rows stored before 0005 carry no AHU context (NULL), nothing invented.
        assert c.execute(text("SELECT count(*) FROM transitions WHERE ahu_id IS NOT NULL OR ahu_sat_setpoint_c "
                              "IS NOT NULL OR ahu_supply_air_temp_c IS NOT NULL")).scalar() == 0
        assert c.execute(text("SELECT count(*) FROM pg_partitioned_table WHERE partdefid <> 0")).scalar() == 0
        pk = c.execute(text("SELECT pg_get_constraintdef(oid) FROM pg_constraint WHERE conname = 'ahu_decisions_pkey'"))
        assert pk.scalar() == "PRIMARY KEY (id, site_id, tick_time)"
    assert kinds == {"ahu_observations": "p", "ahu_decisions": "p"}
    for t in AHU_TABLES:  # each stored site's partition and the months its ticks have, made by the migration
        assert {f"{t}_s{sids[0]}", f"{t}_s{sids[0]}_m202601", f"{t}_s{sids[0]}_m202602", f"{t}_s{sids[1]}_m202602"} <= names

    # Writes with AHU rows: a month with no partition yet is created on the write, nothing misfiled,
    # and a replayed tick duplicates nothing (COPY path and staging ON CONFLICT).
    later = datetime(2026, 3, 1, 0, 3)
    for sid in sids:
        store.write_tick(with_ahus(tick_batch(sid, later, 3)))
        store.write_tick(with_ahus(tick_batch(sid, later, 3)))
    tables = ZONE_TABLES + AHU_TABLES
    assert misfiled(store, tables) == []
    assert store.count(AhuObservation, sids[0]) == 2 and store.count(AhuDecision, sids[1]) == 2
    with store.sessions() as s:
        tr = s.query(Transition).filter(Transition.tick_time == later - TICK, Transition.site_id == sids[0]).all()
        assert {(r.ahu_id, r.ahu_sat_setpoint_c, r.ahu_supply_air_temp_c) for r in tr} == {("vav_1", 12.8, 13.0)}
        d = s.query(AhuDecision).filter(AhuDecision.ahu_id == "vav_1", AhuDecision.site_id == sids[0]).one()
        assert (d.source, d.clamps, d.written, d.sat_setpoint_c) == ("rbc", ["sat_rate_limit"], True, 13.3)
    after = snapshot(store)

    # Down to 0004: every zone row stays (the AHU columns and tables go); back up: the same again.
    command.downgrade(cfg, "0004")
    with store.engine.connect() as c:
        assert c.execute(text("SELECT to_regclass('ahu_observations') IS NULL AND to_regclass('ahu_overrides') "
                              "IS NULL")).scalar()
        cols = set(c.execute(text("SELECT column_name FROM information_schema.columns WHERE table_name = "
                                  "'transitions'")).scalars())
        # The site trigger is 0004's again (it names only the zone tables).
        assert "ahu_" not in c.execute(text("SELECT prosrc FROM pg_proc WHERE proname = "
                                            "'regula_drop_site_partitions'")).scalar()
    assert not cols & set(AHU_COLUMNS)
    assert snapshot(store) == after
    store.upgrade("0005")
    assert snapshot(store) == after
    store.close()


@pytest.mark.postgres
def test_ahu_partitions_follow_maintain_and_the_site_trigger(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade()
    a, b = (store.ensure_site(example_site, controller="g36", name=n) for n in ("a", "b"))
    this_month = partitions.month_start(datetime.utcnow())
    for k in range(3):  # three months of history with AHU rows
        t = datetime.combine(partitions.add_months(this_month, -k), datetime.min.time()) + timedelta(days=2)
        store.write_tick(with_ahus(tick_batch(a, t, 2)))
    store.write_tick(with_ahus(tick_batch(b, datetime.combine(this_month, datetime.min.time()), 2)))
    report = store.maintain(datetime.utcnow(), ahead_months=2, retention_months=2)
    ahead = partitions.add_months(this_month, 2)  # (this month and the next came with the site)
    for t in AHU_TABLES:
        assert partitions.month_partition(t, a, ahead) in report["created"]
    dropped = {(d["table"], d["rows"]) for d in report["dropped"] if d["site_id"] == a}
    assert ("ahu_observations", 2) in dropped and ("ahu_decisions", 2) in dropped
    assert store.count(AhuObservation, a) == 4 and store.count(Observation, a) == 4
    with store.engine.begin() as c:
        c.execute(text("DELETE FROM sites WHERE id = :s"), {"s": a})
    with store.engine.connect() as c:
        left = set(c.execute(text("SELECT relname FROM pg_class WHERE relname ~ :p"), {"p": rf"_s{a}(_|$)"}).scalars())
    assert left == set() and store.count(AhuObservation, b) == 2 and store.count(AhuDecision, a) == 0
    store.close()


def test_0005_on_sqlite_keeps_every_row_up_and_down(tmp_path, example_site):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    cfg = alembic_config(url)
    command.upgrade(cfg, "0004")
    store = Store(url)
    sid = store.ensure_site(example_site, controller="rbc")
    for k in range(3):
        store.write_tick(tick_batch(sid, datetime(2026, 3, 1) + k * TICK, 3))
    zone_rows = {t: _rows(store, t) for t in ZONE_TABLES}
    store.upgrade()
    assert not store.partitioned()
    store.write_tick(with_ahus(tick_batch(sid, datetime(2026, 3, 1) + 3 * TICK, 3)))
    store.write_tick(with_ahus(tick_batch(sid, datetime(2026, 3, 1) + 3 * TICK, 3)))  # idempotent
    assert store.count(AhuObservation, sid) == 2 and store.count(AhuDecision, sid) == 2
    assert store.count(Transition, sid) == 12
    with store.engine.connect() as c:
        assert c.execute(text("SELECT count(*) FROM transitions WHERE ahu_id = 'vav_1'")).scalar() == 3
    with_context = _rows(store, "transitions")
    command.downgrade(cfg, "0004")  # SQLite: transitions copied by batch mode, every row
    for t in ("ticks", "observations", "decisions"):
        assert _rows(store, t)[:len(zone_rows[t])] == zone_rows[t]
    assert _rows(store, "transitions") == with_context and with_context[:9] == zone_rows["transitions"]
    with store.engine.connect() as c:
        cols = {r[1] for r in c.execute(text("PRAGMA table_info(transitions)"))}
        assert not cols & set(AHU_COLUMNS)
        assert c.execute(text("SELECT count(*) FROM sqlite_master WHERE name LIKE 'ahu_%'")).scalar() == 0
    store.upgrade()
    assert store.count(Tick, sid) == 4 and store.count(Transition, sid) == 12
    store.close()


def test_spool_keeps_ahu_rows_and_their_write_outcome(tmp_path):
    spool = Spool(tmp_path / "spool.jsonl")
    t1, t2 = datetime(2026, 3, 1, 9), datetime(2026, 3, 1, 9, 9)
    b1, b2 = with_ahus(tick_batch(1, t1, 2)), with_ahus(tick_batch(1, t2, 2))
    spool.append_batch(b1)
    spool.confirm(t1, ["z0000", "z0001"], {}, ahu_written=[], ahu_failed={"vav_1": "outranked:operator at 8"})
    spool.append_batch(b2)  # the process stopped before this tick's BMS write returned
    got = spool.entries()
    assert [len(b.ahu_observations) for b in got] == [2, 2]
    assert got[0].ahu_observations[0]["tick_time"] == t1 and got[0].ahu_observations[1]["degraded_reason"] == "stale"
    d1 = {d["ahu_id"]: d for d in got[0].ahu_decisions}
    assert d1["vav_1"]["written"] is False and d1["vav_1"]["outranked"] is True
    assert d1["vav_1"]["write_error"] == "outranked:operator at 8"
    d2 = {d["ahu_id"]: d for d in got[1].ahu_decisions}
    # Nothing claims a SAT write that may not have happened; a held AHU wrote nothing anyway.
    assert d2["vav_1"]["written"] is False and d2["vav_1"]["write_error"] == UNCONFIRMED
    assert d2["vav_2"]["write_error"] is None
    assert got[1].transitions[0]["ahu_id"] == "vav_1"
    spool.close()


@pytest.mark.postgres
def test_a_store_outage_loses_no_ahu_row(pg_url, tmp_path, example_site, monkeypatch):
    """The daemon on the simulated office (three AHUs) with the store cut off mid-run: its AHU rows
    wait in the spool with the zones' and land exactly once when it returns."""
    import time

    from sqlalchemy import create_engine, func, select

    from service.store.models import Site
    from tests.test_fault_tolerance import iso_site, proxied, start_daemon

    proxy, url = proxied(pg_url)
    proxy.start()
    site = iso_site(example_site)
    d, _ = start_daemon(tmp_path, site, url, monkeypatch)
    try:
        assert all(d.tick_once() for _ in range(4))
        proxy.cut()
        for _ in range(5):  # control goes on; everything is spooled
            assert d.tick_once()
        assert d.metrics.spool_pending_ticks._value.get() == 5
        proxy.restore()
        time.sleep(0.4)  # past the store's fail-fast back-off
        assert d.tick_once() and d.spool.size_bytes() == 0
    finally:
        d.stop()
        proxy.close()
    eng = create_engine(pg_url)
    with eng.connect() as c:
        sid = c.scalar(select(Site.id).where(Site.name == site.site.name))
        n_ticks = c.scalar(select(func.count()).select_from(Tick).where(Tick.site_id == sid))
        obs = c.execute(select(AhuObservation.tick_time, AhuObservation.ahu_id).where(AhuObservation.site_id == sid)).all()
        dec = c.execute(select(AhuDecision.source, AhuDecision.write_error).where(AhuDecision.site_id == sid)).all()
        ctx = c.scalar(select(func.count()).select_from(Transition).where(Transition.site_id == sid,
                                                                          Transition.ahu_id.is_not(None)))
    eng.dispose()
    assert n_ticks == 10 and len(obs) == len(set(obs)) == 30 and len(dec) == 30
    # The site's rule is G36 (it declares AHUs): it decides every AHU's supply air (source "rbc").
    assert {s for s, _ in dec} == {"rbc"} and {e for _, e in dec} == {None}
    assert ctx == 9 * 15  # every zone's transition carries its AHU
