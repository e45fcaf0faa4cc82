"""Exactly-once storage through the bulk COPY path (#16 item 6) on a real PostgreSQL: a 600-zone
tick whose connection is reset in the middle of the observations' COPY (a real TCP cut, through a
loopback proxy) is kept by the daemon's spool and written again when the store is back: every row
once, none lost; a tick whose commit landed but is replayed, and a tick of which part is already
stored, end the same way (COPY -> staging -> INSERT ... ON CONFLICT DO NOTHING)."""

from __future__ import annotations

import time
from datetime import datetime, timedelta

import pytest
from sqlalchemy import text

import service.store.db as db
from service.metrics import Metrics
from service.store.persist import SpoolPersister
from service.store.spool import Spool
from service.store.db import Store, TickBatch
from service.store.models import Decision, Observation, Tick, Transition
from tests.faults import TcpProxy

pytestmark = pytest.mark.postgres
N_ZONES = 600  # well above COPY_THRESHOLD_ROWS: every table of the tick is a bulk COPY
T0 = datetime(2026, 6, 1, 8, 0)
TICK = timedelta(minutes=9)


def loop_batches(n_zones: int, ticks: int, site_id: int) -> list[TickBatch]:
    from bench.fleet_ingest import site_batches, template_rows

    return site_batches(template_rows(n_zones, seed=1), site_id, n_zones, ticks)


def stored(store: Store, site_id: int) -> dict[str, list[tuple]]:
    """Every stored natural key, with duplicates if there were any."""
    with store.engine.connect() as c:
        out = {"ticks": list(c.execute(text("SELECT tick_time FROM ticks WHERE site_id = :s"), {"s": site_id}))}
        for t in ("observations", "decisions", "transitions"):
            out[t] = list(c.execute(text(f"SELECT zone_id, tick_time FROM {t} WHERE site_id = :s"), {"s": site_id}))
    return out


def expected(batches: list[TickBatch]) -> dict[str, list[tuple]]:
    return {"ticks": [(b.tick["tick_time"],) for b in batches],
            "observations": [(r["zone_id"], r["tick_time"]) for b in batches for r in b.observations],
            "decisions": [(r["zone_id"], r["tick_time"]) for b in batches for r in b.decisions],
            "transitions": [(r["zone_id"], r["tick_time"]) for b in batches for r in b.transitions]}


def same_keys(a: dict, b: dict) -> bool:
    return all(sorted(map(tuple, a[t])) == sorted(map(tuple, b[t])) for t in a)


def test_a_bulk_copy_cut_mid_stream_is_retried_from_the_spool_exactly_once(pg_url, example_site, tmp_path,
                                                                           monkeypatch):
    monkeypatch.setattr(db, "UNAVAILABLE_BACKOFF_S", 0.2)
    proxy = TcpProxy("127.0.0.1", 5432)
    proxy.start()
    url = pg_url.replace("127.0.0.1:5432", f"127.0.0.1:{proxy.port}")
    store = Store(url)
    store.upgrade()
    sid = store.ensure_site(example_site, controller="auto", name="big")
    batches = loop_batches(N_ZONES, 3, sid)
    spool = Spool(tmp_path / "spool" / "ticks.jsonl")
    persister = SpoolPersister(store, spool, Metrics(), lambda: sid)

    persister.begin(batches[0])
    persister.commit(batches[0])
    assert persister.store_ok and spool.size_bytes() == 0

    # Tick 2: the connection is reset after half of the observations went down the COPY.
    real_send, cuts = db._send_copy, []

    # The server is cut off midway through the observations' COPY stream (half its data sent).
    def send_cut_midway(cur, target, names, payload):
        if target != Observation.__table__.name or cuts:
            return real_send(cur, target, names, payload)
        with cur.copy(f'COPY "{target}" ({names}) FROM STDIN (FORMAT BINARY)') as copy:
            half = len(payload) // 2
            copy.write(payload[:half])
            cuts.append(half)
            proxy.cut()
            copy.write(payload[half:])

    monkeypatch.setattr(db, "_send_copy", send_cut_midway)
    persister.begin(batches[1])
    persister.commit(batches[1])
    assert len(cuts) == 1
    assert not persister.store_ok and spool.pending_ticks() == 1  # kept in the spool
    monkeypatch.setattr(db, "_send_copy", real_send)
    proxy.restore()
    time.sleep(0.3)  # past the fail-fast back-off
    with Store(pg_url).engine.connect() as c:  # nothing of the cut tick was committed
        assert c.execute(text("SELECT count(*) FROM observations WHERE tick_time = :t"),
                         {"t": batches[1].tick["tick_time"]}).scalar() == 0

    # Tick 3 drains the spool: tick 2 again, then tick 3.
    persister.begin(batches[2])
    persister.commit(batches[2])
    assert persister.store_ok and spool.size_bytes() == 0
    assert same_keys(stored(store, sid), expected(batches))
    assert store.count(Observation, sid) == store.count(Decision, sid) == store.count(Transition, sid) == 3 * N_ZONES
    spool.close()
    store.close()
    proxy.close()


def test_a_replayed_or_partly_stored_bulk_tick_stores_each_row_once(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade()
    sid = store.ensure_site(example_site, controller="auto", name="big")
    b0, b1 = loop_batches(N_ZONES, 2, sid)
    store.write_tick(b0)
    store.write_tick(b0)  # the commit landed but its ack was lost: the spool replays it
    # Part of the next tick is there already (another writer's, or an earlier partial replay).
    part = TickBatch(tick=b1.tick, observations=b1.observations[: N_ZONES // 3],
                     decisions=b1.decisions[N_ZONES // 2:], transitions=b1.transitions[:1])
    store.write_tick(part)
    store.write_tick(b1)
    store.write_tick(b1)
    assert same_keys(stored(store, sid), expected([b0, b1]))
    assert store.count(Tick, sid) == 2
    with store.engine.connect() as c:
        temps = c.execute(text("SELECT zone_id, zone_air_temp_c FROM observations WHERE tick_time = :t"),
                          {"t": b1.tick["tick_time"]}).all()
    want = {r["zone_id"]: r["zone_air_temp_c"] for r in b1.observations}
    assert {z: v for z, v in temps} == pytest.approx(want)
    store.close()
