"""The store behind the control loop's protocols (service.control.ports): the overrides in force
and the state to resume from, as plain values (no ORM rows reach the tick)."""

from __future__ import annotations

import logging
from datetime import datetime

from policies.features import READING_FIELDS
from sqlalchemy import select

from service.control.ports import StoredAhuDecision, StoredDecision, StoredObservation, StoredTick
from service.metrics import Metrics
from service.store import queries
from service.store.db import Store
from service.store.models import AhuDecision

log = logging.getLogger(__name__)


class StoreOverrides:
    def __init__(self, store: Store, site_id: int, metrics: Metrics):
        self.store, self.site_id, self.metrics = store, site_id, metrics

    def active(self, ts: datetime) -> dict:
        try:
            ov = self.store.active_overrides(self.site_id, ts)
        except Exception:  # noqa: BLE001 - the store being down must not stop control
            log.warning("overrides unavailable this tick (store error)")
            return {}
        self.metrics.active_overrides.set(len(ov))
        return ov


class StoreAhuOverrides:
    """The AHU overrides in force (service.store.queries.active_ahu_overrides) for the tick."""

    def __init__(self, store: Store, site_id: int, metrics: Metrics):
        self.store, self.site_id, self.metrics = store, site_id, metrics

    def active(self, ts: datetime) -> dict:
        try:
            return queries.active_ahu_overrides(self.store, self.site_id, ts)
        except Exception:  # noqa: BLE001 - the store being down must not stop control
            log.warning("AHU overrides unavailable this tick (store error)")
            return {}


def stored_decision(d) -> StoredDecision:
    return StoredDecision(d.source, bool(d.written), d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm,
                          d.policy_version, d.fallback_reason, tuple(d.clamps or ()))


def _stored_observation(o) -> StoredObservation:
    return StoredObservation(bool(o.valid), o.zone_air_temp_c, o.comfort_index, o.outdoor_air_temp_c,
                             o.outdoor_rh_pct, {f: getattr(o, f) for f in READING_FIELDS})


class StoreResume:
    def __init__(self, store: Store, site_id: int):
        self.store, self.site_id = store, site_id

    def last_tick(self) -> StoredTick | None:
        last = self.store.last_tick(self.site_id)
        if last is None:
            return None
        obs = {o.zone_id: _stored_observation(o) for o in self.store.observations_at(self.site_id, last.tick_time)}
        decs = {d.zone_id: stored_decision(d) for d in self.store.decisions_at(self.site_id, last.tick_time)}
        ahus, _ = queries.ahu_rows_at(self.store, self.site_id, last.tick_time)
        return StoredTick(last.tick_time, last.seq, obs, decs,
                          {a: (o.sat_setpoint_c, o.supply_air_temp_c) if o.valid else (None, None)
                           for a, o in ahus.items()})

    def observations_since(self, since: datetime, until: datetime) -> dict[datetime, dict[str, StoredObservation]]:
        by_tick: dict[datetime, dict[str, StoredObservation]] = {}
        for o in self.store.observations_between(self.site_id, since, until):  # in time order
            by_tick.setdefault(o.tick_time, {})[o.zone_id] = _stored_observation(o)
        return by_tick

    def decisions_by_tick(self) -> dict[datetime, dict[str, StoredDecision]]:
        """Every stored decision of the site, by tick (the replay of a simulated run)."""
        return {t: {d.zone_id: stored_decision(d) for d in self.store.decisions_at(self.site_id, t)}
                for t in self.store.stored_tick_times(self.site_id)}

    def ahu_decisions_by_tick(self) -> dict[datetime, dict[str, StoredAhuDecision]]:
        """Every stored AHU decision of the site, by tick (one query)."""
        out: dict[datetime, dict[str, StoredAhuDecision]] = {}
        with self.store.sessions() as s:
            for d in s.scalars(select(AhuDecision).where(AhuDecision.site_id == self.site_id)):
                out.setdefault(d.tick_time, {})[d.ahu_id] = StoredAhuDecision(
                    d.source, bool(d.written), d.sat_setpoint_c, d.proposed_sat_setpoint_c, d.reason,
                    tuple(d.clamps or ()), d.override_id)
        return out
