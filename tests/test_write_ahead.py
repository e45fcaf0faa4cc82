"""The daemon's store write begun ahead of the BMS write (Store.begin_tick, SpoolPersister) stores
exactly the rows the one-shot write (Store.write_tick) stores: the same loop on the same readings,
one site through each path, compared row for row; and the loop's column rows write what the same
rows as dicts write."""

from __future__ import annotations

from datetime import datetime

import pytest
from sqlalchemy import text

from bench.synthetic import SyntheticBuilding, synthetic_site
from policies.comfort import IsoPmvComfort
from service.loop import ControlLoop
from service.metrics import Metrics
from service.store.columns import ColumnRows
from service.store.db import Store, TickBatch
from service.store.persist import DirectPersister, SpoolPersister
from service.store.spool import Spool

pytestmark = pytest.mark.postgres

N_ZONES = 300
TICKS = 4
TABLES = ("ticks", "observations", "decisions", "transitions")
SKIP = {"id", "site_id", "started_at", "duration_s"}  # per site or per run, not per behaviour


class _DictRows:
    """A persister writing each tick from plain row dicts (copies of the loop's column rows)."""

    def __init__(self, store: Store):
        self.store = store

    def begin(self, batch):
        pass

    def confirm(self, *a, **k):
        pass

    def commit(self, batch):
        self.store.write_tick(TickBatch(tick=dict(batch.tick), observations=[dict(r) for r in batch.observations],
                                        decisions=[dict(r) for r in batch.decisions],
                                        transitions=[dict(r) for r in batch.transitions]))


def run(store: Store, name: str, persister_for, tmp_path) -> int:
    site = synthetic_site(N_ZONES, name=name)
    sid = store.ensure_site(site, controller="auto", now=datetime(2017, 1, 2))
    metrics = Metrics()
    loop = ControlLoop(site, SyntheticBuilding(site, seed=4), store, site_id=sid, comfort=IsoPmvComfort(),
                       controller="auto", persister=persister_for(sid, metrics), metrics=metrics)
    for _ in range(TICKS):
        loop.tick()
    return sid


def rows(store: Store, sid: int) -> dict[str, list[dict]]:
    out = {}
    with store.engine.connect() as c:
        for t in TABLES:
            order = "tick_time" if t == "ticks" else "tick_time, zone_id"
            out[t] = [{k: v for k, v in r._mapping.items() if k not in SKIP}
                      for r in c.execute(text(f"SELECT * FROM {t} WHERE site_id = :s ORDER BY {order}"), {"s": sid})]
    return out


def test_the_write_ahead_stores_what_write_tick_stores(pg_url, tmp_path):
    store = Store(pg_url)
    store.upgrade()
    spooled = Spool(tmp_path / "spool.jsonl")
    ahead = run(store, "ahead", lambda sid, m: SpoolPersister(store, spooled, m, lambda: sid), tmp_path)
    direct = run(store, "direct", lambda sid, m: DirectPersister(store, m), tmp_path)
    dicts = run(store, "dicts", lambda sid, m: _DictRows(store), tmp_path)
    got, want, from_dicts = rows(store, ahead), rows(store, direct), rows(store, dicts)
    assert [len(got[t]) for t in TABLES] == [TICKS, TICKS * N_ZONES, TICKS * N_ZONES, (TICKS - 1) * N_ZONES]
    for t in TABLES:
        assert got[t] == want[t], t
        assert from_dicts[t] == want[t], t
    assert spooled.size_bytes() == 0  # every tick went through the usual (write-ahead) case
    spooled.close()
    store.close()


def test_column_rows_are_what_the_loop_persists():
    site = synthetic_site(20)
    batches = []

    class Capture:
        def begin(self, b):
            batches.append(b)

        def confirm(self, *a, **k):
            pass

        def commit(self, b):
            pass

    loop = ControlLoop(site, SyntheticBuilding(site), None, site_id=1, comfort=IsoPmvComfort(), controller="auto",
                       persister=Capture())
    loop.tick()
    loop.tick()
    b = batches[-1]
    tables = (b.observations, b.decisions, b.transitions)
    assert all(isinstance(r, ColumnRows) and r.columns is not None for r in tables)
    assert len(b.observations) == len(b.decisions) == len(b.transitions) == 20


def test_a_kept_connection_the_server_dropped_between_ticks_costs_nothing(pg_url, tmp_path):
    """The write-ahead keeps its connection from tick to tick; a server that ended it meanwhile (a
    restart, an idle timeout) is met as the pool's ping would meet it: the tick is written on a
    fresh connection, nothing spooled, nothing lost."""
    store = Store(pg_url)
    store.upgrade()
    site = synthetic_site(N_ZONES, name="dropped")
    sid = store.ensure_site(site, controller="auto", now=datetime(2017, 1, 2))
    spool = Spool(tmp_path / "spool.jsonl")
    metrics = Metrics()
    persister = SpoolPersister(store, spool, metrics, lambda: sid)
    loop = ControlLoop(site, SyntheticBuilding(site, seed=4), store, site_id=sid, comfort=IsoPmvComfort(),
                       controller="auto", persister=persister, metrics=metrics)
    loop.tick()
    loop.tick()
    kept = store._writer.connection.driver_connection
    with store.engine.connect() as c:
        c.execute(text("SELECT pg_terminate_backend(:p)"), {"p": kept.info.backend_pid})
    loop.tick()
    loop.tick()
    assert persister.store_ok and spool.size_bytes() == 0
    got = rows(store, sid)
    assert [len(got[t]) for t in TABLES] == [TICKS, TICKS * N_ZONES, TICKS * N_ZONES, (TICKS - 1) * N_ZONES]
    spool.close()
    store.close()
