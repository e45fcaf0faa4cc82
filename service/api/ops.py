"""Plain functions behind the routers: reads of the store and the guarded mutations.

The site clock: for a simulated building it is the simulated time of the last tick (what the
loop compares override expiries with); for a real BMS, the last tick's time plus the wall time
elapsed since it ran (``datetime.utcnow()`` before the first tick).
"""

from __future__ import annotations

import threading
import time
import weakref
from datetime import datetime, timedelta, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from adapters.base import ZoneCommand
from policies.guard import default_command
from service.api.errors import ApiError, conflict, not_found
from service.control.names import Mode
from service.control.modes import MODES
from service.control.actuator import Actuator
from service.control.modes import ModeStore
from service.learning.registry import ALL_GROUPS, PolicyRegistry, RegistryError
from service.settings import Settings
from service.site import SiteConfig
from service.store.db import Store
from service.store import queries
from service.store.models import ModelRecord, Override, Tick
from service.api.schemas import MIN_OVERRIDE_MINUTES
from service.console_out import event

MAX_PAGE = 2000
MAX_RANGE = timedelta(days=366)
_override_lock = threading.Lock()


# ------------------------------------------------------------------------------------ helpers
def naive_utc(t: datetime | None) -> datetime | None:
    """Store times are naive; an aware input is taken to UTC first."""
    if t is None or t.tzinfo is None:
        return t
    return t.astimezone(timezone.utc).replace(tzinfo=None)


def _safe_add(t: datetime, d: timedelta) -> datetime:
    try:
        return t + d
    except OverflowError:
        return datetime.max if d > timedelta(0) else datetime.min


def simulated(site: SiteConfig) -> bool:
    return site.adapter.kind == "energyplus"


# ------------------------------------------------------------------------------------ caches
# Reads are served from short-lived caches keyed by what invalidates them: the daemon's tick
# count (a tick changes observations, decisions and the simulated clock) and a counter every API
# mutation bumps. CACHE_TTL_S bounds staleness from changes made outside this process.
CACHE_TTL_S = 1.0
_versions: "weakref.WeakKeyDictionary[Any, int]" = weakref.WeakKeyDictionary()
_tick_cache: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()
_zones_cache: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()


def bump(daemon) -> None:
    """A mutation went through: cached reads of this daemon are stale."""
    _versions[daemon] = _versions.get(daemon, 0) + 1


def _key(daemon) -> tuple:
    return (daemon.ticks_done, _versions.get(daemon, 0))


_tick_refreshing: "weakref.WeakSet[Any]" = weakref.WeakSet()
_tick_refresh_lock = threading.Lock()


def last_tick(daemon) -> Tick | None:
    """The last tick (the site clock's base). After a tick: read at once. Otherwise the cached row,
    re-read in the background once it is CACHE_TTL_S old (stale while revalidating): the override
    path calls this on the event loop, and a store read there stalls every request in flight
    (bench/api_tail.py, ``last_tick_reads_on_loop``)."""
    key, now = daemon.ticks_done, time.monotonic()  # API mutations never change the last tick
    hit = _tick_cache.get(daemon)
    if hit is not None and hit[0] == key:
        if hit[1] <= now:
            _refresh_last_tick(daemon, key)
        return hit[2]
    tick = daemon.store.last_tick(daemon.site_id)
    _tick_cache[daemon] = (key, now + CACHE_TTL_S, tick)
    return tick


def _refresh_last_tick(daemon, key: int) -> None:
    with _tick_refresh_lock:
        if daemon in _tick_refreshing:
            return
        _tick_refreshing.add(daemon)

    def run() -> None:
        try:
            tick = daemon.store.last_tick(daemon.site_id)
            if daemon.ticks_done == key:  # a tick meanwhile re-reads it itself
                _tick_cache[daemon] = (key, time.monotonic() + CACHE_TTL_S, tick)
        except Exception:  # noqa: BLE001 - the store is down: keep the cached row, retry on the next call
            pass
        finally:
            with _tick_refresh_lock:
                _tick_refreshing.discard(daemon)

    threading.Thread(target=run, name="regula-api-clock", daemon=True).start()


def zones_json(store: Store, site: SiteConfig, clk: "SiteClock", modes: ModeStore | None) -> bytes:
    """GET /zones, serialized; recomputed after a tick, a mutation, or CACHE_TTL_S. One recompute
    at a time per daemon: the requests that miss meanwhile wait for it and take its body (each
    running its own, at 200 requests/s on PostgreSQL, made six recomputes a second instead of one,
    overlapping, 84 ms each at the median on busy cores: GET's p99 of 100-300 ms)."""
    from service.api.schemas import ZONES_ADAPTER

    daemon = clk.daemon
    body = zones_json_cached(clk)
    if body is not None:
        return body
    with _zones_lock(daemon):
        key, now = _key(daemon), time.monotonic()
        hit = _zones_cache.get(daemon)
        if hit is not None and hit[0] == key and hit[1] > now:  # recomputed while this one waited
            return hit[2]
        body = ZONES_ADAPTER.dump_json(ZONES_ADAPTER.validate_python(zones_status(store, site, clk, modes)))
        _zones_cache[daemon] = (key, now + CACHE_TTL_S, body)
        return body


_zones_locks: "weakref.WeakKeyDictionary[Any, threading.Lock]" = weakref.WeakKeyDictionary()
_zones_locks_lock = threading.Lock()


def _zones_lock(daemon) -> threading.Lock:
    with _zones_locks_lock:
        lock = _zones_locks.get(daemon)
        if lock is None:
            lock = _zones_locks[daemon] = threading.Lock()
        return lock


def zones_json_cached(clk: "SiteClock") -> bytes | None:
    hit = _zones_cache.get(clk.daemon)
    if hit is not None and hit[0] == _key(clk.daemon) and hit[1] > time.monotonic():
        return hit[2]
    return None


def clock(daemon, tick: Tick | None = None) -> datetime | None:
    tick = tick if tick is not None else last_tick(daemon)
    if simulated(daemon.site):
        return tick.tick_time if tick is not None else None
    if tick is None:
        return datetime.utcnow()
    return tick.tick_time + max(timedelta(0), datetime.utcnow() - tick.started_at)


def require_clock(daemon) -> datetime:
    now = clock(daemon)
    if now is None:
        raise conflict("the simulated building has not ticked yet: its clock is unknown; retry after the first tick")
    return now


class SiteClock:
    """The site clock and the read caches of one daemon (keyed by it: its tick count and the
    API's mutations); the one typed dependency that still holds the daemon, for those caches."""

    __slots__ = ("daemon",)

    def __init__(self, daemon):
        self.daemon = daemon

    @property
    def site_id(self) -> int:
        return self.daemon.site_id

    @property
    def ticks_done(self) -> int:
        return self.daemon.ticks_done

    def last_tick(self) -> Tick | None:
        return last_tick(self.daemon)

    def now(self, tick: Tick | None = None) -> datetime | None:
        return clock(self.daemon, tick)

    def require(self) -> datetime:
        return require_clock(self.daemon)

    def bump(self) -> None:
        bump(self.daemon)


def zone_cfg(site: SiteConfig, zone_id: str):
    try:
        return site.zone(zone_id)
    except KeyError:
        raise not_found(f"zone {zone_id!r}") from None


def groups(site: SiteConfig) -> list[str]:
    return sorted({z.group for z in site.zones})


def modes_in_force(modes: ModeStore | None) -> dict[str, str]:
    return modes.current() if modes is not None else {}


def mode_for(zone, modes: dict[str, str]) -> str:
    return modes.get(zone.group) or modes.get("site") or Mode.AUTO


def deadband_limits(site: SiteConfig, zone) -> tuple[float, float]:
    cfg = site.guard
    max_db = min(cfg.max_deadband_c, zone.setpoint_max_c - zone.setpoint_min_c)
    return min(cfg.min_deadband_c, max_db), max_db


def bounds(site: SiteConfig, zone) -> dict:
    lo, hi = deadband_limits(site, zone)
    return dict(setpoint_min_c=zone.setpoint_min_c, setpoint_max_c=zone.setpoint_max_c,
                supply_airflow_max_cfm=zone.supply_airflow_max_cfm, safe_airflow_floor_cfm=zone.safe_airflow_floor_cfm,
                min_deadband_c=lo, max_deadband_c=hi, default_deadband_c=site.site.deadband_c)


def override_status(o: Override, now: datetime | None) -> str:
    if o.cancelled_at is not None:
        return "cancelled"
    if now is None:
        return "active"
    if o.expires_at <= now:
        return "expired"
    if o.starts_at > now:
        return "scheduled"
    return "active"


def override_dict(o: Override, now: datetime | None) -> dict:
    return dict(id=o.id, zone_id=o.zone_id, zone_temp_setpoint_c=o.zone_temp_setpoint_c, deadband_c=o.deadband_c,
                supply_airflow_setpoint_cfm=o.supply_airflow_setpoint_cfm, reason=o.reason, created_by=o.created_by,
                created_at=o.created_at, starts_at=o.starts_at, expires_at=o.expires_at, cancelled_at=o.cancelled_at,
                status=override_status(o, now))


def _audit_view(o: Override, now: datetime | None) -> dict:
    d = override_dict(o, now)
    return {k: (v.isoformat() if isinstance(v, datetime) else v) for k, v in d.items()}


# ------------------------------------------------------------------------------------ reads
def site_summary(site: SiteConfig, clk: SiteClock, modes: ModeStore | None) -> dict:
    tick = clk.last_tick()
    in_force = modes_in_force(modes)
    return dict(id=clk.site_id, name=site.site.name, timezone=site.site.timezone,
                tick_minutes=site.site.tick_minutes, clock=clk.now(tick),
                clock_kind="simulated" if simulated(site) else "wall", zones=len(site.zones),
                groups=groups(site), last_tick=tick, ticks_done=clk.ticks_done,
                control_mode=in_force.get("site") or Mode.AUTO, comfort_model=site.site.comfort_model)


def zones_status(store: Store, site: SiteConfig, clk: SiteClock, modes_store: ModeStore | None,
                 zone_id: str | None = None) -> list[dict]:
    sid = clk.site_id
    tick = clk.last_tick()
    now = clk.now(tick)
    zones = [zone_cfg(site, zone_id)] if zone_id is not None else list(site.zones)
    obs, dec = queries.rows_at_tick(store, sid, tick.tick_time, zone_id) if tick is not None else ({}, {})
    active = store.active_overrides(sid, now) if now is not None else {}
    modes = modes_in_force(modes_store)
    out = []
    for z in zones:
        ov = active.get(z.id)
        out.append(dict(zone_id=z.id, floor=z.floor, group=z.group, area_m2=z.area_m2,
                        design_occupancy_people=z.design_occupancy_people, bounds=bounds(site, z),
                        control_mode=mode_for(z, modes), observation=obs.get(z.id), decision=dec.get(z.id),
                        override=override_dict(ov, now) if ov is not None else None))
    return out


def history(store: Store, site: SiteConfig, clk: SiteClock, zone_id: str, since: datetime | None,
            until: datetime | None, after: datetime | None, limit: int) -> dict:
    zone_cfg(site, zone_id)
    since, until, after = naive_utc(since), naive_utc(until), naive_utc(after)
    if until is None:
        tick = clk.last_tick()
        until = _safe_add(tick.tick_time, timedelta(seconds=1)) if tick is not None else datetime.utcnow()
    if since is None:
        since = _safe_add(until, -timedelta(hours=24))
    if since >= until:
        raise ApiError(422, "validation_error", "since must be before until",
                       [{"field": "query.since", "message": "must be before until", "type": "range"}])
    if until - since > MAX_RANGE:
        raise ApiError(422, "validation_error", f"the range may span at most {MAX_RANGE.days} days",
                       [{"field": "query.since", "message": "range too long", "type": "range"}])
    sid = clk.site_id
    lo = max(since, after) if after is not None else since
    rows = queries.zone_history(store, sid, zone_id, lo, until, after=after is not None, limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    items = []
    for o, d in rows:
        h, c = o.heating_setpoint_c, o.cooling_setpoint_c
        items.append(dict(tick_time=o.tick_time, zone_air_temp_c=o.zone_air_temp_c, heating_setpoint_c=h,
                          cooling_setpoint_c=c, setpoint_c=(h + c) / 2 if h is not None and c is not None else None,
                          supply_airflow_cfm=o.supply_airflow_cfm, supply_airflow_setpoint_cfm=o.supply_airflow_setpoint_cfm,
                          occupancy_people=o.occupancy_people, comfort_index=o.comfort_index,
                          power_estimate_w=o.power_estimate_w, valid=o.valid,
                          source=d.source if d is not None else None, clamps=d.clamps if d is not None else None))
    return dict(zone_id=zone_id, since=since, until=until, items=items,
                next_cursor=items[-1]["tick_time"] if more and items else None)


def decisions(store: Store, site: SiteConfig, site_id: int, zone_id: str | None, source: str | None,
              since: datetime | None, until: datetime | None, cursor: int | None, limit: int) -> dict:
    if zone_id is not None:
        zone_cfg(site, zone_id)
    rows = queries.decision_page(store, site_id, zone_id=zone_id, source=source, since=naive_utc(since),
                                 until=naive_utc(until), cursor=cursor, limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return dict(items=rows, next_cursor=rows[-1].id if more and rows else None)


def list_overrides(store: Store, site: SiteConfig, clk: SiteClock, zone_id: str | None, status: str | None,
                   cursor: int | None, limit: int) -> dict:
    if zone_id is not None:
        zone_cfg(site, zone_id)
    now = clk.now()
    rows = queries.override_page(store, clk.site_id, zone_id=zone_id, status=status, now=now, cursor=cursor,
                                 limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return dict(items=[override_dict(o, now) for o in rows], next_cursor=rows[-1].id if more and rows else None)


def get_override(store: Store, clk: SiteClock, override_id: int) -> dict:
    o = queries.get_override(store, override_id)
    if o is None or o.site_id != clk.site_id:
        raise not_found(f"override {override_id}")
    return override_dict(o, clk.now())


def audit_log(store, action: str | None, actor: str | None, target: str | None, cursor: int | None,
              limit: int) -> dict:
    rows = queries.audit_page(store, action=action, actor=actor, target=target, cursor=cursor, limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return dict(items=rows, next_cursor=rows[-1].id if more and rows else None)


# ------------------------------------------------------------------------------------ overrides
def check_override(site: SiteConfig, actuator: Actuator | None, zone, temp: float | None, db: float | None, flow: float | None) -> list[dict]:
    """Every reason the guard would change these values (bounds, deadband, airflow floor and
    maximum; not the per-tick rate limit, which only paces the approach). Empty = acceptable."""
    problems: list[dict] = []
    min_db, max_db = deadband_limits(site, zone)
    if db is not None and not (min_db <= db <= max_db):
        problems.append(dict(field="deadband_c", reason="deadband_bounds", value=db, allowed={"min": min_db, "max": max_db},
                             message=f"deadband {db:g} degC is outside [{min_db:g}, {max_db:g}] degC"))
    if temp is not None:
        db_eff = db if db is not None and min_db <= db <= max_db else min(max(site.site.deadband_c, min_db), max_db)
        lo, hi = zone.setpoint_min_c + db_eff / 2, zone.setpoint_max_c - db_eff / 2
        if not (lo <= temp <= hi):
            problems.append(dict(
                field="zone_temp_setpoint_c", reason="setpoint_bounds", value=temp, allowed={"min": lo, "max": hi},
                message=(f"setpoint {temp:g} degC with a {db_eff:g} degC deadband puts heating/cooling outside the zone's "
                         f"bounds [{zone.setpoint_min_c:g}, {zone.setpoint_max_c:g}] degC (allowed {lo:g} to {hi:g})")))
    if flow is not None:
        floor, top = zone.safe_airflow_floor_cfm, zone.supply_airflow_max_cfm
        if flow > top:
            problems.append(dict(field="supply_airflow_setpoint_cfm", reason="airflow_max", value=flow,
                                 allowed={"min": floor, "max": top},
                                 message=f"airflow {flow:g} cfm is above the zone's maximum {top:g} cfm"))
        elif flow < floor:
            problems.append(dict(field="supply_airflow_setpoint_cfm", reason="safe_airflow_floor", value=flow,
                                 allowed={"min": floor, "max": top},
                                 message=(f"airflow {flow:g} cfm is below the safe airflow floor {floor:.1f} cfm "
                                          f"(10 L/s per design occupant, box minimum)")))
    if not problems and actuator is not None:  # the daemon runs
        # Cross-check with the guard itself (no rate limit): it must leave the given values alone.
        base = default_command(zone, min(max(site.site.deadband_c, min_db), max_db))
        cmd = ZoneCommand(zone.id, temp if temp is not None else base.zone_temp_setpoint_c,
                          db if db is not None else base.deadband_c,
                          flow if flow is not None else base.supply_airflow_setpoint_cfm)
        res = actuator.guard.check(cmd, rate_limit=False)
        for c in res.clamps:
            problems.append(dict(field=None, reason=c, value=None, allowed=None, message=f"the safety guard would apply {c}"))
    return problems


def override_expiry(now: datetime, body, max_hours: float) -> datetime:
    """When an override (a zone's or an AHU's) given ``duration_minutes`` or ``expires_at`` ends on
    the site clock ``now``; at least MIN_OVERRIDE_MINUTES, at most ``max_hours``. Raises ApiError."""
    longest = timedelta(hours=max_hours)
    if body.duration_minutes is not None:
        d = timedelta(minutes=body.duration_minutes)
        if d > longest:
            raise ApiError(422, "validation_error", f"an override may last at most {max_hours:g} h",
                           [{"field": "body.duration_minutes", "message": f"at most {max_hours * 60:g} minutes",
                             "type": "too_long"}])
        expires = now + d
    else:
        expires = naive_utc(body.expires_at)
        if expires <= now:
            raise ApiError(422, "validation_error", f"expires_at must be after the site clock ({now.isoformat()})",
                           [{"field": "body.expires_at", "message": "in the past on the site clock", "type": "past"}])
        if expires - now < timedelta(minutes=MIN_OVERRIDE_MINUTES):
            raise ApiError(422, "validation_error",
                           f"an override lasts at least {MIN_OVERRIDE_MINUTES:g} min (site clock {now.isoformat()})",
                           [{"field": "body.expires_at", "message": f"at least {MIN_OVERRIDE_MINUTES:g} min after "
                                                                   "the site clock", "type": "too_short"}])
        if expires - now > longest:
            raise ApiError(422, "validation_error", f"an override may last at most {max_hours:g} h",
                           [{"field": "body.expires_at", "message": f"at most {max_hours:g} h after the site clock",
                             "type": "too_long"}])
    return expires


def prepare_override(site: SiteConfig, clk: SiteClock, modes: ModeStore | None, actuator: Actuator | None, body,
                     actor: str, max_hours: float) -> dict:
    """Validate a new override (bounds, guard, expiry, mode); the row to insert. Raises ApiError."""
    zone = zone_cfg(site, body.zone_id)
    problems = check_override(site, actuator, zone, body.zone_temp_setpoint_c, body.deadband_c, body.supply_airflow_setpoint_cfm)
    if problems:
        raise ApiError(422, "override_rejected", "; ".join(p["message"] for p in problems), problems)
    if body.apply_now:
        mode = mode_for(zone, modes_in_force(modes))
        if mode in (Mode.HOLD, Mode.RELINQUISH):
            raise conflict(f"zone {zone.id} is in mode {mode!r}: nothing is written to it, so apply_now is refused",
                           {"control_mode": mode})
    now = clk.require()
    expires = override_expiry(now, body, max_hours)
    return dict(site_id=clk.site_id, zone_id=zone.id, zone_temp_setpoint_c=body.zone_temp_setpoint_c,
                deadband_c=body.deadband_c, supply_airflow_setpoint_cfm=body.supply_airflow_setpoint_cfm,
                reason=body.reason, created_by=actor, created_at=datetime.utcnow(), starts_at=now, expires_at=expires,
                cancelled_at=None)


class OverrideWriter:
    """Group commit for override creation, the API's hot write path: one writer thread takes
    every request queued meanwhile and commits them in one transaction, in arrival order (so a
    later override on a zone supersedes an earlier one of the same batch). One failing request
    never sinks the others: a failed batch is retried one request per transaction.

    While requests keep coming the writer keeps its store connection: a checkout from the pool
    costs PostgreSQL's pre-ping, one more round trip per batch (a wakeup of the server and one
    of this thread, each a wait on two busy cores). Idle for IDLE_RELEASE_S, it gives the
    connection back, so the next batch after a pause checks a fresh one out (pinged); a held
    connection that failed is discarded before the one-by-one retry."""

    MAX_BATCH = 64
    IDLE_RELEASE_S = 1.0

    def __init__(self, daemon):
        import queue

        self.daemon = daemon
        self.q: "queue.Queue" = queue.Queue()
        self._conn = None  # (store, its SQLAlchemy connection) while held
        self.thread = threading.Thread(target=self._run, name="regula-api-overrides", daemon=True)
        self.thread.start()

    def submit(self, values: dict):
        from concurrent.futures import Future

        fut: Future = Future()
        self.q.put((values, fut))
        return fut

    def _connection(self):
        store = self.daemon.store
        if self._conn is not None and self._conn[0] is not store:  # the daemon's store was replaced
            self._release()
        if self._conn is None:
            self._conn = (store, store.engine.connect())
        return store, self._conn[1]

    def _release(self, failed: bool = False) -> None:
        if self._conn is None:
            return
        conn, self._conn = self._conn[1], None
        try:
            if failed:
                conn.invalidate()  # may be broken: never back into the pool
            conn.close()
        except Exception:  # noqa: BLE001 - a dead connection: nothing to give back
            pass

    def _commit(self, batch) -> None:
        with _override_lock:
            store, conn = self._connection()
            results = queries.insert_overrides(store, [v for v, _ in batch], _audit_view, conn)
        bump(self.daemon)
        for (_, fut), res in zip(batch, results):
            fut.set_result(res)

    def _run(self) -> None:
        import queue

        while True:
            try:
                batch = [self.q.get(timeout=self.IDLE_RELEASE_S if self._conn is not None else None)]
            except queue.Empty:
                self._release()
                continue
            while len(batch) < self.MAX_BATCH:
                try:
                    batch.append(self.q.get_nowait())
                except queue.Empty:
                    break
            try:
                self._commit(batch)
            except Exception:  # noqa: BLE001 - isolate the bad one
                self._release(failed=True)
                for item in batch:
                    try:
                        self._commit([item])
                    except Exception as exc:  # noqa: BLE001
                        self._release(failed=True)
                        item[1].set_exception(exc)


_writers: "weakref.WeakKeyDictionary[Any, OverrideWriter]" = weakref.WeakKeyDictionary()
_writers_lock = threading.Lock()


def override_writer(clk: SiteClock) -> OverrideWriter:
    daemon = clk.daemon
    with _writers_lock:
        w = _writers.get(daemon)
        if w is None:
            w = _writers[daemon] = OverrideWriter(daemon)
        return w


def announce_override(row, older: list, actor: str) -> None:
    """The ``override_created`` event (a JSON line in a container)."""
    sup = [o.id for o in older]
    event("override_created", f"override #{row.id} on {row.zone_id} by {actor} until {row.expires_at.isoformat()}"
          + (f" (supersedes #{', #'.join(map(str, sup))})" if sup else ""), override_id=row.id, zone=row.zone_id,
          zone_temp_setpoint_c=row.zone_temp_setpoint_c, deadband_c=row.deadband_c,
          supply_airflow_setpoint_cfm=row.supply_airflow_setpoint_cfm, starts_at=row.starts_at.isoformat(),
          expires_at=row.expires_at.isoformat(), actor=actor, superseded=sup)


def create_override(daemon, body, actor: str, max_hours: float) -> tuple[dict, list[int], SimpleNamespace]:
    """Synchronous form (tests, scripts): validate, then commit through the writer."""
    actuator = daemon.loop.actuator if daemon.loop is not None else None
    values = prepare_override(daemon.site, SiteClock(daemon), daemon.modes, actuator, body, actor, max_hours)
    row, older = override_writer(SiteClock(daemon)).submit(values).result(timeout=60)
    announce_override(row, older, actor)
    return override_dict(row, row.starts_at), [o.id for o in older], row


def cancel_override(store: Store, clk: SiteClock, override_id: int, actor: str) -> dict:
    now = clk.require()
    wall = datetime.utcnow()

    def check(o) -> None:
        if o is None:
            raise not_found(f"override {override_id}")
        status = override_status(o, now)
        if status in ("cancelled", "expired"):
            raise conflict(f"override {override_id} is already {status}", {"status": status})

    with _override_lock:
        o = queries.cancel_override(store, clk.site_id, override_id, now, actor, wall, check, _audit_view)
    clk.bump()
    event("override_cancelled", f"override #{override_id} on {o.zone_id} cancelled by {actor}",
          override_id=override_id, zone=o.zone_id, actor=actor, at=now.isoformat())
    return override_dict(o, now)


# ------------------------------------------------------------------------------------ modes
def modes_view(store: Store, site: SiteConfig, site_id: int) -> dict:
    rows = queries.control_modes(store, site_id)
    site_mode = rows["site"].mode if "site" in rows else Mode.AUTO
    scopes = []
    for scope in ["site", *groups(site)]:
        r = rows.get(scope)
        in_force = (r.mode if r else None) or site_mode
        scopes.append(dict(scope=scope, mode=r.mode if r else None, in_force=in_force,
                           updated_at=r.updated_at if r else None, updated_by=r.updated_by if r else None))
    return dict(site=site_mode, scopes=scopes)


def check_scope(site: SiteConfig, scope: str) -> None:
    if scope != "site" and scope not in groups(site):
        raise not_found(f"scope {scope!r} (one of site, {', '.join(groups(site))})")


def set_mode(store: Store, site: SiteConfig, clk: SiteClock, modes: ModeStore, scope: str, mode: str,
             actor: str) -> dict:
    check_scope(site, scope)
    if mode not in MODES:  # pragma: no cover - the schema already refuses it
        raise ApiError(422, "validation_error", f"unknown mode {mode!r}")
    before, after = modes.set(scope, mode, actor=actor)
    clk.bump()
    if before != after:
        event("mode_change", f"control mode of {scope}: {before or 'auto (default)'} -> {after} by {actor}",
              scope=scope, before=before, after=str(after), actor=actor)
    return next(s for s in modes_view(store, site, clk.site_id)["scopes"] if s["scope"] == scope)


# ------------------------------------------------------------------------------------ registry
def models_view(reg: PolicyRegistry) -> dict:
    return dict(items=reg.list(), promoted={g: m.id for g, m in reg.promoted().items()})


def _check_group(site: SiteConfig, group: str | None) -> None:
    if group is not None and group != ALL_GROUPS and group not in groups(site):
        raise not_found(f"zone group {group!r} (one of *, {', '.join(groups(site))})")


def register_model(site: SiteConfig, settings: Settings, registry: PolicyRegistry, clk: SiteClock, path: str,
                   zone_group: str | None, actor: str) -> ModelRecord:
    _check_group(site, zone_group)
    root = Path(settings.model_dir).resolve()
    try:
        p = Path(path)
        p = (p if p.is_absolute() else root / p).resolve()
    except (OSError, ValueError, RuntimeError):
        raise ApiError(422, "validation_error", "not a usable path",
                       [{"field": "body.path", "message": "not a usable path", "type": "path"}]) from None
    if not p.is_relative_to(root):
        raise ApiError(422, "validation_error", f"bundles are registered from under the model directory {root}",
                       [{"field": "body.path", "message": f"must be under {root}", "type": "path"}])
    try:
        return registry.register(p, actor=actor, zone_group=None if zone_group == ALL_GROUPS else zone_group)
    except RegistryError as exc:
        raise ApiError(422, "verification_failed", str(exc)) from None
    finally:
        clk.bump()


def _model(store: Store, site_id: int, model_id: int) -> ModelRecord:
    m = queries.get_model(store, model_id)
    if m is None or m.site_id != site_id or m.kind != "policy":
        raise not_found(f"model {model_id}")
    return m


def get_model(store: Store, site_id: int, model_id: int) -> ModelRecord:
    return _model(store, site_id, model_id)


def promote_model(store: Store, site: SiteConfig, registry: PolicyRegistry, clk: SiteClock, model_id: int,
                  zone_group: str | None, actor: str) -> ModelRecord:
    _model(store, clk.site_id, model_id)
    _check_group(site, zone_group)
    try:
        return registry.promote(model_id, actor=actor, zone_group=zone_group)
    except RegistryError as exc:
        raise ApiError(422, "verification_failed", str(exc)) from None
    finally:
        clk.bump()


def rollback_model(site: SiteConfig, registry: PolicyRegistry, clk: SiteClock, zone_group: str | None,
                   actor: str) -> dict:
    _check_group(site, zone_group)
    group = zone_group or ALL_GROUPS
    current = registry.promoted().get(group)
    if current is None:
        raise conflict(f"nothing promoted for {group}: nothing to roll back")
    try:
        previous = registry.rollback(zone_group if zone_group != ALL_GROUPS else None, actor=actor)
    except RegistryError as exc:
        raise conflict(str(exc)) from None
    finally:
        clk.bump()
    return dict(zone_group=group, rolled_back=current.id, now_promoted=previous)
