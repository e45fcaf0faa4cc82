"""The fleet store (migration 0004): the time-series tables partitioned by site, then month, on a
real PostgreSQL. The migration converts a store with data in place (every row equal, ids kept) and
back; writes create the partitions they need and no row is ever misfiled; unique keys and every
ON CONFLICT the store uses keep holding (small INSERT path and bulk COPY path); `regula db
maintain` creates months ahead and drops expired ones, saying what it dropped; and the queries the
daemon, the API and the export make prune to one site's partitions (EXPLAIN)."""

from __future__ import annotations

import json
import re
from datetime import datetime, timedelta
from types import SimpleNamespace

import pytest
from alembic import command
from sqlalchemy import event, text
from typer.testing import CliRunner

from policies.features import STATE_DIM
from service.store import partitions
from service.store.db import COPY_THRESHOLD_ROWS, Store, StoreError, TickBatch, alembic_config
from service.store.models import Decision, Observation, Tick, Transition

pytestmark = pytest.mark.postgres
TABLES = partitions.TIME_SERIES_TABLES
# The tables 0004 partitioned (the AHU tables came with 0005); at revision 0003 only these exist.
ZONE_TABLES = ("ticks", "observations", "decisions", "transitions")
# Columns 0005 added (NULL for rows stored before it): left out where rows from before and after are compared.
AHU_COLUMNS = ("ahu_id", "ahu_sat_setpoint_c", "ahu_supply_air_temp_c")
TICK = timedelta(minutes=9)


def tick_batch(site_id: int, t: datetime, n_zones: int) -> TickBatch:
    zones = [f"z{k:04d}" for k in range(n_zones)]
    return TickBatch(
        tick=dict(site_id=site_id, tick_time=t, seq=0, started_at=t, duration_s=0.01, outcome="ok",
                  zones_ok=n_zones, zones_degraded=0, outdoor_air_temp_c=1.0, hvac_electricity_kwh=1.0,
                  hvac_gas_kwh=0.5),
        observations=[dict(site_id=site_id, zone_id=z, tick_time=t, zone_air_temp_c=21.0 + k * 1e-3, valid=True)
                      for k, z in enumerate(zones)],
        decisions=[dict(site_id=site_id, zone_id=z, tick_time=t, source="rbc", temp_setpoint_c=22.5, clamps=[],
                        written=True) for z in zones],
        transitions=[dict(site_id=site_id, zone_id=z, tick_time=t - TICK, next_tick_time=t, state=[float(k)] * STATE_DIM,
                          action=[0.0, 0.0, 0.0], action_raw=[22.5, 3.0, 100.0], reward=-1.0, next_state=[2.0] * STATE_DIM,
                          done=False, source="rbc", policy_version=None) for k, z in enumerate(zones)],
    )


def snapshot(store: Store, tables=ZONE_TABLES) -> dict[str, list[str]]:
    """Every row of the zone time-series tables, as JSON text, in id order (less 0005's columns)."""
    drop = "".join(f" - '{c}'" for c in AHU_COLUMNS)
    with store.engine.connect() as c:
        return {t: list(c.execute(text(f"SELECT (row_to_json(r)::jsonb{drop})::text FROM {t} r ORDER BY id")).scalars())
                for t in tables}


def relkinds(store: Store, tables=ZONE_TABLES) -> dict[str, str]:
    with store.engine.connect() as c:
        return {t: c.execute(text("SELECT relkind FROM pg_class WHERE relname = :t"), {"t": t}).scalar()
                for t in tables}


def misfiled(store: Store, tables=ZONE_TABLES) -> list:
    """Rows whose partition is not the one of their own site and month."""
    bad = []
    with store.engine.connect() as c:
        for t in tables:
            for part, sid, tt in c.execute(text(f"SELECT tableoid::regclass::text, site_id, tick_time FROM {t}")):
                if part != partitions.month_partition(t, sid, partitions.month_start(tt)):
                    bad.append((t, part, sid, tt))
    return bad


def _sites(store: Store, example_site, names) -> list[int]:
    return [store.ensure_site(example_site, controller="rbc", name=n) for n in names]


def test_migration_partitions_a_store_with_data_in_place_and_back(pg_url, example_site):
    store = Store(pg_url)
    cfg = alembic_config(pg_url)
    command.upgrade(cfg, "0003")
    sids = _sites(store, example_site, ["a", "b", "c"])
    # Three sites across a month boundary; site a with big ticks (the COPY path), b and c small.
    t0 = datetime(2026, 1, 31, 23, 30)
    for k in range(6):
        store.write_tick(tick_batch(sids[0], t0 + k * TICK, 250))
        store.write_tick(tick_batch(sids[1], t0 + k * TICK, 3))
    store.write_tick(tick_batch(sids[2], datetime(2025, 12, 15), 2))
    before = snapshot(store)
    counts = {t: len(rows) for t, rows in before.items()}
    assert counts == {"ticks": 13, "observations": 6 * 253 + 2, "decisions": 6 * 253 + 2, "transitions": 6 * 253 + 2}
    assert set(relkinds(store).values()) == {"r"}

    store.upgrade("0005")  # the layout 0004-0005 made (0006's is tests/test_migration_0006.py's)
    assert set(relkinds(store, TABLES).values()) == {"p"}
    assert snapshot(store) == before  # every row, every value, every id
    assert misfiled(store) == []
    with store.engine.connect() as c:
        names = set(c.execute(text("SELECT relname FROM pg_class WHERE relkind IN ('r', 'p')")).scalars())
        # No default partition at any level: a row without its partition is refused, never misfiled.
        assert c.execute(text("SELECT count(*) FROM pg_partitioned_table WHERE partdefid <> 0")).scalar() == 0
    for t in TABLES:  # 0005 gave the AHU tables the months the sites' ticks have
        assert {f"{t}_s{sids[0]}_m202601", f"{t}_s{sids[0]}_m202602", f"{t}_s{sids[2]}_m202512"} <= names
        assert f"{t}__plain" not in names

    # The unique natural keys hold on both write paths: a replayed tick duplicates nothing.
    store.write_tick(tick_batch(sids[0], t0 + 3 * TICK, 250))  # COPY path, rows already there
    store.write_tick(tick_batch(sids[1], t0 + 3 * TICK, 3))  # INSERT ... ON CONFLICT path
    assert snapshot(store) == before
    # New rows continue the old id sequences (now bigint).
    store.write_tick(tick_batch(sids[0], t0 + 6 * TICK, 250))
    with store.engine.connect() as c:
        assert c.execute(text("SELECT data_type FROM information_schema.columns WHERE table_name = 'observations' "
                              "AND column_name = 'id'")).scalar() == "bigint"
        new_ids = list(c.execute(text("SELECT id FROM observations WHERE tick_time = :t"), {"t": t0 + 6 * TICK}).scalars())
    assert min(new_ids) > max(json.loads(r)["id"] for r in before["observations"])
    after = snapshot(store)

    command.downgrade(cfg, "0003")
    assert set(relkinds(store).values()) == {"r"}
    assert snapshot(store) == after
    store.upgrade("0005")
    assert snapshot(store) == after
    store.close()


def test_sqlite_is_untouched_by_the_partition_migration(tmp_path, example_site):
    store = Store(f"sqlite:///{tmp_path / 'r.db'}")
    store.upgrade()
    assert not store.partitioned()
    sid = store.ensure_site(example_site, controller="rbc")
    store.write_tick(tick_batch(sid, datetime(2026, 3, 1), 3))
    assert store.count(Observation, sid) == 3
    with pytest.raises(StoreError, match="not partitioned"):
        store.maintain(datetime(2026, 3, 1), 1, 0)
    store.close()


def test_a_missing_partition_is_created_and_no_row_lands_in_a_wrong_one(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade()
    a, b = _sites(store, example_site, ["a", "b"])
    store.write_tick(tick_batch(a, datetime(2024, 7, 1, 0, 3), 2))  # July 2024: created on the write
    # The transitions of a month's first tick belong to the month before: their partition too.
    with store.engine.connect() as c:
        assert c.execute(text("SELECT site_id, tick_time FROM transitions")).all()[0][1].month == 6
    assert misfiled(store) == []
    # A partition this process believes in is dropped behind its back: the write recreates it.
    with store.engine.begin() as c:
        for t in TABLES:
            c.execute(text(f'DROP TABLE "{partitions.month_partition(t, a, datetime(2024, 7, 1))}"'))
    store.write_tick(tick_batch(a, datetime(2024, 7, 1, 0, 12), 2))
    assert store.count(Tick, a) == 1 and misfiled(store) == []
    # Below the store: PostgreSQL itself refuses a row no partition takes.
    with store.engine.begin() as c:
        c.execute(text(f'DROP TABLE "{partitions.site_partition("ticks", b)}"'))
    with pytest.raises(Exception, match="no partition of relation"):
        with store.engine.begin() as c:
            c.execute(text("INSERT INTO ticks (site_id, tick_time, seq, started_at, duration_s, outcome, zones_ok, "
                           "zones_degraded) VALUES (:s, '2024-07-01', 0, '2024-07-01', 0, 'ok', 0, 0)"), {"s": b})
    # A site that does not exist gets no partition, and a clear error.
    with store.engine.begin() as c, pytest.raises(partitions.PartitionError, match="no site with id 999"):
        partitions.ensure_partitions(c, 999, [datetime(2024, 7, 1)])
    store.close()


def test_db_maintain_creates_ahead_and_retention_drops_old_months(pg_url, example_site, monkeypatch, tmp_path):
    from service.cli import app

    store = Store(pg_url)
    store.upgrade()
    (sid,) = _sites(store, example_site, ["a"])
    this_month = partitions.month_start(datetime.utcnow())
    for k in range(4):  # four months of history, 3 zones each
        store.write_tick(tick_batch(sid, datetime.combine(partitions.add_months(this_month, -k), datetime.min.time())
                                    + timedelta(days=2), 3))
    monkeypatch.setenv("REGULA_DATABASE_URL", pg_url)
    runner = CliRunner()

    r = runner.invoke(app, ["db", "maintain", "--ahead-months", "2"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout[r.stdout.index("{"):])
    ahead = partitions.month_partition("ticks", sid, partitions.add_months(this_month, 2))
    assert ahead in report["created"] and report["dropped"] == [] and report["kept_from"] is None

    r = runner.invoke(app, ["db", "maintain", "--ahead-months", "2", "--retention-months", "2"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout[r.stdout.index("{"):])
    assert report["created"] == []
    old = {partitions.add_months(this_month, -2).isoformat()[:7], partitions.add_months(this_month, -3).isoformat()[:7]}
    assert {d["month"] for d in report["dropped"]} == old
    assert {d["table"] for d in report["dropped"]} == set(TABLES)
    for d in report["dropped"]:
        assert d["rows"] == (1 if d["table"] == "ticks" else 0 if d["table"].startswith("ahu_") else 3)
        assert f"dropped {d['partition']}" in r.stderr
    assert store.count(Tick, sid) == 2 and store.count(Observation, sid) == 6
    r = runner.invoke(app, ["db", "maintain", "--retention-months", "2"])
    assert json.loads(r.stdout[r.stdout.index("{"):])["dropped"] == []

    monkeypatch.setenv("REGULA_DATABASE_URL", f"sqlite:///{tmp_path / 'r.db'}")
    Store(f"sqlite:///{tmp_path / 'r.db'}").upgrade()
    r = runner.invoke(app, ["db", "maintain"])
    assert r.exit_code == 2 and "not partitioned" in r.stderr
    store.close()


# ------------------------------------------------------------------------ EXPLAIN: pruning
def _scanned_relations(plan: dict) -> set[str]:
    out = set()
    if "Relation Name" in plan:
        out.add(plan["Relation Name"])
    for child in plan.get("Plans", []):
        out |= _scanned_relations(child)
    return out


def _node_types(plan: dict) -> set[str]:
    return {plan["Node Type"]}.union(*(_node_types(p) for p in plan.get("Plans", [])))


def test_the_daemons_the_apis_and_the_exports_queries_prune_to_one_sites_partitions(pg_url, example_site, tmp_path):
    from service.api import ops
    from service.learning.export import export_dataset

    store = Store(pg_url)
    store.upgrade()
    sids = _sites(store, example_site, ["a", "b", "c"])
    t0 = datetime(2026, 2, 27)
    for sid in sids:  # each site over two months
        for k in range(4):
            store.write_tick(tick_batch(sid, t0 + k * timedelta(days=1), 3))
    with store.engine.connect() as c:
        c.execute(text("ANALYZE"))
    sid = sids[1]

    captured: list[tuple[str, object]] = []

    @event.listens_for(store.engine, "before_cursor_execute")
    def _capture(conn, cursor, statement, parameters, context, executemany):
        if not statement.lstrip().upper().startswith("EXPLAIN"):
            captured.append((statement, parameters))

    daemon = SimpleNamespace(store=store, site_id=sid, site=SimpleNamespace(zone=lambda z: z), ticks_done=0)
    store.last_tick(sid)
    store.stored_tick_times(sid)
    store.decisions_at(sid, t0)
    store.observations_at(sid, t0)
    list(store.transitions(site_id=sid, since=t0, until=t0 + timedelta(days=2)))
    store.count(Transition, sid)
    ops.history(store, daemon.site, ops.SiteClock(daemon), "z0001", since=t0, until=t0 + timedelta(days=3),
                after=None, limit=100)
    ops.decisions(store, daemon.site, sid, zone_id=None, source=None, since=t0, until=None, cursor=None, limit=50)
    ops.decisions(store, daemon.site, sid, zone_id="z0001", source="rbc", since=None, until=None, cursor=10_000,
                  limit=50)
    export_dataset(store, tmp_path / "site.npz", site_id=sid)
    from sqlalchemy import func, select

    with store.sessions() as s:  # the retrain windows' (service.learning.retrain): min/max time per site and zones
        s.execute(select(func.min(Transition.tick_time), func.max(Transition.tick_time))
                  .where(Transition.site_id == sid)).one()
        s.scalar(select(func.max(Transition.tick_time)).where(Transition.site_id == sid,
                                                              Transition.zone_id.in_(["z0000", "z0001"])))
    event.remove(store.engine, "before_cursor_execute", _capture)

    checked = 0
    raw = store.engine.raw_connection()
    try:
        cur = raw.cursor()
        for statement, params in captured:
            if not re.search(r"\bFROM (ticks|observations|decisions|transitions)\b", statement):
                continue
            cur.execute("EXPLAIN (FORMAT JSON) " + statement, params)
            plan = cur.fetchone()[0][0]["Plan"]
            scanned = _scanned_relations(plan) & {n for n in _scanned_relations(plan) if re.match(r"[a-z]+_s\d+", n)}
            assert scanned, (statement, plan)
            other = {n for n in scanned if not re.match(rf"[a-z]+_s{sid}_m\d{{6}}$", n)}
            assert not other, f"{statement}\nscans other sites' partitions: {other}"
            # ... and no scan of the parents themselves (all rows live in month partitions).
            assert not (_scanned_relations(plan) & set(TABLES)), statement
            # An index serves it (0006 dropped the id keys no query uses): with sequential scans
            # made the last resort, none is left in the plan (these test tables are tiny, so the
            # planner's own choice would be a sequential scan either way).
            cur.execute("SET enable_seqscan = off")
            cur.execute("EXPLAIN (FORMAT JSON) " + statement, params)
            assert "Seq Scan" not in _node_types(cur.fetchone()[0][0]["Plan"]), statement
            cur.execute("RESET enable_seqscan")
            checked += 1
    finally:
        raw.close()
    assert checked >= 11, captured
    store.close()


def test_bulk_copy_path_unique_keys_and_on_conflict_on_partitions(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade()
    (sid,) = _sites(store, example_site, ["big"])
    t = datetime(2026, 5, 31, 23, 57)  # the transitions fall in the same month, the next tick in June
    n = COPY_THRESHOLD_ROWS + 300
    store.write_tick(tick_batch(sid, t, n))
    store.write_tick(tick_batch(sid, t, n))  # replay through COPY -> staging -> ON CONFLICT
    store.write_tick(tick_batch(sid, t + TICK, n))  # crosses into June
    assert store.count(Tick, sid) == 2
    assert store.count(Observation, sid) == store.count(Decision, sid) == store.count(Transition, sid) == 2 * n
    assert misfiled(store) == []
    with store.engine.connect() as c:  # the partitioned unique constraints are real
        uniq = set(c.execute(text("SELECT conname FROM pg_constraint WHERE contype IN ('u', 'p') AND conrelid = "
                                  "ANY(ARRAY['ticks'::regclass, 'observations'::regclass, 'decisions'::regclass, "
                                  "'transitions'::regclass])")).scalars())
    assert {"uq_ticks_site_time", "uq_obs_site_zone_time", "uq_dec_site_zone_time", "uq_tr_site_zone_time"} <= uniq
    store.close()


def test_deleting_a_site_drops_its_partitions_as_the_cascade_did(pg_url, example_site):
    store = Store(pg_url)
    store.upgrade()
    a, b = _sites(store, example_site, ["a", "b"])
    for sid in (a, b):
        store.write_tick(tick_batch(sid, datetime(2026, 4, 1, 0, 3), 3))
    with store.engine.begin() as c:
        c.execute(text("DELETE FROM sites WHERE id = :s"), {"s": a})
    assert store.count(Observation, a) == 0 and store.count(Tick, a) == 0
    assert store.count(Observation, b) == 3 and store.count(Transition, b) == 3
    with store.engine.connect() as c:
        left = set(c.execute(text("SELECT relname FROM pg_class WHERE relname ~ :p"), {"p": rf"_s{a}(_|$)"}).scalars())
    assert left == set()
    with pytest.raises(partitions.PartitionError, match=f"no site with id {a}"):
        store.write_tick(tick_batch(a, datetime(2026, 4, 1, 0, 12), 3))
    store.close()


def test_binary_copy_stores_exactly_what_the_loop_made(pg_url, example_site):
    """The loop's own rows (a real tick of a synthetic building) read back value for value."""
    from bench.fleet_ingest import site_batches, template_rows

    store = Store(pg_url)
    store.upgrade()
    (sid,) = _sites(store, example_site, ["loop"])
    (b,) = site_batches(template_rows(40, seed=3), sid, 40, 1)
    store.write_tick(b)
    for model, rows in ((Tick, [b.tick]), (Observation, b.observations), (Decision, b.decisions),
                        (Transition, b.transitions)):
        with store.sessions() as s:
            stored = {(r.zone_id if model is not Tick else None): r for r in
                      s.query(model).filter(model.site_id == sid)}
        assert len(stored) == len(rows)
        for row in rows:
            got = stored[row.get("zone_id") if model is not Tick else None]
            for key, value in row.items():
                want = [float(v) for v in value] if isinstance(value, list) and value and \
                    not isinstance(value[0], (str, dict)) else value
                assert getattr(got, key) == want, (model.__name__, key, value, getattr(got, key))
    store.close()


def test_a_running_writer_follows_the_store_being_partitioned_under_it(pg_url, example_site):
    cfg = alembic_config(pg_url)
    command.upgrade(cfg, "0003")
    store = Store(pg_url)  # a daemon running on the plain schema
    (sid,) = _sites(store, example_site, ["a"])
    store.write_tick(tick_batch(sid, datetime(2026, 8, 1, 0, 3), 3))
    assert not store.partitioned()
    other = Store(pg_url)
    other.upgrade()  # `regula db upgrade` from elsewhere while it runs
    other.close()
    store.write_tick(tick_batch(sid, datetime(2026, 9, 1, 0, 3), 3))  # a month with no partition yet
    assert store.partitioned() and store.count(Observation, sid) == 6 and misfiled(store) == []
    store.close()
