"""The logic behind the console's "is it paying?" panels (service.api.insights): the range checks
and the shaping of the aggregates the store computes (service.store.aggregates)."""

from __future__ import annotations

from datetime import date, datetime, timedelta
from typing import Any

from service.api.errors import ApiError
from service.site import SiteConfig
from service.store import aggregates
from service.store.db import Store

MAX_RANGE_DAYS = aggregates.MAX_RANGE_DAYS
DEFAULT_DAYS = 14
MAX_TIMELINE_PAGE = 200
MAX_SHADOW_RUNS = 50


def _range_error(message: str, field: str = "query.since") -> ApiError:
    return ApiError(422, "validation_error", message, [{"field": field, "message": message, "type": "range"}])


def resolve_range(store: Store, site_id: int, since: date | None, until: date | None) -> tuple[date, date]:
    """[since, until], both days inclusive; default: the last DEFAULT_DAYS days with data."""
    if until is None:
        _, last = aggregates.data_range(store, site_id)
        until = last.date() if last is not None else datetime.utcnow().date()
    if since is None:
        since = until - timedelta(days=DEFAULT_DAYS - 1) if until.toordinal() > DEFAULT_DAYS else date.min
    if since > until:
        raise _range_error("since must not be after until")
    days = (until - since).days + 1
    if days > MAX_RANGE_DAYS:
        raise _range_error(f"the range spans {days} days; at most {MAX_RANGE_DAYS} days per request "
                           "(page through longer periods)")
    return since, until


def site_daily(store: Store, site: SiteConfig, site_id: int, since: date | None, until: date | None) -> dict:
    since, until = resolve_range(store, site_id, since, until)
    first, last = aggregates.data_range(store, site_id)
    energy = {r["day"]: r for r in aggregates.daily_energy(store, site_id, since, until)}
    comfort = {r["day"]: r for r in aggregates.daily_comfort(
        store, site_id, since, until, tick_hours=site.site.tick_minutes / 60.0, n_zones=len(site.zones),
        summer_months=tuple(site.site.summer_months))}
    sources = {r["day"]: r["by_source"] for r in aggregates.daily_sources(store, site_id, since, until)}
    days = []
    for d in sorted(set(energy) | set(comfort) | set(sources)):
        e, c = energy.get(d, {}), comfort.get(d, {})
        days.append({
            "day": d, "ticks": e.get("ticks", 0), "electricity_kwh": e.get("electricity_kwh"),
            "gas_kwh": e.get("gas_kwh"), "degraded_zone_ticks": e.get("degraded_zone_ticks", 0),
            "occupied_zone_ticks": c.get("occupied_zone_ticks", 0),
            "comfort_violation_share": c.get("comfort_violation_share"),
            "tdis_kh": c.get("tdis_kh"), "tdis_kh_per_zone": c.get("tdis_kh_per_zone"),
            "decisions_by_source": sources.get(d, {}),
        })
    total = {"electricity_kwh": sum(x["electricity_kwh"] or 0.0 for x in days),
             "gas_kwh": sum(x["gas_kwh"] or 0.0 for x in days),
             "tdis_kh": sum(x["tdis_kh"] or 0.0 for x in days)}
    occ = sum(x["occupied_zone_ticks"] for x in days)
    viol = sum(c.get("comfort_violations", 0) for c in comfort.values())
    total["comfort_violation_share"] = viol / occ if occ else None
    srcs: dict[str, int] = {}
    for x in days:
        for k, v in x["decisions_by_source"].items():
            srcs[k] = srcs.get(k, 0) + v
    total["decisions_by_source"] = srcs
    return {"since": since.isoformat(), "until": until.isoformat(), "max_range_days": MAX_RANGE_DAYS,
            "data_from": first.isoformat() if first else None, "data_to": last.isoformat() if last else None,
            "zones": len(site.zones), "days": days, "total": total}


def _numbers(obj: Any, prefix: str = "", depth: int = 0) -> dict[str, float]:
    """The numeric facts of a gate check, as dotted keys (``candidate.mean``); flags and config left out."""
    out: dict[str, float] = {}
    if not isinstance(obj, dict) or depth > 3:
        return out
    for k, v in obj.items():
        if k in ("config", "passed"):
            continue
        key = f"{prefix}{k}"
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[key] = float(v)
        elif isinstance(v, dict):
            out.update(_numbers(v, key + ".", depth + 1))
    return out


def _gate(metrics: dict | None) -> dict | None:
    gate = (metrics or {}).get("gate")
    if not isinstance(gate, dict):
        return None
    checks = {}
    for name, c in (gate.get("checks") or {}).items():
        if isinstance(c, dict):
            checks[name] = {"passed": bool(c.get("passed")), "numbers": _numbers(c),
                            "reason": c.get("reason") if isinstance(c.get("reason"), str) else None}
    return {"passed": bool(gate.get("passed")), "failed_checks": [str(x) for x in gate.get("failed_checks") or []],
            "checks": checks}


def _ids(*dicts) -> list[int]:
    return [d["id"] for d in dicts if isinstance(d, dict) and isinstance(d.get("id"), int)]


def _target_id(target: str) -> int | None:
    if target.startswith("model:"):
        try:
            return int(target[6:])
        except ValueError:
            return None
    return None


def learning_timeline(store: Store, site_id: int, cursor: int | None, limit: int) -> dict:
    """Each candidate (retrain, fine-tune or registered by hand), newest first: when, what, the gate's
    checks with their numbers, the outcome, and the promotions and rollbacks that touched it."""
    rows = aggregates.learning_models(store, site_id, cursor=cursor, limit=limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    by_id = {m.id: m for m in rows}
    events: dict[int, list[dict]] = {m.id: [] for m in rows}
    actor_of: dict[int, str] = {}
    if rows:
        for a in aggregates.learning_audit(store, min(m.created_at for m in rows) - timedelta(seconds=1)):
            action = a.action.split(".", 1)[1]
            tid = _target_id(a.target)
            if action == "register" and tid in by_id:
                actor_of[tid] = a.actor
                continue
            if action == "reject" and tid in by_id:
                events[tid].append({"at": a.at, "action": "rejected", "actor": a.actor, "group": None})
            elif action in ("promote", "rollback"):
                group = a.target.split(":", 1)[1] if a.target.startswith("group:") else None
                for mid in _ids(a.after):
                    if mid in by_id:
                        events[mid].append({"at": a.at, "action": "promoted" if action == "promote" else "restored",
                                            "actor": a.actor, "group": group})
                for mid in _ids(a.before):
                    if mid in by_id:
                        events[mid].append({"at": a.at, "action": "replaced" if action == "promote" else "rolled_back",
                                            "actor": a.actor, "group": group})
    items = []
    for m in rows:
        metrics = m.metrics or {}
        actor = actor_of.get(m.id)
        kind = ("finetune" if "parent_id" in metrics or actor == "finetune"
                else "retrain" if actor == "retrain" else "manual")
        evs = sorted(events[m.id], key=lambda e: e["at"])
        items.append({
            "id": m.id, "created_at": m.created_at, "kind": kind, "actor": actor, "algorithm": m.algorithm,
            "version": m.version, "zone_group": m.zone_group or "*", "status": m.status,
            "promoted_at": m.promoted_at, "gate": _gate(metrics),
            "rolled_back_at": next((e["at"] for e in reversed(evs) if e["action"] == "rolled_back"), None),
            "events": evs,
        })
    return {"items": items, "next_cursor": rows[-1].id if more and rows else None}


def shadow_comparison(store: Store, site_id: int, limit: int) -> dict:
    return {"items": aggregates.shadow_runs(store, site_id, limit=limit)}
