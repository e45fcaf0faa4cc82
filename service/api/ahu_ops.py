"""The air handlers behind /api/v1/ahus: their latest points and decisions, and operator overrides
of their supply-air temperature (SAT) setpoint with expiry.

An AHU override is checked against the SAT guard's bounds (the site file's ``sat_min_c`` /
``sat_max_c``, never below :data:`policies.ahu_guard.SAT_DEW_POINT_SAFE_MIN_C`) before it is
accepted: a value the guard would change is refused with 422 ``override_rejected`` naming
``sat_setpoint_c``, and nothing is stored. Same roles (operator to create or cancel), same expiry
rules on the site clock and the same audit trail (``ahu_override.create`` / ``.supersede`` /
``.cancel``) as zone overrides. The tick applies it (AHU decision source ``override``) through the
SAT guard, whose per-tick rate limit paces the way there, until it expires or is cancelled.
"""

from __future__ import annotations

import threading
from datetime import datetime

from policies.ahu_guard import SAT_DEW_POINT_SAFE_MIN_C, SatBounds
from service.api.errors import ApiError, conflict, not_found
from service.api.ops import SiteClock, override_expiry, override_status
from service.site import SiteConfig
from service.store import queries
from service.store.db import Store
from service.store.models import AhuOverride

_lock = threading.Lock()  # one AHU override mutation at a time (supersede reads, then writes)


def ahu_cfg(site: SiteConfig, ahu_id: str):
    try:
        return site.ahu(ahu_id)
    except KeyError:
        raise not_found(f"ahu {ahu_id!r}") from None


def bounds(site: SiteConfig, ahu) -> dict:
    b = SatBounds(ahu.sat_min_c, ahu.sat_max_c)
    return dict(sat_min_c=b.low_c, sat_max_c=b.high_c, dew_point_safe_min_c=SAT_DEW_POINT_SAFE_MIN_C,
                max_sat_step_c_per_tick=site.guard.max_sat_step_c_per_tick)


def status(o: AhuOverride, now: datetime | None) -> str:
    return override_status(o, now)  # the same life cycle as a zone override


def override_dict(o, now: datetime | None) -> dict:
    return dict(id=o.id, ahu_id=o.ahu_id, sat_setpoint_c=o.sat_setpoint_c, reason=o.reason, created_by=o.created_by,
                created_at=o.created_at, starts_at=o.starts_at, expires_at=o.expires_at, cancelled_at=o.cancelled_at,
                status=status(o, now))


def _audit_view(o, now: datetime | None) -> dict:
    return {k: (v.isoformat() if isinstance(v, datetime) else v) for k, v in override_dict(o, now).items()}


# ------------------------------------------------------------------------------------ reads
def ahus_status(store: Store, site: SiteConfig, clk: SiteClock, ahu_id: str | None = None) -> list[dict]:
    ahus = [ahu_cfg(site, ahu_id)] if ahu_id is not None else list(site.ahus)
    tick = clk.last_tick()
    now = clk.now(tick)
    obs, dec = queries.ahu_rows_at(store, clk.site_id, tick.tick_time) if tick is not None and ahus else ({}, {})
    active = queries.active_ahu_overrides(store, clk.site_id, now) if now is not None and ahus else {}
    out = []
    for a in ahus:
        ov = active.get(a.id)
        out.append(dict(ahu_id=a.id, zones=list(a.zones), bounds=bounds(site, a), observation=obs.get(a.id),
                        decision=dec.get(a.id), override=override_dict(ov, now) if ov is not None else None))
    return out


def list_overrides(store: Store, site: SiteConfig, clk: SiteClock, ahu_id: str, state: str | None,
                   cursor: int | None, limit: int) -> dict:
    ahu_cfg(site, ahu_id)
    now = clk.now()
    rows = queries.ahu_override_page(store, clk.site_id, ahu_id=ahu_id, status=state, now=now, cursor=cursor,
                                     limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return dict(items=[override_dict(o, now) for o in rows], next_cursor=rows[-1].id if more and rows else None)


# ------------------------------------------------------------------------------------ mutations
def check_sat(site: SiteConfig, ahu, sat_setpoint_c: float) -> list[dict]:
    """Every reason the SAT guard would change this setpoint (its bounds; not the per-tick rate
    limit, which only paces the approach). Empty = acceptable."""
    b = bounds(site, ahu)
    lo, hi = b["sat_min_c"], b["sat_max_c"]
    if lo <= sat_setpoint_c <= hi:
        return []
    return [dict(field="sat_setpoint_c", reason="sat_bounds", value=sat_setpoint_c, allowed={"min": lo, "max": hi},
                 message=(f"SAT setpoint {sat_setpoint_c:g} degC is outside AHU {ahu.id}'s bounds [{lo:g}, {hi:g}] "
                          f"degC (never below the dew-point-safe {SAT_DEW_POINT_SAFE_MIN_C:g} degC)"))]


def create_override(store: Store, site: SiteConfig, clk: SiteClock, ahu_id: str, body, actor: str,
                    max_hours: float) -> dict:
    ahu = ahu_cfg(site, ahu_id)
    problems = check_sat(site, ahu, body.sat_setpoint_c)
    if problems:
        raise ApiError(422, "override_rejected", "; ".join(p["message"] for p in problems), problems)
    now = clk.require()
    expires = override_expiry(now, body, max_hours)
    values = dict(site_id=clk.site_id, ahu_id=ahu.id, sat_setpoint_c=float(body.sat_setpoint_c), reason=body.reason,
                  created_by=actor, created_at=datetime.utcnow(), starts_at=now, expires_at=expires, cancelled_at=None)
    with _lock:
        row, older = queries.insert_ahu_override(store, values, _audit_view)
    clk.bump()
    return {**override_dict(row, now), "superseded": [o.id for o in older]}


def cancel_override(store: Store, site: SiteConfig, clk: SiteClock, ahu_id: str, override_id: int,
                    actor: str) -> dict:
    ahu_cfg(site, ahu_id)
    now = clk.require()

    def check(o) -> None:
        if o is None:
            raise not_found(f"override {override_id} of ahu {ahu_id!r}")
        st = status(o, now)
        if st in ("cancelled", "expired"):
            raise conflict(f"AHU override {override_id} is already {st}", {"status": st})

    with _lock:
        o = queries.cancel_ahu_override(store, clk.site_id, ahu_id, override_id, now, actor, datetime.utcnow(), check,
                                        _audit_view)
    clk.bump()
    return override_dict(o, now)
