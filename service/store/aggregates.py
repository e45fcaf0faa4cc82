"""Aggregates for the console's "is it paying?" panels, computed in the database (GROUP BY day in
SQL, on SQLite and PostgreSQL alike): the browser gets one row per day, never the raw ticks.

* :func:`daily_energy`: metered HVAC electricity and gas per day (``ticks``), ticks, degraded zone-ticks.
* :func:`daily_comfort`: occupied zone-ticks, comfort violations (|comfort index| > 0.5) and the
  thermal discomfort (K.h outside the seasonal band, as :mod:`service.sim.kpi`) per day
  (``observations``). Both bands' sums come from SQL; the day's month picks one.
* :func:`daily_sources`: decisions per day and source (``decisions``).
* :func:`learning_models` / :func:`learning_audit`: the registry rows and their audit events.
* :func:`shadow_runs`: each shadow run with its decisions compared with what ran, per model.

Days are calendar days of the stored tick times (the site clock). ``since`` and ``until`` are
dates, both inclusive; callers bound the range (``MAX_RANGE_DAYS``).
"""

from __future__ import annotations

from datetime import date, datetime, time, timedelta

from sqlalchemy import Date, Float, and_, case, cast, func, select

from policies.rbc import SUMMER_BAND_C, WINTER_BAND_C
from service.store.db import Store
from service.store.models import AuditRecord, Decision, ModelRecord, Observation, ShadowDecision, ShadowRun, Tick

MAX_RANGE_DAYS = 366  # the longest range one request may aggregate
VIOLATION_ABS_COMFORT = 0.5  # |comfort index| above this is a violation (service.sim.kpi)


def _day(store: Store, col):
    """The calendar day of a timestamp column, in the store's dialect (SQLite: 'YYYY-MM-DD' text)."""
    if store.engine.dialect.name == "sqlite":
        return func.date(col)
    return cast(col, Date)


def _iso(d) -> str:
    return d.isoformat() if isinstance(d, date) else str(d)


def _bounds(since: date, until: date) -> tuple[datetime, datetime]:
    return datetime.combine(since, time()), datetime.combine(until + timedelta(days=1), time())


def data_range(store: Store, site_id: int) -> tuple[datetime | None, datetime | None]:
    """The first and last stored tick time of the site."""
    with store.sessions() as s:
        row = s.execute(select(func.min(Tick.tick_time), func.max(Tick.tick_time)).where(Tick.site_id == site_id)).one()
    return row[0], row[1]


def daily_energy(store: Store, site_id: int, since: date, until: date) -> list[dict]:
    lo, hi = _bounds(since, until)
    day = _day(store, Tick.tick_time).label("day")
    q = (select(day, func.count().label("ticks"), func.sum(Tick.hvac_electricity_kwh).label("electricity_kwh"),
                func.sum(Tick.hvac_gas_kwh).label("gas_kwh"), func.sum(Tick.zones_degraded).label("degraded_zone_ticks"),
                func.avg(Tick.duration_s).label("mean_tick_duration_s"))
         .where(Tick.site_id == site_id, Tick.tick_time >= lo, Tick.tick_time < hi)
         .group_by(day).order_by(day))
    with store.sessions() as s:
        return [{"day": _iso(r.day), "ticks": int(r.ticks), "electricity_kwh": r.electricity_kwh,
                 "gas_kwh": r.gas_kwh, "degraded_zone_ticks": int(r.degraded_zone_ticks or 0),
                 "mean_tick_duration_s": r.mean_tick_duration_s} for r in s.execute(q)]


def _outside(t, lo: float, hi: float):
    """K outside [lo, hi] of zone air temperature ``t`` (0 inside)."""
    return case((t < lo, lo - t), (t > hi, t - hi), else_=0.0)


def daily_comfort(store: Store, site_id: int, since: date, until: date, *, tick_hours: float, n_zones: int,
                  summer_months: tuple[int, ...]) -> list[dict]:
    lo, hi = _bounds(since, until)
    o = Observation
    day = _day(store, o.tick_time).label("day")
    occupied = and_(o.valid.is_(True), o.occupancy_people > 0, o.zone_air_temp_c.is_not(None))
    one = case((occupied, 1), else_=0)
    q = (select(day, func.count().label("zone_ticks"), func.sum(one).label("occupied"),
                func.sum(case((and_(occupied, func.abs(o.comfort_index) > VIOLATION_ABS_COMFORT), 1), else_=0))
                .label("violations"),
                func.sum(case((occupied, _outside(o.zone_air_temp_c, *WINTER_BAND_C)), else_=0.0)).label("out_winter"),
                func.sum(case((occupied, _outside(o.zone_air_temp_c, *SUMMER_BAND_C)), else_=0.0)).label("out_summer"),
                func.avg(case((occupied, cast(func.abs(o.comfort_index), Float)))).label("mean_abs_comfort"))
         .where(o.site_id == site_id, o.tick_time >= lo, o.tick_time < hi)
         .group_by(day).order_by(day))
    out = []
    with store.sessions() as s:
        rows = list(s.execute(q))
    for r in rows:
        d = _iso(r.day)
        summer = int(d[5:7]) in summer_months  # the band of the day's month
        kh = float((r.out_summer if summer else r.out_winter) or 0.0) * tick_hours
        occ = int(r.occupied or 0)
        out.append({"day": d, "zone_ticks": int(r.zone_ticks), "occupied_zone_ticks": occ,
                    "comfort_violations": int(r.violations or 0),
                    "comfort_violation_share": (int(r.violations or 0) / occ) if occ else None,
                    "tdis_kh": kh, "tdis_kh_per_zone": kh / n_zones if n_zones else None,
                    "mean_abs_comfort_index": r.mean_abs_comfort,
                    "band_c": list(SUMMER_BAND_C if summer else WINTER_BAND_C)})
    return out


def daily_sources(store: Store, site_id: int, since: date, until: date) -> list[dict]:
    lo, hi = _bounds(since, until)
    day = _day(store, Decision.tick_time).label("day")
    q = (select(day, Decision.source, func.count().label("n"))
         .where(Decision.site_id == site_id, Decision.tick_time >= lo, Decision.tick_time < hi)
         .group_by(day, Decision.source).order_by(day, Decision.source))
    by_day: dict[str, dict[str, int]] = {}
    with store.sessions() as s:
        for r in s.execute(q):
            by_day.setdefault(_iso(r.day), {})[r.source] = int(r.n)
    return [{"day": d, "by_source": v} for d, v in by_day.items()]


def learning_models(store: Store, site_id: int, *, cursor: int | None, limit: int) -> list[ModelRecord]:
    """Policy models of the site, newest first, below the id ``cursor``."""
    q = select(ModelRecord).where(ModelRecord.site_id == site_id, ModelRecord.kind == "policy")
    if cursor is not None:
        q = q.where(ModelRecord.id < cursor)
    with store.sessions() as s:
        return list(s.scalars(q.order_by(ModelRecord.id.desc()).limit(limit)))


LEARNING_ACTIONS = ("model.register", "model.promote", "model.reject", "model.rollback")


def learning_audit(store: Store, since: datetime, *, limit: int = 5000) -> list[AuditRecord]:
    """The registry's audit events from ``since`` (wall time), oldest first, at most ``limit``."""
    q = (select(AuditRecord).where(AuditRecord.action.in_(LEARNING_ACTIONS), AuditRecord.at >= since)
         .order_by(AuditRecord.id).limit(limit))
    with store.sessions() as s:
        return list(s.scalars(q))


def shadow_runs(store: Store, site_id: int, *, limit: int) -> list[dict]:
    """The newest shadow runs, each with its candidate's decisions compared with the live ones."""
    sd = ShadowDecision
    both = and_(sd.live_temp_setpoint_c.is_not(None), sd.live_deadband_c.is_not(None),
                sd.live_airflow_setpoint_cfm.is_not(None))
    runs_q = (select(ShadowRun, ModelRecord.version, ModelRecord.algorithm)
              .join(ModelRecord, ModelRecord.id == ShadowRun.model_id)
              .where(ShadowRun.site_id == site_id).order_by(ShadowRun.id.desc()).limit(limit))
    with store.sessions() as s:
        runs = list(s.execute(runs_q))
        ids = sorted({r[0].model_id for r in runs})
        stats = {}
        sources: dict[int, dict[str, int]] = {}
        if ids:
            agg = (select(sd.model_id, func.count().label("n"), func.sum(case((both, 1), else_=0)).label("compared"),
                          func.avg(case((both, func.abs(sd.temp_setpoint_c - sd.live_temp_setpoint_c)))).label("d_temp"),
                          func.avg(case((both, func.abs(sd.deadband_c - sd.live_deadband_c)))).label("d_db"),
                          func.avg(case((both, func.abs(sd.airflow_setpoint_cfm - sd.live_airflow_setpoint_cfm))))
                          .label("d_flow"),
                          func.avg(case((sd.would_fall_back.is_(True), 1.0), else_=0.0)).label("fallback"),
                          func.min(sd.tick_time).label("t0"), func.max(sd.tick_time).label("t1"))
                   .where(sd.site_id == site_id, sd.model_id.in_(ids)).group_by(sd.model_id))
            stats = {r.model_id: r for r in s.execute(agg)}
            src = (select(sd.model_id, sd.live_source, func.count().label("n"))
                   .where(sd.site_id == site_id, sd.model_id.in_(ids)).group_by(sd.model_id, sd.live_source))
            for r in s.execute(src):
                sources.setdefault(r.model_id, {})[r.live_source] = int(r.n)
    out = []
    for run, version, algorithm in runs:
        st = stats.get(run.model_id)
        out.append({
            "id": run.id, "model_id": run.model_id, "version": version, "algorithm": algorithm,
            "zone_group": run.zone_group, "started_at": run.started_at, "ends_at": run.ends_at,
            "stopped_at": run.stopped_at, "created_by": run.created_by,
            "decisions": int(st.n) if st else 0, "compared_with_live": int(st.compared or 0) if st else 0,
            "mean_abs_difference": {"zone_temp_setpoint_c": st.d_temp if st else None,
                                    "deadband_c": st.d_db if st else None,
                                    "supply_airflow_setpoint_cfm": st.d_flow if st else None},
            "would_fall_back_share": float(st.fallback) if st and st.fallback is not None else None,
            "first_tick": st.t0 if st else None, "last_tick": st.t1 if st else None,
            "live_sources": sources.get(run.model_id, {}),
        })
    return out
