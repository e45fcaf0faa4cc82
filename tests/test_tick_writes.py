"""A tick's rows on SQLite: the DB-API path stores what the ORM insert stored, byte for byte; the
background persister (regula simulate) stores what the direct one does and reports its errors."""

from __future__ import annotations

import sqlite3
from datetime import datetime

import numpy as np
import pytest

from bench.synthetic import SyntheticBuilding, synthetic_site
from policies.comfort import IsoPmvComfort
from service.loop import ControlLoop
from service.metrics import Metrics
from service.store import db as store_db
from service.store.columns import assign
from service.store.db import Store, TickBatch
from service.store.persist import BackgroundPersister, DirectPersister

N_ZONES = 12
TICKS = 5
SKIP = {"started_at", "duration_s", "created_at"}  # wall clock


class _Keep:
    """Keeps every batch the loop commits (writes nothing)."""

    def __init__(self):
        self.batches: list[TickBatch] = []

    def begin(self, batch):
        pass

    def confirm(self, *a, **k):
        pass

    def commit(self, batch):
        self.batches.append(batch)


def _loop(store, sid, persister, metrics, name="writes"):
    site = synthetic_site(N_ZONES, name=name)
    return ControlLoop(site, SyntheticBuilding(site, seed=3), store, site_id=sid, comfort=IsoPmvComfort(),
                       controller="auto", persister=persister, metrics=metrics)


def _raw(path) -> dict[str, list[tuple]]:
    """Every row of every table as SQLite holds it (value and storage class), ids included."""
    c = sqlite3.connect(path)
    out = {}
    for (t,) in c.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY name"):
        cols = [r[1] for r in c.execute(f'PRAGMA table_info("{t}")') if r[1] not in SKIP]
        quoted = [f"\"{x}\"" for x in cols]
        sql = f"SELECT {', '.join(quoted)}, {', '.join(f'typeof({q})' for q in quoted)} FROM \"{t}\" ORDER BY rowid"
        out[t] = c.execute(sql).fetchall()
    c.close()
    return out


def _ahu_rows(ts: datetime) -> tuple[list[dict], list[dict]]:
    obs = [dict(site_id=None, ahu_id="ahu_1", tick_time=ts, sat_setpoint_c=12.8, supply_air_temp_c=np.float64(13.1),
                mixed_air_temp_c=None, outdoor_air_temp_c=-3.5, fan_power_w=1200.0, supply_airflow_cfm=4000.0,
                valid=np.bool_(True), degraded_reason=None)]
    dec = [dict(site_id=None, ahu_id="ahu_1", tick_time=ts, controller="g36", source="rbc", proposed_sat_setpoint_c=14.0,
                sat_setpoint_c=13.5, clamps=["sat_rate_limit"], reason=None, override_id=None, written=True,
                write_error=None, outranked=False),
           dict(site_id=None, ahu_id="ahu_2", tick_time=ts, controller="g36", source="hold", proposed_sat_setpoint_c=None,
                sat_setpoint_c=None, clamps=None, reason="degraded", override_id=None, written=False,
                write_error="no answer", outranked=True)]
    return obs, dec


def test_sqlite_rows_are_what_the_orm_insert_stored(tmp_path, monkeypatch):
    keep, metrics = _Keep(), Metrics()
    loop = _loop(None, None, keep, metrics)
    for _ in range(TICKS):
        loop.tick()
    paths = {}
    for how in ("dbapi", "orm"):
        paths[how] = tmp_path / f"{how}.db"
        store = Store(f"sqlite:///{paths[how]}")
        store.upgrade()
        sid = store.ensure_site(synthetic_site(N_ZONES, name="writes"), controller="auto", now=datetime(2017, 1, 2))
        if how == "orm":  # the path before: SQLAlchemy's ORM bulk insert of every table
            def orm_tick(batch, store=store):
                with store.sessions.begin() as s:
                    for model, rows, keys in store_db._tick_parts(batch):
                        store_db._insert_ignore(s, model, rows, keys)
            monkeypatch.setattr(store, "_write_tick", orm_tick)
        for k, b in enumerate(keep.batches):
            ahu_obs, ahu_dec = _ahu_rows(b.tick["tick_time"])
            for rows in (b.observations, b.decisions, b.transitions, ahu_obs, ahu_dec):
                assign(rows, "site_id", sid, each=False)
            batch = TickBatch(tick={**b.tick, "site_id": sid}, observations=b.observations, decisions=b.decisions,
                              transitions=b.transitions, ahu_observations=ahu_obs, ahu_decisions=ahu_dec)
            store.write_tick(batch)
            if k == 1:
                store.write_tick(batch)  # a replayed tick: nothing twice
        store.close()
    got, want = _raw(paths["dbapi"]), _raw(paths["orm"])
    assert len(got["transitions"]) == (TICKS - 1) * N_ZONES and len(got["ahu_decisions"]) == 2 * TICKS
    assert got == want


def test_vector_columns_cut_from_one_json_text_are_each_values_json(tmp_path):
    """The transitions' vector columns, encoded by one json.dumps per column and cut at the rows,
    are the texts SQLAlchemy's bind processor gives value by value, on random columns (NaN, inf,
    -0.0, ints, extremes, empty lists) and on those the cut must refuse (a NULL, a nested list)."""
    from service.store.models import Transition

    store = Store(f"sqlite:///{tmp_path / 'v.db'}")
    dialect = store.engine.dialect
    rng = np.random.default_rng(0)
    specials = [np.nan, np.inf, -np.inf, -0.0, 0.0, 1e308, 5e-324, 1e16, 123456789.0, 3]

    def vector():
        v = (rng.normal(size=int(rng.integers(0, 9))) * 10.0 ** rng.integers(-8, 9)).tolist()
        for k in range(len(v)):
            if rng.random() < 0.2:
                v[k] = specials[int(rng.integers(len(specials)))]
        return v

    names = ("state", "action", "action_raw", "next_state")
    sql, processors, vectors_ = store_db._sqlite_plan(Transition, names, ("site_id", "zone_id", "tick_time"), dialect)
    assert vectors_ == [True] * 4
    cut = 0
    for trial in range(300):
        n = int(rng.integers(1, 40))
        cols = {c: [vector() for _ in range(n)] for c in names}
        if trial % 10 == 1:
            cols["state"][int(rng.integers(n))] = None
        if trial % 10 == 2:
            cols["action"][0] = [[1.0, 2.0], 3.0]
        cut += sum(store_db._json_vector_texts(v) is not None for v in cols.values())
        rows = [dict(zip(names, vals)) for vals in zip(*cols.values())]
        _, got = store_db._sqlite_insert(dialect, Transition, rows, ("site_id", "zone_id", "tick_time"))
        want = list(zip(*(list(map(p, cols[c])) for p, c in zip(processors, names))))
        assert got == want, trial
    assert cut > 1000  # the one-call path did the work
    store.close()


class _Failing:
    """A store whose ``fail_at``-th tick write fails."""

    def __init__(self, fail_at: int):
        self.calls, self.fail_at = [], fail_at

    def stage_tick(self, batch):
        def write():
            self.calls.append(batch.tick["tick_time"])
            if len(self.calls) == self.fail_at:
                raise RuntimeError("disk full")
        return write


def test_background_persister_stores_what_the_direct_one_does(tmp_path):
    stored = {}
    for how, make in (("direct", DirectPersister), ("background", BackgroundPersister)):
        store = Store(f"sqlite:///{tmp_path / how}.db")
        store.upgrade()
        metrics = Metrics()
        sid = store.ensure_site(synthetic_site(N_ZONES, name="writes"), controller="auto", now=datetime(2017, 1, 2))
        persister = make(store, metrics)
        loop = _loop(store, sid, persister, metrics)
        for _ in range(TICKS):
            loop.tick()
        if how == "background":
            persister.close()
        assert metrics.transitions_written._value.get() == (TICKS - 1) * N_ZONES
        store.close()
        stored[how] = _raw(tmp_path / f"{how}.db")
    assert len(stored["direct"]["ticks"]) == TICKS
    assert stored["background"] == stored["direct"]


def test_background_persister_raises_a_failed_write_at_the_next_commit_or_close():
    fake = _Failing(fail_at=2)
    p = BackgroundPersister(fake, Metrics())
    ticks = [TickBatch(tick={"tick_time": datetime(2017, 1, 2, 0, 9 * k)}) for k in range(4)]
    p.commit(ticks[0])
    p.commit(ticks[1])  # fails on the worker
    with pytest.raises(RuntimeError, match="disk full"):
        p.commit(ticks[2])
    assert fake.calls == [t.tick["tick_time"] for t in ticks[:2]]  # in order; the third not begun
    p.commit(ticks[3])
    p.close()
    assert fake.calls[-1] == ticks[3].tick["tick_time"]
    fake2 = _Failing(fail_at=1)
    p2 = BackgroundPersister(fake2, Metrics())
    p2.commit(ticks[0])
    with pytest.raises(RuntimeError, match="disk full"):
        p2.close()


def test_sync_commits_sets_sqlite_synchronous(tmp_path):
    """The daemon's store fsyncs every commit; regula simulate's (sync_commits=False) does not."""
    from sqlalchemy import text

    for sync, expected in ((True, 2), (False, 1)):  # FULL, NORMAL
        store = Store(f"sqlite:///{tmp_path / f'{sync}.db'}", sync_commits=sync)
        with store.engine.connect() as c:
            assert c.execute(text("PRAGMA synchronous")).scalar() == expected
            assert c.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        store.close()
