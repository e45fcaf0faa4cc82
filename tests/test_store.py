"""The store on SQLite and on a real PostgreSQL: migrations, idempotent batched writes."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from sqlalchemy import inspect

from service.store.db import Store, StoreError, TickBatch
from service.store.models import Observation, Override, Tick, Transition

T0 = datetime(2006, 1, 2, 8, 0)


def batch(site_id, t, zones=("a", "b")):
    return TickBatch(
        tick=dict(site_id=site_id, tick_time=t, seq=0, started_at=t, duration_s=0.01, outcome="ok",
                  zones_ok=len(zones), zones_degraded=0, outdoor_air_temp_c=1.0, hvac_electricity_kwh=1.0,
                  hvac_gas_kwh=0.5),
        observations=[dict(site_id=site_id, zone_id=z, tick_time=t, zone_air_temp_c=21.0, valid=True) for z in zones],
        transitions=[dict(site_id=site_id, zone_id=z, tick_time=t - timedelta(minutes=9), next_tick_time=t,
                          state=[1.0], action=[0.0, 0.0, 0.0], action_raw=[22.5, 3.0, 100.0], reward=-1.0,
                          next_state=[2.0], done=False, source="rbc", policy_version=None) for z in zones],
    )


def test_schema_via_migrations_and_idempotent_ticks(db_url, example_site):
    store = Store(db_url)
    with pytest.raises(StoreError, match="regula db upgrade"):
        store.check_schema()
    store.upgrade()
    store.upgrade()  # a second upgrade is a no-op
    store.check_schema()
    tables = set(inspect(store.engine).get_table_names())
    assert {"sites", "zones", "ticks", "observations", "decisions", "transitions", "overrides",
            "models", "audit", "control_modes", "alembic_version"} <= tables

    sid = store.ensure_site(example_site, controller="rbc", name="run-a")
    assert store.ensure_site(example_site, controller="rbc", name="run-a") == sid
    with pytest.raises(StoreError, match="controller"):
        store.ensure_site(example_site, controller="native", name="run-a")

    for k in range(3):
        store.write_tick(batch(sid, T0 + timedelta(minutes=9 * k)))
    store.write_tick(batch(sid, T0 + timedelta(minutes=9)))  # a retried tick: nothing duplicated
    assert store.count(Tick, sid) == 3
    assert store.count(Observation, sid) == 6
    assert store.count(Transition, sid) == 6
    assert store.last_tick(sid).tick_time == T0 + timedelta(minutes=18)
    rows = list(store.transitions(site_id=sid))
    assert [r.action_raw for r in rows][0] == [22.5, 3.0, 100.0]
    store.close()


def test_newest_active_override_wins(db_url, example_site):
    store = Store(db_url)
    store.upgrade()
    sid = store.ensure_site(example_site, controller="auto")
    with store.sessions.begin() as s:
        for k, temp in enumerate((21.0, 23.0)):
            s.add(Override(site_id=sid, zone_id="core_bot", zone_temp_setpoint_c=temp, reason="test",
                           created_by="op", created_at=T0 + timedelta(seconds=k), starts_at=T0,
                           expires_at=T0 + timedelta(hours=1)))
        s.add(Override(site_id=sid, zone_id="core_mid", zone_temp_setpoint_c=20.0, reason="expired",
                       created_by="op", created_at=T0, starts_at=T0, expires_at=T0 + timedelta(minutes=5)))
    active = store.active_overrides(sid, T0 + timedelta(minutes=10))
    assert set(active) == {"core_bot"} and active["core_bot"].zone_temp_setpoint_c == 23.0
    assert store.active_overrides(sid, T0 + timedelta(hours=2)) == {}
    store.close()
